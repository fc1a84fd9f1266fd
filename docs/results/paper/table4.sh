#!/bin/bash
# docs/results/RESULTS.md, Table IV: COMM (Train), the COMM input from step 0, DAgger from the asker for the fine-tuned
# COMM's whole budget (1,200,000 base + 204,800 fine-tune = 1,404,800 steps), 3 seeds; then its eval.
cd "$(dirname "$0")/../../.."  # the repository root
while [ ! -f ${WAIT:-runs/s5/DONE-eval-table2} ]; do sleep 20; done
for s in ${SEEDS:-0 1 2}; do
  out=runs/s5/comm-train-s$s
  res=(); [ -f $out/dagger/last.pt ] && res=(--resume)
  [ -f $out/policy.pt ] || /usr/bin/time -f "%e s wall" .venv/bin/commnav train --policy comm --teacher asker --bc-steps 1404800 \
      --num-envs 8 --workers 2 --seed $s --dagger overlap=true --out $out "${res[@]}" > runs/s5/train-comm-train-s$s.log 2>&1
  [ -f runs/s5/eval/comm-train-s$s/episodes.csv ] || .venv/bin/commnav eval --policy $out/policy.pt --episodes 400 --workers 2 \
      --out runs/s5/eval/comm-train-s$s > runs/s5/eval/comm-train-s$s.log 2>&1
done
echo done > runs/s5/DONE-table4
