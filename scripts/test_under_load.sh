#!/usr/bin/env bash
# Run the test suite several times in a row while CPU-bound processes compete for the
# machine (a user's busy laptop), and report each run's result and duration.
#
#   scripts/test_under_load.sh [--runs N] [--hogs K] [--make] [--logs DIR] [-- PYTEST_ARGS...]
#
# --runs N   runs in a row (default 3)
# --hogs K   CPU-bound processes (`while True: pass`) kept running throughout (default 2)
# --make     run `make test` (lint, format check, type check, the suite) instead of pytest;
#            for a normal clone (in a shared-venv worktree use the default)
# --logs DIR where each run's output goes (default: a new directory under /tmp)
# Without --make each run is `.venv/bin/python -m pytest --cov
# --cov-report=term:skip-covered --durations=25 PYTEST_ARGS...` (what `make unit` runs).
# The hogs (and a run in progress) are stopped on exit, however the script ends. Exit status 0 iff every run passed.
set -u

runs=3
hogs=2
use_make=0
logs=""
pytest_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs="$2"; shift 2 ;;
    --hogs) hogs="$2"; shift 2 ;;
    --make) use_make=1; shift ;;
    --logs) logs="$2"; shift 2 ;;
    --) shift; pytest_args=("$@"); break ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$runs$hogs" in *[!0-9]*) echo "--runs and --hogs take whole numbers" >&2; exit 2 ;; esac

cd "$(dirname "$0")/.." || exit 2
py=.venv/bin/python
if [ "$use_make" -eq 0 ] && [ ! -x "$py" ]; then
  echo "no $py: run 'make test' once first (it creates .venv), or pass --make" >&2
  exit 2
fi
[ -n "$logs" ] || logs="$(mktemp -d "${TMPDIR:-/tmp}/beaconloc-load.XXXXXX")"
mkdir -p "$logs"

hog_pids=()
run_pid=""
stop_all() {
  [ -z "$run_pid" ] || kill "$run_pid" 2>/dev/null
  for pid in "${hog_pids[@]}"; do kill "$pid" 2>/dev/null; done
  for pid in "${hog_pids[@]}"; do wait "$pid" 2>/dev/null; done
  hog_pids=()
}
trap stop_all EXIT
trap 'exit 130' INT TERM
for _ in $(seq 1 "$hogs"); do
  python3 -c 'while True: pass' &
  hog_pids+=("$!")
done

if [ "$use_make" -eq 1 ]; then
  cmd=("${MAKE:-make}" test)
else
  cmd=("$py" -m pytest --cov --cov-report=term:skip-covered --durations=25 "${pytest_args[@]}")
fi
echo "$hogs CPU hogs (pids ${hog_pids[*]:-none}) on $(nproc) cores; $runs runs of: ${cmd[*]}"
echo "logs in $logs"

failed=0
summary=()
for i in $(seq 1 "$runs"); do
  log="$logs/run-$i.log"
  start=$(date +%s)
  "${cmd[@]}" >"$log" 2>&1 &  # waited for in the background, so that a signal stops it
  run_pid=$!
  wait "$run_pid"
  rc=$?
  run_pid=""
  secs=$(( $(date +%s) - start ))
  result=$([ "$rc" -eq 0 ] && echo passed || echo "FAILED (exit $rc)")
  [ "$rc" -eq 0 ] || failed=$((failed + 1))
  line="run $i: $result in $((secs / 60)) min $((secs % 60)) s ($log)"
  summary+=("$line")
  echo "$line"
  grep -E '^(FAILED|ERROR) ' "$log" | sed 's/^/    /'
  grep -E '[0-9]+ (passed|failed|errors?)\b.* in [0-9.]+s' "$log" | tail -1 | sed 's/^/    /'
done

echo
echo "under $hogs CPU hogs, $((runs - failed)) of $runs runs passed:"
printf '  %s\n' "${summary[@]}"
[ "$failed" -eq 0 ]
