#!/usr/bin/env bash
# The whole test suite from a fresh clone: set-up (reuses the cached venv), then every crate's tests.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo test --workspace --no-fail-fast "$@"
