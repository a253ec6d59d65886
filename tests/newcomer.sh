#!/usr/bin/env bash
# A newcomer's first hour, scripted (not run by CI; about 2 minutes on a 2-core CPU):
# build a wheel of this checkout, install it into a fresh venv, then from an empty folder outside the
# checkout run the README's commands and the common mistakes. Passes when no command prints a
# traceback and every exit status is 0 (worked) or 2 (a one-line usage error).
#
#   bash tests/newcomer.sh [VENV_DIR]      # default /tmp/twin-newcomer-venv; reuses the system's torch etc.
set -u
REPO="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${1:-/tmp/twin-newcomer-venv}"
WHEELS="$(mktemp -d)"
WORK="$(mktemp -d)"
LOG="$WORK/log"
PYTHON="${PYTHON:-python3}"

"$PYTHON" -m venv --system-site-packages "$VENV" || exit 1
(cd "$REPO" && "$PYTHON" -m pip wheel . -w "$WHEELS" --no-deps -q) || exit 1
"$VENV/bin/pip" install -q --no-deps --force-reinstall "$WHEELS"/twin-*.whl || exit 1
export PATH="$VENV/bin:$PATH"
unset TWIN_DEBUG TWIN_VERBOSE
cd "$WORK" || exit 1

fails=0
# check EXPECT CMD...: run CMD, print "rc  seconds  CMD" and the first stderr line; EXPECT is 0, 2 or 0|2
check() {
    local expect="$1"; shift
    local t0 rc t1
    t0=$(date +%s.%N)
    "$@" >"$LOG.out" 2>"$LOG.err"
    rc=$?
    t1=$(date +%s.%N)
    printf '%3d %6.1fs  %s\n' "$rc" "$(echo "$t1 - $t0" | bc)" "$*"
    grep -v '^\s*$' "$LOG.err" | grep -v '%|' | head -1 | sed 's/^/           stderr: /'
    if grep -q Traceback "$LOG.err" "$LOG.out"; then
        echo "           FAIL: traceback"; fails=$((fails + 1))
    elif [[ "|$expect|" != *"|$rc|"* ]]; then
        echo "           FAIL: exit $rc, expected $expect"; fails=$((fails + 1))
    elif [[ $rc == 2 ]] && [[ $(grep -cv '^\s*$' "$LOG.err") != 1 ]]; then
        echo "           FAIL: a usage error of more than one line"; fails=$((fails + 1))
    fi
}

echo "== installed: $(command -v twin), $(twin --version); working in $WORK"
echo "== the README's commands"
check 0 twin run --backend sim
trial=$(ls trials/run_sim_*.h5 | head -1)
check 0 twin render "$trial" -o trial.mp4 --quiet
check 0 twin info
check 0 twin configs
check 0 twin run --backend replay
check 0 twin run --backend sim --controller policy --ticks 20 --no-eval --out trials/policy.h5  # the shipped policy
check 0 python -m twin.learn.synthetic runs/smoke_data --n 4 --ticks 40
check 0 twin train --config training/smoke.toml --steps 2 --no-progress
check 0 twin train --config smoke --steps 2 --no-progress --out runs/smoke2
check 0 twin export --lerobot ds trials --no-progress
check 0 twin collect --out c --objects sponge --dry-run
check 0 twin eval --objects stuffed_apple --seeds 1 --ticks 5 --out ev --workers 0
check 2 twin train --config training/vit_lstm.toml --steps 1  # data/real, data/sim: not here
echo "== common mistakes"
echo 'max_align_pull = 2' > typo.toml
check 2 twin run --controller policy --checkpoint missing.pt
check 2 twin run --controller replay
check 2 twin run --backend real
check 2 twin eval --seeds 0
check 2 twin run --orientation 999
check 2 twin run --seed -1
check 2 twin run --ticks 0
check 2 twin run --demo-config typo.toml
check 2 twin eval --demo-config typo.toml
check 2 twin run --object no_such_object
check 2 twin render missing.h5
check 2 twin train --config nope
check 2 twin frob
banner="import twin.sim.world"  # a module that imports pybullet
echo "== pybullet banner: $(python -c "$banner" 2>&1 | grep -c 'pybullet build time') line(s) without TWIN_VERBOSE," \
     "$(TWIN_VERBOSE=1 python -c "$banner" 2>&1 | grep -c 'pybullet build time') with TWIN_VERBOSE=1"
echo "== trial: $trial; video: $(ls -la trial.mp4 | awk '{print $5}') bytes"
if [[ $fails == 0 ]]; then echo "PASS"; else echo "FAIL: $fails command(s)"; fi
[[ $fails == 0 ]]
