"""torchrun worker for tests/test_ppo.py: DD-PPO on the toy env; rank r saves its weights to OUT/rank{r}.pt.

Run: ``torchrun --standalone --nproc-per-node 2 tests/ppo_dist_worker.py OUT``."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from commnav.policies.distributed import Dist
from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.train_log import TrainLog
from tests.ppo_toy import toy_env_fns, toy_model


def main() -> None:
    out = Path(sys.argv[1])
    dist = Dist.from_env("cpu")
    model = toy_model(seed=dist.rank)  # different initial weights: the broadcast must align them
    args = PPOArgs(num_envs=4, rollout=16, vector_mode="sync", save_every=2, total_steps=4 * 16 * 4 * 2)
    log = TrainLog(out / "run", dist.is_main, tensorboard=False)
    run_ppo(args, model, toy_env_fns(4), out / "run", dist, log)
    log.close()
    torch.save(model.state_dict(), out / f"rank{dist.rank}.pt")
    dist.close()


if __name__ == "__main__":
    main()
