#!/usr/bin/env bash
# Prints where cargo puts this workspace's build outputs, so scripts and build files find them wherever
# the user's cargo is told to write (CARGO_TARGET_DIR, CARGO_BUILD_TARGET_DIR, `build.target-dir` in a
# cargo config) instead of assuming the checkout's own target folder.
#
#   bash scripts/target_dir.sh            the target directory       (default: CHECKOUT/target)
#   bash scripts/target_dir.sh PROFILE    a profile's output folder, where `cargo build [--release]`
#                                         puts liblmsc.so and the binaries: release, debug (dev and test
#                                         are aliases of debug, bench of release), or a custom profile
#
# Cargo is asked (`cargo metadata --no-deps`, ~0.1 s, no network) from the checkout root, as
# scripts/test.sh's cargo runs, so a relative CARGO_TARGET_DIR is taken from there. `$CARGO` (set by
# cargo for tests and `cargo run`) is used when set, else `cargo` on PATH. With CARGO_BUILD_TARGET set
# (a cross build) the profile folder is under the triple's folder, as cargo lays it out.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -le 1 ] || { echo "usage: bash scripts/target_dir.sh [PROFILE]" >&2; exit 2; }
cargo="${CARGO:-cargo}"
command -v "$cargo" >/dev/null || {
  echo "target_dir.sh: no cargo ($cargo) on PATH: install Rust (https://rustup.rs), or give the tool" \
    "the build folder directly (e.g. LMSC_LIB_DIR for ros/test/e2e.sh)" >&2
  exit 1
}
json="$(cd "$root" && "$cargo" metadata --format-version 1 --no-deps)" || {
  echo "target_dir.sh: \`cargo metadata\` failed in $root (its message is above)" >&2
  exit 1
}
dir="$(printf '%s' "$json" | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')"
[ -n "$dir" ] || { echo "target_dir.sh: no target_directory in \`cargo metadata\`'s output" >&2; exit 1; }
# JSON escapes a quote, backslash or control character in the path; such a path is not decoded here.
case "$dir" in *\\*)
  echo "target_dir.sh: cargo's target directory has an escaped character ($dir): use one without" \
    "backslashes, quotes or control characters" >&2
  exit 1 ;;
esac
if [ $# = 1 ]; then
  case "$1" in
    dev | test | debug) profile=debug ;;
    bench | release) profile=release ;;
    "" | */* | .*) echo "target_dir.sh: not a cargo profile name: '$1'" >&2; exit 2 ;;
    *) profile=$1 ;;
  esac
  triple="${CARGO_BUILD_TARGET:-}"
  triple="$(basename "${triple%.json}")"
  dir="$dir${triple:+/$triple}/$profile"
fi
printf '%s\n' "$dir"
