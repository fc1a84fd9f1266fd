#!/bin/bash
# PPO after DAgger on one asker student (docs/results/comm_pays.md "PPO after DAgger"): SEED=N picks the
# seed (the student's and the PPO run's), RECIPE=plain | priv (privileged critic + time-to-collision
# shaping, ttc_coef 2). Trains both arms (message, masked twin), then evaluates each on the 400 test
# episodes (the twin blind, as trained). Run from anywhere; writes runs/s4/.
cd "$(dirname "$0")/../../../.."  # the repository root
MASK=x_h,x_t,x_l,x_d,x_p
s=${SEED:-0}; recipe=${RECIPE:-priv}
extra_ppo=(); tag=ppo
[ $recipe = priv ] && extra_ppo=(--ppo critic=privileged --ppo ttc_coef=2) && tag=ppopriv
for arm in msg masked; do
  src=runs/s3/ddppo-int-asker-$arm-s$s/policy.pt   # students/train.sh's output (or students/ddppo-int-asker-*)
  out=runs/s4/$tag-$arm-s$s
  extra=(); [ $arm = masked ] && extra=(--message-mask $MASK)
  res=(); [ -f $out/ppo/last.pt ] && res=(--resume)
  [ -f $out/policy.pt ] || .venv/bin/commnav finetune --from $src --policy ddppo-int --bc-steps 0 --ppo-steps 500000 \
      --num-envs 8 --workers 2 --seed $s --ppo lr=1e-4 --ppo critic_warmup=20 --ppo log_std=-1.6 "${extra_ppo[@]}" \
      "${extra[@]}" --out $out "${res[@]}"
  emask=(); [ $arm = masked ] && emask=(--mask $MASK)
  .venv/bin/commnav eval --policy $out/policy.pt --episodes 400 --workers 2 "${emask[@]}" --out runs/s4/eval-$tag-$arm-s$s
done
