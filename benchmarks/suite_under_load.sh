#!/usr/bin/env bash
# The README's test command, N times from a clean clone, with a CPU-bound process beside it.
#
#   benchmarks/suite_under_load.sh [RUNS=10] [HOGS=1]
#
# Clones this checkout's HEAD into a temporary folder, installs it into its own venv (as .ci/run
# does), then for each run: `git clean -xdf` (so every run starts as a fresh clone would: no numba
# cache, no tuned-gains cache), `python -m pytest -q -rs`, with HOGS copies of
# `python -c 'while True: pass'` running the whole time. Prints each run's result and wall time,
# then the pass count; exit 0 only if every run passed. Every process it starts is ended by pid.
set -euo pipefail

runs=${1:-10}
hogs=${2:-1}
src=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
work=$(mktemp -d -t hil-suite-XXXXXX)
hog_pids=()

cleanup() {
    for pid in "${hog_pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT

git clone -q "$src" "$work/clone"
cd "$work/clone"
echo "suite_under_load: $(git log -1 --format='%h %s' | cut -c1-80)" >&2
echo "suite_under_load: installing into $work/clone/.venv ..." >&2
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test]'

for _ in $(seq "$hogs"); do
    python3 -c 'while True: pass' &
    hog_pids+=("$!")
done
echo "suite_under_load: $hogs CPU-bound process(es) beside the suite: pid ${hog_pids[*]}" >&2

passed=0
for i in $(seq "$runs"); do
    git clean -xdfq -e .venv
    load=$(cut -d' ' -f1-3 /proc/loadavg)
    start=$(date +%s%N)
    set +e
    .venv/bin/python -m pytest -q -rs > "$work/run$i.log" 2>&1
    rc=$?
    set -e
    wall_ds=$(( ($(date +%s%N) - start) / 100000000 ))
    summary=$(grep -E '^(=+ )?[0-9]+ (passed|failed)' "$work/run$i.log" | tail -1 | tr -d '=')
    [ "$rc" -eq 0 ] && passed=$((passed + 1))
    printf 'run %2d/%d: exit %d, wall %4d.%d s, load before %s:%s\n' \
        "$i" "$runs" "$rc" $((wall_ds / 10)) $((wall_ds % 10)) "$load" "$summary"
    if [ "$rc" -ne 0 ]; then
        sed -nE 's/^_{3,} (.+) _{3,}$/    failed: \1/p' "$work/run$i.log"
        cp "$work/run$i.log" "${TMPDIR:-/tmp}/suite_under_load_run$i.log"
        echo "    log: ${TMPDIR:-/tmp}/suite_under_load_run$i.log"
    fi
done
echo "suite_under_load: $passed of $runs runs passed with $hogs CPU-bound process(es) beside"
[ "$passed" -eq "$runs" ]
