#!/usr/bin/env bash
# The ros group's check that ros/lmsc_node/CMakeLists.txt, configured without -DLMSC_LIB_DIR (as the
# README builds the node), finds liblmsc.so where cargo put it: with CARGO_TARGET_DIR at a folder
# outside the checkout holding LIB under release/, it must pick that file; with that folder empty,
# configuring must fail and name the folder. Needs cmake and a C++ compiler; run by ros/test/e2e.sh.
#   bash ros/test/lib_lookup.sh LIB      (LIB: a built liblmsc.so)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
[ $# = 1 ] && [ -f "$1" ] || { echo "usage: bash ros/test/lib_lookup.sh LIB (a built liblmsc.so)" >&2; exit 2; }
lib=$(cd "$(dirname "$1")" && pwd)/$(basename "$1")
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
fail() { echo "ros group: FAIL: CMake's liblmsc lookup: $*"; [ -f "$tmp/log" ] && tail -20 "$tmp/log"; exit 1; }

mkdir -p "$tmp/tgt/release" "$tmp/empty"
ln -s "$lib" "$tmp/tgt/release/liblmsc.so"
CARGO_TARGET_DIR=$tmp/tgt cmake -S ros/lmsc_node -B "$tmp/build" >"$tmp/log" 2>&1 ||
  fail "configuring with CARGO_TARGET_DIR=$tmp/tgt failed"
found=$(sed -n 's/^LMSC_LIBRARY:FILEPATH=//p' "$tmp/build/CMakeCache.txt")
[ "$found" = "$tmp/tgt/release/liblmsc.so" ] || fail "LMSC_LIBRARY is '$found', not $tmp/tgt/release/liblmsc.so"

CARGO_TARGET_DIR=$tmp/empty cmake -S ros/lmsc_node -B "$tmp/build_empty" >"$tmp/log" 2>&1 &&
  fail "configured with no liblmsc.so in CARGO_TARGET_DIR=$tmp/empty"
grep -q "no liblmsc.so in $tmp/empty/release" "$tmp/log" || fail "the error does not name $tmp/empty/release"
echo "ros group: CMake finds liblmsc.so under CARGO_TARGET_DIR (outside the checkout), and names the folder when it is not there"
