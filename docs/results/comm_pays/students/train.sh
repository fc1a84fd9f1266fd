#!/bin/bash
# DAgger students of the asker, message arm and masked-message twin; SEED=N picks the seed (default 0).
cd "$(dirname "$0")/../../../.."  # the repository root
MASK=x_h,x_t,x_l,x_d,x_p
STEPS=${STEPS:-1200000}
common=(--policy ddppo-int --teacher asker --bc-steps $STEPS --num-envs 8 --workers 2 --seed ${SEED:-0} --dagger overlap=true)
for arm in msg masked; do
  out=runs/s3/ddppo-int-asker-$arm-s${SEED:-0}
  extra=(); [ $arm = masked ] && extra=(--message-mask $MASK)
  res=(); [ -f $out/dagger/last.pt ] && res=(--resume)
  /usr/bin/time -f "%e s wall" .venv/bin/commnav train "${common[@]}" "${extra[@]}" --out $out "${res[@]}" > runs/s3/train-$arm-s${SEED:-0}.log 2>&1
done
for arm in msg masked; do
  out=runs/s3/ddppo-int-asker-$arm-s${SEED:-0}
  extra=(); [ $arm = masked ] && extra=(--mask $MASK)
  /usr/bin/time -f "%e s wall" .venv/bin/commnav eval --policy $out/policy.pt --episodes 400 --workers 2 "${extra[@]}" --out runs/s3/eval-$arm-s${SEED:-0} > runs/s3/eval-$arm-s${SEED:-0}.log 2>&1
done
echo done > runs/s3/DONE-s${SEED:-0}
