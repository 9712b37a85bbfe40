#!/usr/bin/env bash
# Builds the Rust programs of the interop tests in release mode and prints their absolute
# paths on stdout, one per line:
#   zenoh_example=/…/tracker-homing-example
#   ros2_peer=/…/ros2-peer
#   mcap_reader=/…/mcap-reader
#   hiroz_peer=/…/hiroz-peer
# Cargo's output goes to stderr. The target directories live outside the repository, in
# ${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}/cargo-target (and cargo-target-hiroz for
# hiroz-peer, whose ~480 crates share almost nothing with the others: hiroz builds zenoh with
# other features), so a machine pays for the cold builds once; a warm run takes about a second.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
cache=${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}
mkdir -p "$cache/cargo-target" "$cache/cargo-target-hiroz"
target=$(cd "$cache/cargo-target" && pwd)
hiroz_target=$(cd "$cache/cargo-target-hiroz" && pwd)
# rustup installs cargo here; a non-login shell may not have it on PATH.
[[ -d $HOME/.cargo/bin ]] && PATH=$PATH:$HOME/.cargo/bin
command -v cargo >/dev/null || { echo "build_rust.sh: cargo not found" >&2; exit 127; }

for crate in "$root/examples/rust" "$here/ros2_peer" "$here/mcap_reader"; do
    CARGO_TARGET_DIR=$target cargo build --release --locked --manifest-path "$crate/Cargo.toml" >&2
done
CARGO_TARGET_DIR=$hiroz_target cargo build --release --locked \
    --manifest-path "$here/hiroz_peer/Cargo.toml" >&2
echo "zenoh_example=$target/release/tracker-homing-example"
echo "ros2_peer=$target/release/ros2-peer"
echo "mcap_reader=$target/release/mcap-reader"
echo "hiroz_peer=$hiroz_target/release/hiroz-peer"
