#!/usr/bin/env bash
# Runs every cargo-fuzz target (fuzz/) for N executions, one after another, and prints a table of
# executions, rate and crashes per target (issue 39). Needs the nightly toolchain and cargo-fuzz
# (`cargo install cargo-fuzz`).
#
#   scripts/fuzz.sh [RUNS] [TARGET...]     RUNS defaults to 1000000; no TARGET: all of them
#
# Each target starts from a copy of its committed seeds (fuzz/corpus/TARGET, never modified here),
# in FUZZ_WORK (default /tmp/lmsc-fuzz); crash inputs land in FUZZ_WORK/artifacts/TARGET/. Replay a
# crash with `cd fuzz && cargo +nightly fuzz run TARGET FILE`, then add it to the ordinary suite.
# FUZZ_MAX_TIME (seconds, default 0 = none) stops a slow target early; the table says how far it got.
# Exit status: 1 when any target crashed or did not build.
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
runs="${1:-1000000}"
shift || true
work="${FUZZ_WORK:-/tmp/lmsc-fuzz}"
max_time="${FUZZ_MAX_TIME:-0}"
cd "$root/fuzz"
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets < <(cargo +nightly fuzz list)
fi
cargo +nightly fuzz build -O >&2 || { echo "fuzz: the targets do not build" >&2; exit 1; }
# The binaries cargo-fuzz built (its default target triple and release profile).
bin="$root/fuzz/target/$(rustc +nightly -vV | sed -n 's/^host: //p')/release"
rows=()
failed=0
for t in "${targets[@]}"; do
    corpus="$work/corpus/$t"
    art="$work/artifacts/$t"
    mkdir -p "$corpus" "$art"
    cp -n "$root/fuzz/corpus/$t/"* "$corpus/" 2>/dev/null || true
    log="$work/$t.log"
    start=$(date +%s.%N)
    "$bin/$t" "$corpus" -runs="$runs" -max_total_time="$max_time" \
        -artifact_prefix="$art/" -print_final_stats=1 >"$log" 2>&1
    rc=$?
    secs=$(echo "$(date +%s.%N) - $start" | bc)
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    crashes=$(find "$art" -type f \( -name 'crash-*' -o -name 'oom-*' -o -name 'timeout-*' -o -name 'leak-*' \) | wc -l)
    [ "$rc" -ne 0 ] && [ "$crashes" -eq 0 ] && crashes="rc=$rc"
    [ "$crashes" != "0" ] && failed=1
    rows+=("$(printf '%-12s %10s %8.0f %8s %8.0f' "$t" "${execs:-?}" "$secs" "$crashes" \
        "$(echo "${execs:-0} / $secs" | bc -l)")")
done
printf '%-12s %10s %8s %8s %8s\n' target executions seconds crashes execs/s
printf '%s\n' "${rows[@]}"
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) cores; runs asked: $runs"
exit $failed
