#!/bin/bash
# The quiet-window benchmarks of docs/BENCHMARKS.md: pause every other python process on the machine (SIGSTOP),
# run the benches, resume them (also on error or Ctrl-C).
# Usage, from a checkout with `make setup` done:
#   OLD=<checkout of 390cff7> COMM_DATA=<a collected set> docs/bench/quiet_bench.sh OUT_DIR
# OLD and COMM_DATA are optional (their rows are skipped without them).
set -u
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
OUT=${1:-$ROOT/runs/quiet_bench}
mkdir -p "$OUT"
cd "$ROOT"
PY=$ROOT/.venv/bin/python
export COMMNAV_SCENES=${COMMNAV_SCENES:-$ROOT/data/scenes}
$PY -m commnav_cli scenes build > "$OUT/scenes.txt" 2>&1
MYPG=$(ps -o pgid= $$ | tr -d ' ')
PAUSED=""
for p in $(pgrep -f python); do
  [ "$(ps -o pgid= -p "$p" 2>/dev/null | tr -d ' ')" = "$MYPG" ] && continue
  kill -STOP "$p" 2>/dev/null && PAUSED="$PAUSED $p"
done
resume() { for p in $PAUSED; do kill -CONT "$p" 2>/dev/null; done; }
trap resume EXIT
sleep 3
{ date; uptime; nproc; lscpu | grep "Model name"; git log --oneline -1; } > "$OUT/machine.txt"
for i in 1 2; do
  if [ -n "${OLD:-}" ]; then
    (cd "$OLD" && PYTHONPATH=$PWD $PY "$ROOT/docs/bench/old_vs_new_step.py" "old" 1000) >> "$OUT/old_vs_new.txt" 2>&1
  fi
  (PYTHONPATH=$ROOT $PY docs/bench/old_vs_new_step.py "new-$(git rev-parse --short HEAD)" 1000) >> "$OUT/old_vs_new.txt" 2>&1
done
{ uptime; timeout 400 $PY -m commnav_cli bench env --steps 1000; uptime; } > "$OUT/bench_env.txt" 2>&1
{ uptime; timeout 120 $PY -m commnav_cli bench collect --instances 200000; uptime; } > "$OUT/bench_collect.txt" 2>&1
{ uptime; timeout 200 $PY -m commnav_cli bench train; uptime; } > "$OUT/bench_train.txt" 2>&1
if [ -n "${COMM_DATA:-}" ]; then
  { uptime; /usr/bin/time -f 'wall %e s user %U s' timeout 300 $PY -m commnav_cli pretrain-comm \
      --data "$COMM_DATA" --out "$OUT/pretrain-1m" --max-instances 1000000 --max-val 100000 --epochs 1 --force \
      2>&1 | tail -25; uptime; } > "$OUT/pretrain.txt" 2>&1
fi
