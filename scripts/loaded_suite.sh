#!/usr/bin/env bash
# The whole test suite on a busy machine: PASSES runs (default 3) of `python -m pytest -q`, each with
# two busy loops (pure CPU spinners) pinned to the first two CPUs beside it. Prints every pass's
# result and its failures by name, then a summary. No test should fail because the machine was busy
# (docs/failure-behaviour.md); run it from the repository with the test extras installed.
#
#   scripts/loaded_suite.sh [PASSES] [pytest args...]      e.g. scripts/loaded_suite.sh 3
#
# PYTHON (default: python on PATH) runs both the suite and the spinners; CI defaults to true, as in
# .ci/run. Logs: pass-N.log in a new temp dir, printed (LOADED_SUITE_OUT to choose). Exit status: 0 if every
# pass passed.
set -uo pipefail
cd "$(dirname "$0")/.."
PASSES="${1:-3}"
shift || true
PY="${PYTHON:-python}"
OUT="${LOADED_SUITE_OUT:-$(mktemp -d -t loaded-suite-XXXXXX)}"
mkdir -p "$OUT"
export CI="${CI:-true}"
echo "logs in $OUT"

spinners=()
stop_spinners() {
  for pid in "${spinners[@]}"; do
    kill "$pid" 2>/dev/null
    wait "$pid" 2>/dev/null
  done
  spinners=()
}
trap stop_spinners EXIT INT TERM

start_spinners() {
  local ncpu
  ncpu="$("$PY" -c 'import os; print(len(os.sched_getaffinity(0)))')"
  for i in 0 1; do
    local cpu=$(( i % ncpu ))
    "$PY" -c "import os
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[$cpu]})
while True:
    pass" &
    spinners+=("$!")
  done
}

status=0
summary=()
for n in $(seq 1 "$PASSES"); do
  log="$OUT/pass-$n.log"
  start_spinners
  t0=$(date +%s)
  "$PY" -m pytest -q -p no:cacheprovider "$@" >"$log" 2>&1
  rc=$?
  t1=$(date +%s)
  stop_spinners
  result="$(grep -E '^(=+ )?[0-9]+ (passed|failed)|^=+ .*(passed|failed|error).* in ' "$log" | tail -1 | tr -d '=' | sed 's/^ *//; s/ *$//')"
  failures="$(grep -E '^(FAILED|ERROR) ' "$log" | sed -E 's/ - .*//' | sort -u)"
  echo "pass $n of $PASSES (two busy loops pinned beside it): exit $rc, ${result:-no result line} [$((t1 - t0)) s wall]"
  if [ -n "$failures" ]; then
    echo "$failures" | sed 's/^/    /'
  fi
  summary+=("pass $n: exit $rc, ${result:-?}$( [ -n "$failures" ] && echo "; failed: $(echo "$failures" | awk '{print $2}' | paste -sd' ')" )")
  [ "$rc" -eq 0 ] || status=1
done
echo "---- loaded suite: $PASSES pass(es), two busy loops each"
printf '%s\n' "${summary[@]}"
exit "$status"
