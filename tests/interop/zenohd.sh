#!/usr/bin/env bash
# Prints the folder that holds a zenohd 1.10.2 router and its REST plugin
# (libzenoh_plugin_rest.so), for `zenohd --plugin-search-dir FOLDER`:
#   - $ZENOHD_DIR when it holds both (a zenohd of another version is refused);
#   - else ${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}/zenohd, built there with cargo
#     from crates.io when missing: zenohd with `cargo install --locked`, the plugin from its
#     published crate (with its Cargo.lock), by the same rustc, as zenohd loads only plugins
#     built by its own compiler version. About 15 minutes of 2 cores the first time; cargo's
#     build folder stays in the cache (zenohd-build/), so a rebuild is incremental.
# Cargo's output goes to stderr; stdout carries the folder only.
set -euo pipefail
version=1.10.2

holds_both() {
    [[ -x $1/zenohd && -f $1/libzenoh_plugin_rest.so ]] || return 1
    local banner
    banner=$("$1/zenohd" --version 2>/dev/null | tail -n 1)
    [[ $banner == "zenohd v$version "* ]] && return 0
    echo "zenohd.sh: $1/zenohd is not $version: $banner" >&2
    return 1
}

if [[ -n ${ZENOHD_DIR:-} ]] && holds_both "$ZENOHD_DIR"; then
    cd "$ZENOHD_DIR" && pwd
    exit 0
fi
cache=${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}
out=$cache/zenohd
if holds_both "$out"; then
    echo "$out"
    exit 0
fi

# rustup installs cargo here; a non-login shell may not have it on PATH.
[[ -d $HOME/.cargo/bin ]] && PATH=$PATH:$HOME/.cargo/bin
command -v cargo >/dev/null || {
    echo "zenohd.sh: cargo not found: install Rust (rustup) or set ZENOHD_DIR to a folder with" \
        "zenohd $version and libzenoh_plugin_rest.so" >&2
    exit 127
}
build=$cache/zenohd-build
mkdir -p "$build"
export CARGO_TARGET_DIR=$build/target
echo "zenohd.sh: building zenohd $version and its REST plugin in $build (about 15 min)" >&2
cargo install --locked --version "$version" --root "$build/root" zenohd >&2

registry=${CARGO_HOME:-$HOME/.cargo}/registry/src
find_source() { compgen -G "$registry/*/zenoh-plugin-rest-$version" | head -n 1 || true; }
src=$(find_source)
if [[ -z $src ]]; then
    # a throw-away crate that depends on the plugin makes cargo download its source
    rm -rf "$build/fetch"
    cargo init --quiet --vcs none --name fetch_rest "$build/fetch" >&2
    echo "zenoh-plugin-rest = \"=$version\"" >>"$build/fetch/Cargo.toml"
    cargo fetch --manifest-path "$build/fetch/Cargo.toml" >&2
    src=$(find_source)
fi
[[ -n $src ]] || { echo "zenohd.sh: no source of zenoh-plugin-rest $version" >&2; exit 1; }
# the registry copy is read-only: build a copy of it
rm -rf "$build/rest"
cp -r "$src" "$build/rest"
cargo build --locked --release --lib --manifest-path "$build/rest/Cargo.toml" >&2

# the plugin first, zenohd last, each by rename: the folder holds both only when both are whole
mkdir -p "$out"
cp "$CARGO_TARGET_DIR/release/libzenoh_plugin_rest.so" "$out/.libzenoh_plugin_rest.so.new"
mv "$out/.libzenoh_plugin_rest.so.new" "$out/libzenoh_plugin_rest.so"
cp "$build/root/bin/zenohd" "$out/.zenohd.new"
mv "$out/.zenohd.new" "$out/zenohd"
holds_both "$out"
echo "$out"
