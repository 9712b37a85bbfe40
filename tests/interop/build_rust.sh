#!/usr/bin/env bash
# Builds the Rust programs of the interop tests in release mode and prints their absolute
# paths on stdout, one per line:
#   zenoh_example=/…/tracker-homing-example
#   ros2_peer=/…/ros2-peer
#   mcap_reader=/…/mcap-reader
# Cargo's output goes to stderr. The target directory lives outside the repository, in
# ${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}/cargo-target, so a machine pays for the
# cold build (about 13 CPU-minutes) once; a warm run takes about a second.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
cache=${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}
mkdir -p "$cache/cargo-target"
export CARGO_TARGET_DIR
CARGO_TARGET_DIR=$(cd "$cache/cargo-target" && pwd)
# rustup installs cargo here; a non-login shell may not have it on PATH.
[[ -d $HOME/.cargo/bin ]] && PATH=$PATH:$HOME/.cargo/bin
command -v cargo >/dev/null || { echo "build_rust.sh: cargo not found" >&2; exit 127; }

for crate in "$root/examples/rust" "$here/ros2_peer" "$here/mcap_reader"; do
    cargo build --release --locked --manifest-path "$crate/Cargo.toml" >&2
done
echo "zenoh_example=$CARGO_TARGET_DIR/release/tracker-homing-example"
echo "ros2_peer=$CARGO_TARGET_DIR/release/ros2-peer"
echo "mcap_reader=$CARGO_TARGET_DIR/release/mcap-reader"
