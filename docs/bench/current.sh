#!/bin/bash
# The current benchmarks table of docs/BENCHMARKS.md: every bench row of the speed targets, one after the
# other, each with the 1-minute load before and after; raw output to OUT_DIR (default docs/bench/current/),
# then docs/bench/current_table.py writes OUT_DIR/TABLE.md (and, for the default OUT_DIR, the table at
# the top of docs/BENCHMARKS.md).
# Usage, from a checkout with `make setup` done and the default houses built (`commnav scenes build`):
#   docs/bench/current.sh [OUT_DIR]
# Environment (all optional):
#   BASELINE=<another checkout with its own .venv>  ratios of `bench eval` / `bench scenes` to it
#   COMM_DATA=<a collected COMM set>                  adds the COMM pretraining row
#   ROWS="eval_explorer scenes ..."                   run only these rows (names below); the others keep
#                                                     their files from an earlier run
#   QUICK=1                                           small counts: checks the script, not the figures
# About 25 min on 2 idle cores. The figures are only as good as the machine is quiet: the table prints
# the load beside each row.
set -u
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
OUT=${1:-$ROOT/docs/bench/current}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
cd "$ROOT"
PY=$ROOT/.venv/bin/python
CLI="$PY -m commnav_cli"
export COLUMNS=${COLUMNS:-200}  # rich tables unwrapped, so current_table.py can read them
WORK=$(mktemp -d "${TMPDIR:-/tmp}/commnav_current.XXXXXX")
trap 'rm -rf "$WORK"' EXIT

if [ "${QUICK:-0}" = 1 ]; then
  EPISODES=4; TRAIN_STEPS=2048; ENV_STEPS=200; SCENES=20; INSTANCES=20000; TRAIN_UPDATES=2
else
  EPISODES=400; TRAIN_STEPS=32768; ENV_STEPS=1000; SCENES=1000; INSTANCES=200000; TRAIN_UPDATES=8
fi
BASE_OPT=()
[ -n "${BASELINE:-}" ] && BASE_OPT=(--baseline "$BASELINE")

load1() { cut -d' ' -f1 /proc/loadavg; }
wanted() { [ -z "${ROWS:-}" ] || [[ " $ROWS " == *" $1 "* ]]; }

# row NAME TIMEOUT_S COMMAND...: runs COMMAND, its output and the load around it into OUT/NAME.txt. On
# timeout, `timeout` signals COMMAND's whole process group (its workers too): exit 124 in the file.
row() {
  local name=$1 limit=$2
  shift 2
  wanted "$name" || return 0
  echo "[$(date -u +%H:%M:%S)] $name: $*" >&2
  {
    echo "command: $*"
    echo "load_before: $(load1)"
    local t0 t1 rc
    t0=$(date +%s%N)
    timeout "$limit" "$@" 2>&1
    rc=$?
    t1=$(date +%s%N)
    echo "exit: $rc"
    echo "wall_s: $(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", (b - a) / 1e9 }')"
    echo "load_after: $(load1)"
  } > "$OUT/$name.txt"
}

# train_row NAME BC_STEPS PPO_STEPS: a real `commnav train` run (8 envs, 2 workers); its log is kept.
train_row() {
  local name=$1 bc=$2 ppo=$3
  wanted "$name" || return 0
  row "$name" 1200 $CLI train --bc-steps "$bc" --ppo-steps "$ppo" --num-envs 8 --workers 2 \
    --out "$WORK/$name" --force
  [ -f "$WORK/$name/train_log.jsonl" ] && cp "$WORK/$name/train_log.jsonl" "$OUT/${name}_train_log.jsonl"
  rm -rf "$WORK/$name"
}

{
  echo "date: $(date -u '+%Y-%m-%d %H:%M UTC')"
  echo "commit: $(git rev-parse --short HEAD)$(git diff --quiet HEAD -- . ':!docs/bench/current' || echo ' (uncommitted changes)')"
  echo "cpu: $(lscpu | sed -n 's/^Model name:[[:space:]]*//p' | head -1)"
  echo "cores: $(nproc)"
  echo "ram: $(awk '/MemTotal/ {printf "%.0f GiB", $2 / 1048576}' /proc/meminfo)"
  echo "software: $($PY -c 'import sys, mujoco, torch; print(f"Python {sys.version.split()[0]}, MuJoCo {mujoco.__version__}, torch {torch.__version__}")')"
  echo "load_at_start: $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "quick: ${QUICK:-0}"
} > "$OUT/machine.txt"

# The first eval compiles the numba kernels of a cold cache: bench eval reports that apart.
row eval_explorer 1500 $CLI bench eval --policy explorer --episodes "$EPISODES" --workers 2 "${BASE_OPT[@]}"
row eval_ddppo 1500 $CLI bench eval --policy policies/checkpoints/ddppo.pt --episodes "$EPISODES" --workers 2 \
  "${BASE_OPT[@]}"
train_row dagger "$TRAIN_STEPS" 0
train_row ppo 0 "$TRAIN_STEPS"
row bench_train 900 $CLI bench train --updates "$TRAIN_UPDATES"
row scenes 1800 $CLI bench scenes --count "$SCENES" "${BASE_OPT[@]}"
row collect 600 $CLI bench collect --instances "$INSTANCES"
row bench_env 900 $CLI bench env --steps "$ENV_STEPS"
if [ -n "${COMM_DATA:-}" ]; then
  row pretrain 900 $CLI pretrain-comm --data "$COMM_DATA" --out "$WORK/pretrain" --max-instances 1000000 \
    --max-val 100000 --force
fi
echo "load_at_end: $(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/machine.txt"

UPDATE=()
[ "$OUT" = "$ROOT/docs/bench/current" ] && UPDATE=(--update "$ROOT/docs/BENCHMARKS.md")
$PY "$ROOT/docs/bench/current_table.py" "$OUT" "${UPDATE[@]}"
