#!/usr/bin/env bash
# Installs the C API into PREFIX: lib/libopengs_slam.so.VERSION with the soname link
# (libopengs_slam.so.0) and the development link (libopengs_slam.so), include/opengs_slam.h and
# lib/pkgconfig/opengs_slam.pc (filled from packaging/opengs_slam.pc.in).
#
#   packaging/install.sh PREFIX [PROFILE_DIR]
# PROFILE_DIR holds the built libopengs_slam.so (default: $CARGO_TARGET_DIR/release or
# target/release); build it first with `cargo build --release --lib`.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
prefix=${1:?usage: packaging/install.sh PREFIX [PROFILE_DIR]}
profile_dir=${2:-${CARGO_TARGET_DIR:-$root/target}/release}
libdir=lib
version=$(sed -n 's/^version = "\(.*\)"/\1/p' "$root/Cargo.toml" | head -n1)
abi=$(sed -n 's/^pub const OGS_ABI_VERSION: u32 = \([0-9]*\);/\1/p' "$root/src/ffi/mod.rs")
[[ -n $version && -n $abi ]] || { echo "install.sh: cannot read the version or ABI" >&2; exit 1; }
so="$profile_dir/libopengs_slam.so"
[[ -f $so ]] || { echo "install.sh: $so not built" >&2; exit 1; }

mkdir -p "$prefix/$libdir/pkgconfig" "$prefix/include"
install -m 0755 "$so" "$prefix/$libdir/libopengs_slam.so.$version"
ln -sf "libopengs_slam.so.$version" "$prefix/$libdir/libopengs_slam.so.$abi"
ln -sf "libopengs_slam.so.$abi" "$prefix/$libdir/libopengs_slam.so"
install -m 0644 "$root/include/opengs_slam.h" "$prefix/include/opengs_slam.h"
sed -e "s|@PREFIX@|$prefix|g" -e "s|@LIBDIR@|$libdir|g" -e "s|@VERSION@|$version|g" \
    "$root/packaging/opengs_slam.pc.in" > "$prefix/$libdir/pkgconfig/opengs_slam.pc"
echo "installed opengs_slam $version (soname libopengs_slam.so.$abi) into $prefix"
