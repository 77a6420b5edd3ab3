#!/usr/bin/env bash
# The checks CI runs before the tests: formatting, clippy with warnings as errors, and rustdoc with
# warnings as errors (broken intra-doc links included). Run by scripts/test.sh; alone it needs
# scripts/setup.sh once (clippy builds the build scripts, and torch-sys's needs libtorch).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
RUSTDOCFLAGS=-Dwarnings cargo doc --workspace --no-deps
