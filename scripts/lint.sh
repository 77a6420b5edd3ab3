#!/usr/bin/env bash
# The checks CI runs before the tests: formatting, clippy with warnings as errors, and rustdoc with
# warnings as errors (broken intra-doc links included). Run by scripts/test.sh; alone it needs
# scripts/setup.sh once (clippy builds the build scripts, and torch-sys's needs libtorch).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
# rustdoc warnings are errors per library (`cargo rustdoc ... -- -D warnings`) rather than through
# RUSTDOCFLAGS: with RUSTDOCFLAGS set, cargo first probes rustc with those flags on stdin-fed input, and
# that probe failed intermittently on fresh target directories here ("failed to run `rustc` to learn
# about target-specific information", garbage read as source), then stays failed in the cache.
for p in lmsc-runtime lmsc-cli lmsc-datagen trainer lmsc-tests lmsc-capi lmsc-ros2; do
  cargo rustdoc -q -p "$p" --lib -- -D warnings
done
# No import cycles between source files (a newcomer reads a file without its whole cycle).
python3 scripts/import_cycles.py
