"""torchrun worker for tests/test_ppo.py: DD-PPO on the toy env; rank r saves its weights to OUT/rank{r}.pt.

Run: ``torchrun --standalone --nproc-per-node 2 tests/ppo_dist_worker.py OUT [--diverge]``. With
``--diverge`` rank 1's first env returns a NaN reward in update 3 and each rank writes the divergence
message it stopped with to OUT/rank{r}.txt (PPO, then DAgger on the same toy env: OUT/dagger_rank{r}.txt)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch

from commnav.policies import dagger
from commnav.policies.distributed import Dist
from commnav.policies.divergence import TrainingDiverged
from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.train_log import TrainLog
from tests.ppo_toy import teacher_toy_env_fns, toy_env_fns, toy_model


def main() -> None:
    out = Path(sys.argv[1])
    diverge = "--diverge" in sys.argv
    dist = Dist.from_env("cpu")
    model = toy_model(seed=dist.rank)  # different initial weights: the broadcast must align them
    args = PPOArgs(num_envs=4, rollout=16, vector_mode="sync", save_every=2, total_steps=4 * 16 * 4 * 2)
    log = TrainLog(out / "run", dist.is_main, tensorboard=False)
    fns = toy_env_fns(4)
    if diverge:  # the NaN must stay on rank 1: no all-reduced reward or advantage statistics
        args = dataclasses.replace(args, norm_reward=False, norm_adv=False)
    if diverge and dist.rank == 1:
        fns = toy_env_fns(1, nan_reward_at=16 * 2 + 5) + toy_env_fns(3)
    try:
        run_ppo(args, model, fns, out / "run", dist, log)
    except TrainingDiverged as exc:
        (out / f"rank{dist.rank}.txt").write_text(str(exc))
    log.close()
    if diverge:
        dagger_diverges(out, dist)
    if not diverge:
        torch.save(model.state_dict(), out / f"rank{dist.rank}.pt")
    dist.close()


def dagger_diverges(out: Path, dist: Dist) -> None:
    """DAgger on the toy env whose loss turns NaN on rank 1 only, in iteration 3 (one step each)."""
    calls = {"n": 0}
    real = dagger._loss

    def poisoned(model, chunk, kind):
        calls["n"] += 1
        loss = real(model, chunk, kind)
        return loss * float("nan") if dist.rank == 1 and calls["n"] > 3 else loss

    dagger._loss = poisoned
    args = dagger.DAggerArgs(steps=2 * 8 * 2 * 6, rollout=8, replay=1, epochs=1, save_every=2)
    try:
        dagger.run_dagger(args, toy_model(), teacher_toy_env_fns(2), out / "dagger", dist, workers=1)
    except TrainingDiverged as exc:
        (out / f"dagger_rank{dist.rank}.txt").write_text(str(exc))


if __name__ == "__main__":
    main()
