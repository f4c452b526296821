#!/usr/bin/env bash
# Checks the C API end to end:
#  1. builds the cdylib (CPU backend: --no-default-features) and checks its soname;
#  2. fails when the committed include/opengs_slam.h differs from a fresh cbindgen run;
#  3. installs it into a scratch prefix (packaging/install.sh: soname links, header, .pc);
#  4. builds examples/c through pkg-config with -std=c11 -Wall -Wextra -Werror (and the C++
#     header unit), under AddressSanitizer/LeakSanitizer;
#  5. writes a few synthetic KITTI-layout PPM frames (`opengs synth --ppm --layout kitti`) and
#     runs the C example on them with the `ci` preset; leaks fail the run (suppressions, for
#     third-party process globals only, are listed in examples/c/lsan.supp).
#
#   scripts/c_api_check.sh
# OGS_C_FRAMES=N frames (default 4); OGS_KEEP=1 keeps the scratch dir; OGS_OPENGS_BIN=PATH uses an
# already built `opengs` binary for the frames instead of `cargo run --features cli`.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
target=${CARGO_TARGET_DIR:-$root/target}
frames=${OGS_C_FRAMES:-4}
scratch=$(mktemp -d "${TMPDIR:-/tmp}/ogs_c_api.XXXXXX")
if [ "${OGS_KEEP:-0}" != 1 ]; then trap 'rm -rf "$scratch"' EXIT; else echo "scratch: $scratch"; fi

echo "== cargo build --no-default-features --lib (cdylib)"
cargo build --no-default-features --lib
so="$target/debug/libopengs_slam.so"
soname=$(readelf -d "$so" | sed -n 's/.*(SONAME).*\[\(.*\)\]/\1/p')
[ "$soname" = libopengs_slam.so.0 ] || { echo "FAIL: soname is '$soname', want libopengs_slam.so.0" >&2; exit 1; }
echo "soname: $soname"

echo "== committed header vs cbindgen"
generated=$(ls -t "$target"/debug/build/opengs-slam-*/out/opengs_slam.h | head -n1)
if ! cmp -s "$generated" include/opengs_slam.h; then
  diff -u include/opengs_slam.h "$generated" | head -n 40 >&2 || true
  echo "FAIL: include/opengs_slam.h is stale; regenerate: cp '$generated' include/opengs_slam.h" >&2
  exit 1
fi

echo "== install into $scratch/prefix"
packaging/install.sh "$scratch/prefix" "$target/debug"
export PKG_CONFIG_PATH="$scratch/prefix/lib/pkgconfig"
pkg-config --exists opengs_slam

echo "== build examples/c (C11 + C++17, -Wall -Wextra -Werror, ASan)"
make -s -C examples/c OUT="$scratch/build" SANITIZE=1
readelf -d "$scratch/build/run_sequence" | grep -q 'NEEDED.*libopengs_slam.so.0' ||
  { echo "FAIL: the example does not link against the soname" >&2; exit 1; }

echo "== synthetic sequence ($frames frames, KITTI layout, PPM)"
if [ -n "${OGS_OPENGS_BIN:-}" ]; then synth=("$OGS_OPENGS_BIN")
else synth=(cargo run -q --no-default-features --features cli --bin opengs --); fi
"${synth[@]}" synth --ppm --layout kitti --out "$scratch/synth" --frames "$frames" \
  --width 160 --height 96 --depth none --supersampling 3

echo "== run under AddressSanitizer/LeakSanitizer"
export LD_LIBRARY_PATH="$scratch/prefix/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export ASAN_OPTIONS=detect_leaks=1:abort_on_error=0:halt_on_error=1
export LSAN_OPTIONS="suppressions=$root/examples/c/lsan.supp:print_suppressions=1"
"$scratch/build/header_check"
"$scratch/build/run_sequence" "$scratch/synth/sequences/00" "$scratch/trajectory.txt" \
  --preset ci --frames "$frames" --map "$scratch/map.ply"
poses=$(grep -vc '^#' "$scratch/trajectory.txt")
[ "$poses" -eq "$frames" ] || { echo "FAIL: $poses poses written, want $frames" >&2; exit 1; }

# The ABI promise: a program built against the previous release's header (smaller OgsConfig and
# OgsSlamStatus, examples/c/compat/) keeps working with this library.
echo "== the example built against the previous header, run on this library"
mkdir -p "$scratch/previous/include"
cp examples/c/compat/opengs_slam_previous.h "$scratch/previous/include/opengs_slam.h"
${CC:-cc} -std=c11 -Wall -Wextra -Werror -O1 -g -fsanitize=address -fno-omit-frame-pointer \
  -I"$scratch/previous/include" examples/c/run_sequence.c -o "$scratch/build/run_sequence_previous" \
  $(pkg-config --libs opengs_slam) -lm
"$scratch/build/run_sequence_previous" "$scratch/synth/sequences/00" "$scratch/trajectory_previous.txt" \
  --preset ci --frames "$frames"
poses_previous=$(grep -vc '^#' "$scratch/trajectory_previous.txt")
[ "$poses_previous" -eq "$frames" ] ||
  { echo "FAIL: the previous header's build wrote $poses_previous poses, want $frames" >&2; exit 1; }
cmp -s "$scratch/trajectory.txt" "$scratch/trajectory_previous.txt" ||
  { echo "FAIL: the previous header's build tracked differently" >&2; exit 1; }
echo "c_api_check: OK ($poses poses, no sanitizer reports; the previous header's build agrees)"
