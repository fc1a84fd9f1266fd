#!/bin/bash
# docs/results/RESULTS.md: the 400 test episodes of every Table I / IV run (docs/results/paper/table1.sh), then Table III (3 humans,
# full and half speed) and Table II (COMM's message components masked at test time). Skips finished runs.
cd "$(dirname "$0")/../../.."  # the repository root
while [ ! -f runs/s5/DONE-train ]; do sleep 20; done
C=.venv/bin/commnav
E=(--episodes 400 --workers 2)
ev() { out=$1; shift; [ -f $out/episodes.csv ] || /usr/bin/time -f "%e s wall" $C eval "$@" "${E[@]}" --out $out > $out.log 2>&1; }
mkdir -p runs/s5/eval runs/s5/h3 runs/s5/masks
for s in ${SEEDS:-0 1 2}; do
  ev runs/s5/eval/ddppo-s$s --policy runs/s5/ddppo-s$s/policy.pt
  for p in ddppo comm comm-l sda ddppo-int; do ev runs/s5/eval/$p-ft-s$s --policy runs/s5/$p-ft-s$s/policy.pt; done
  ev runs/s5/eval/comm-l-ft-colloquial-s$s --policy runs/s5/comm-l-ft-s$s/policy.pt --verbaliser colloquial
  ev runs/s5/eval/socialnav-ddppo-s$s --policy runs/s5/ddppo-s$s/policy.pt --num-humans 1
  ev runs/s5/eval/socialnav-sda-ft-s$s --policy runs/s5/sda-ft-s$s/policy.pt --num-humans 1
done
echo done > runs/s5/DONE-eval-table1
for s in ${SEEDS:-0 1 2}; do
  for sp in 1.0 0.5; do
    ev runs/s5/h3/ddppo-s$s-speed$sp --policy runs/s5/ddppo-s$s/policy.pt --num-humans 3 --human-speed $sp
    for p in comm comm-l sda; do
      ev runs/s5/h3/$p-ft-s$s-speed$sp --policy runs/s5/$p-ft-s$s/policy.pt --num-humans 3 --human-speed $sp
    done
  done
done
echo done > runs/s5/DONE-eval-table3
for s in ${SEEDS:-0 1 2}; do
  for m in x_h x_t x_l x_d x_p x_p20 x_p50; do
    ev runs/s5/masks/comm-ft-s$s-no-$m --policy runs/s5/comm-ft-s$s/policy.pt --mask $m
  done
done
echo done > runs/s5/DONE-eval-table2
