#!/usr/bin/env bash
# The whole suite RUNS times in a row (default 3) with two busy-loop processes beside it: a CI
# machine whose 2 cores are shared.  Prints each run's last line and its time; exits non-zero if a
# run failed.  Usage: bash test/loaded_suite.sh [RUNS] (or `make test-loaded RUNS=3`, which runs
# each as `make test` does: PYTEST_XDIST='-n 2 --dist loadfile').
set -uo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
py=${PYTHON_BIN:-.venv/bin/python}
read -r -a xdist <<<"${PYTEST_XDIST:-}"
hogs=()
for _ in 1 2; do
    ( while :; do :; done ) &
    hogs+=("$!")
done
trap 'kill "${hogs[@]}" 2>/dev/null' EXIT
echo "busy loops: pids ${hogs[*]}"
failed=0
for r in $(seq 1 "$runs"); do
    log=$(mktemp "${TMPDIR:-/tmp}/vcav_loaded_run_${r}_XXXX.log")
    t0=$(date +%s)
    "$py" -m pytest -q -p no:cacheprovider "${xdist[@]}" test >"$log" 2>&1
    rc=$?
    t1=$(date +%s)
    echo "run $r of $runs: exit $rc in $((t1 - t0)) s: $(tail -n 1 "$log") (log: $log)"
    if [ "$rc" -ne 0 ]; then
        failed=$((failed + 1))
        grep -E '^(FAILED|ERROR) ' "$log" || true
    fi
done
echo "$failed of $runs runs failed"
[ "$failed" -eq 0 ]
