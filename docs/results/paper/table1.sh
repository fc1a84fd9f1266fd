#!/bin/bash
# docs/results/RESULTS.md: the Table I runs, the asker recipe: per seed a DDPPO base (DAgger 1.2 M steps from asker-masked),
# then fine-tunes from it (204,800 DAgger steps each, the student driving): COMM, COMM_L (precise), SDA,
# DDPPO w/ Interaction (teacher asker), DDPPO continued (teacher asker-masked: Table IV's "trained longer").
# Resumable: every stage is skipped when its policy.pt exists; a killed DAgger resumes.
cd "$(dirname "$0")/../../.."  # the repository root
WAIT=${WAIT:-}
[ -n "$WAIT" ] && while [ ! -f $WAIT ]; do sleep 20; done
C=.venv/bin/commnav
T="/usr/bin/time -f %e_s_wall"
FT=(--bc-steps 204800 --num-envs 8 --workers 2 --bc-beta-fraction 0 --dagger overlap=true)
for s in ${SEEDS:-0 1 2}; do
  base=runs/s5/ddppo-s$s
  res=(); [ -f $base/dagger/last.pt ] && res=(--resume)
  [ -f $base/policy.pt ] || $T $C train --policy ddppo --teacher asker-masked --bc-steps 1200000 --num-envs 8 --workers 2 \
      --seed $s --dagger overlap=true --out $base "${res[@]}" > runs/s5/train-ddppo-s$s.log 2>&1
  for m in comm:asker comm-l:asker sda:asker-masked ddppo-int:asker ddppo:asker-masked; do
    p=${m%%:*}; t=${m##*:}; out=runs/s5/$p-ft-s$s
    extra=(); [ $p = comm-l ] && extra=(--verbaliser precise --comm policies/checkpoints/comm_l_precise.pt)
    res=(); [ -f $out/dagger/last.pt ] && res=(--resume)
    [ -f $out/policy.pt ] || $T $C finetune --from $base/policy.pt --policy $p --teacher $t "${FT[@]}" --seed $s \
        "${extra[@]}" --out $out "${res[@]}" > runs/s5/train-$p-ft-s$s.log 2>&1
  done
done
echo done > runs/s5/DONE-train
