#!/usr/bin/env bash
# Prints the folder of a zenohd 1.10.2 router (with its REST plugin beside it) for the interop
# tests, building them when this machine has none: ${ZENOHD_DIR:-/tmp/scratch/zenohd} when it
# holds them; else the workspace's shared tool (../shared/tools/zenohd.sh beside the clone)
# when there is one; else the same cargo commands into
# ${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}/zenohd (a cold build is about 15 minutes
# on 2 cores). Cargo's output goes to stderr.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
version=1.10.2
has() { [[ -x $1/zenohd && -f $1/libzenoh_plugin_rest.so ]]; }
given=${ZENOHD_DIR:-/tmp/scratch/zenohd}
if has "$given"; then echo "$given"; exit 0; fi
if [[ -f $root/../shared/tools/zenohd.sh ]]; then exec bash "$root/../shared/tools/zenohd.sh"; fi

cache=${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}
out=$cache/zenohd
if has "$out"; then echo "$out"; exit 0; fi
[[ -d $HOME/.cargo/bin ]] && PATH=$PATH:$HOME/.cargo/bin
command -v cargo >/dev/null || { echo "zenohd.sh: cargo not found" >&2; exit 127; }
mkdir -p "$out" "$cache/cargo-target"
export CARGO_TARGET_DIR=$cache/cargo-target
cargo install -q zenohd --version $version --locked --root "$cache/cargo-root" >&2
src=$(ls -d "$HOME"/.cargo/registry/src/*/zenoh-plugin-rest-$version 2>/dev/null | head -n 1 || true)
if [[ -z $src ]]; then
    work=$(mktemp -d)
    (cd "$work" && cargo init -q --name fetch_rest &&
        echo "zenoh-plugin-rest = \"=$version\"" >>Cargo.toml && cargo fetch -q) >&2
    src=$(ls -d "$HOME"/.cargo/registry/src/*/zenoh-plugin-rest-$version | head -n 1)
fi
rm -rf "$cache/zenoh-plugin-rest" && cp -r "$src" "$cache/zenoh-plugin-rest"
(cd "$cache/zenoh-plugin-rest" && cargo build -q --release --lib) >&2
cp "$cache/cargo-root/bin/zenohd" "$CARGO_TARGET_DIR/release/libzenoh_plugin_rest.so" "$out/"
echo "$out"
