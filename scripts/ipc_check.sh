#!/usr/bin/env bash
# Checks include/opengs_ipc.h against the Rust layouts: regenerates it (build.rs, feature ipc),
# fails if the committed copy was stale, then compiles and runs tests/c/ipc_layout.c (C11
# static_asserts on sizes and offsets) with the C and the C++ compiler.
set -euo pipefail
cd "$(dirname "$0")/.."
# OGS_HEADERS_BUILT=1: a build with feature ipc has just run (scripts/test's), which regenerated it.
if [ "${OGS_HEADERS_BUILT:-0}" != 1 ]; then
    cargo build --quiet --no-default-features --features ipc --lib
fi
git diff --exit-code -- include/opengs_ipc.h || {
    echo "include/opengs_ipc.h was stale: commit the regenerated header" >&2
    exit 1
}
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
cc -std=c11 -Wall -Wextra -Werror -Iinclude tests/c/ipc_layout.c -o "$out/ipc_layout"
"$out/ipc_layout"
if command -v c++ >/dev/null; then
    # The header is also valid C++ (cpp_compat); static_assert and offsetof work there too.
    c++ -std=c++17 -Wall -Werror -Iinclude -x c++ -fsyntax-only tests/c/ipc_layout.c \
        -D_Alignof=alignof
fi
echo "ipc layout: C header matches the Rust types"
