#!/bin/bash
# Issue 18 item 3, first pair: DAgger students of the asker, message arm and masked-message twin, seed 0.
cd /work/main
MASK=x_h,x_t,x_l,x_d,x_p
STEPS=${STEPS:-1500000}
common=(--policy ddppo-int --teacher asker --bc-steps $STEPS --num-envs 8 --workers 2 --seed 0 --dagger overlap=true)
for arm in msg masked; do
  out=runs/s3/ddppo-int-asker-$arm-s0
  extra=(); [ $arm = masked ] && extra=(--message-mask $MASK)
  res=(); [ -f $out/dagger/last.pt ] && res=(--resume)
  /usr/bin/time -f "%e s wall" .venv/bin/commnav train "${common[@]}" "${extra[@]}" --out $out "${res[@]}" > runs/s3/train-$arm.log 2>&1
done
for arm in msg masked; do
  out=runs/s3/ddppo-int-asker-$arm-s0
  extra=(); [ $arm = masked ] && extra=(--mask $MASK)
  /usr/bin/time -f "%e s wall" .venv/bin/commnav eval --policy $out/policy.pt --episodes 400 --workers 2 "${extra[@]}" --out runs/s3/eval-$arm-s0 > runs/s3/eval-$arm.log 2>&1
done
echo done > runs/s3/DONE
