#!/usr/bin/env bash
# Run the tests N times with K CPU-bound processes beside them; print failures per test.
#   tests/stress.sh [-n RUNS] [-k BUSY] [PYTEST ARGS...]      (defaults: 5 runs, 1 busy process,
#   the README's test command: -n 2 tests)
#   tests/stress.sh -n 10 -k 2 tests/backends
set -u
runs=5 busy=1
while getopts "n:k:" opt; do
  case $opt in
    n) runs=$OPTARG ;;
    k) busy=$OPTARG ;;
    *) echo "usage: $0 [-n RUNS] [-k BUSY] [PYTEST ARGS...]" >&2; exit 2 ;;
  esac
done
shift $((OPTIND - 1))
[ $# -gt 0 ] || set -- -n 2 tests
cd "$(dirname "$0")/.."
log=$(mktemp -d)
pids=()
cleanup() { [ ${#pids[@]} -gt 0 ] && kill "${pids[@]}" 2>/dev/null; }
trap cleanup EXIT
for _ in $(seq "$busy"); do python -c "while True: pass" & pids+=($!); done
echo "$runs runs of 'pytest $*' beside $busy busy process(es); logs in $log"
bad=0
for r in $(seq "$runs"); do
  start=$(date +%s)
  python -m pytest -q -p no:cacheprovider -rfE "$@" > "$log/run$r.txt" 2>&1
  rc=$?
  summary=$(grep -E "^=+ .*(passed|failed|error).* =+$|^[0-9]+ (passed|failed)" "$log/run$r.txt" | tail -1)
  echo "run $r: exit $rc, $(( $(date +%s) - start )) s: $summary"
  [ $rc -eq 0 ] || bad=$((bad + 1))
done
echo "failures per test:"
cat "$log"/run*.txt | grep -E "^(FAILED|ERROR) " | sed -E 's/ - .*//' | sort | uniq -c | sort -rn || true
echo "$bad of $runs runs failed"
[ $bad -eq 0 ]
