#!/usr/bin/env bash
# The whole test suite from a fresh clone: set-up (reuses the cached venv), the lints (scripts/lint.sh:
# cargo fmt --check, clippy -D warnings, rustdoc -D warnings; LMSC_SKIP_LINT=1 skips them), then every
# crate's tests.
#
# Tests on the real SemanticKITTI frames of ../shared form the shared-data group: they are
# `#[ignore = "shared-data group: ..."]`, so a plain `cargo test` leaves them out, and this script runs
# them (`-- --ignored`) when ../shared/data/semantickitti-mini is there, saying which way it went. In
# that group a missing or wrong file fails; nothing is skipped silently.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
if [ "${LMSC_SKIP_LINT:-0}" != 1 ]; then
  bash scripts/lint.sh
fi
cargo test --workspace --no-fail-fast "$@"

shared="${LMSC_SHARED:-../shared}/data/semantickitti-mini"
group=$(grep -rl 'shared-data group' --include='*.rs' runtime cli datagen trainer tests capi ros2 | sort | tr '\n' ' ')
if [ -f "$shared/README.md" ]; then
  echo "shared-data group: $shared is here; running the ignored tests of: $group"
  # --skip liboctomap: the octomap group's ignored tests run below, where liboctomap is.
  cargo test --workspace --no-fail-fast "$@" -- --ignored --skip liboctomap
else
  echo "shared-data group: NOT RUN: $shared is absent (a clone without ../shared); it holds the tests of: $group"
fi

# The octomap group: the .bt writer read by the real liboctomap (runtime/tests/nav_octomap.rs, #[ignore]d
# tests named *liboctomap*). It runs where Debian's liboctomap-dev and a C++ compiler are installed
# (.ci/run tries to install it) and says NOT RUN where they are not; once it runs, any failure fails.
if [ -f /usr/include/octomap/OcTree.h ] && command -v "${CXX:-g++}" >/dev/null; then
  echo "octomap group: running runtime/tests/nav_octomap.rs against liboctomap"
  cargo test -p lmsc-runtime --test nav_octomap --no-fail-fast "$@" -- --ignored
else
  echo "octomap group: NOT RUN: liboctomap-dev or ${CXX:-g++} is absent (apt-get install liboctomap-dev g++); it holds runtime/tests/nav_octomap.rs"
fi

# The ros group: lmsc_node in a live ROS 1 graph (ros/test/e2e.sh). It runs where ROS 1 is installed
# and prints "ros group: NOT RUN: ..." (exit 0) where it is not; once it runs, any failure fails.
bash ros/test/e2e.sh
