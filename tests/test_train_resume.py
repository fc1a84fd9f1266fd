"""Bit-for-bit --resume (TRAIN_CONTRACT item 7) on the real CommNav env: a run stopped after its first
checkpoint and resumed ends with exactly the weights (and log) of the uninterrupted run."""

from __future__ import annotations

import pytest
import torch

from commnav.policies.checkpoint import CheckpointError, load_checkpoint
from commnav.policies.nets import NetConfig, build_actor_critic, env_requirements
from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.train_log import TrainLog, read_train_log
from commnav.tasks.vector import env_factory

NET = NetConfig(hidden=32, embed=32)
# 2 envs x 24 steps per update, 5 updates, a sync point every 2: the kill comes after update 3, so
# the resume repeats update 3 from the checkpoint at 2 and ends off the save grid (final save at 5).
UPDATES, SAVE_EVERY, STOP_AFTER = 5, 2, 3


class Stop(Exception):
    pass


def env_fns(scenes_root, n=2):
    kw = {**env_requirements("ddppo", NET), "scenes_root": str(scenes_root), "split": "train"}
    return [env_factory("CommNav-v0", **kw) for _ in range(n)]


def model_for(fns, seed):
    env = fns[0]()
    torch.manual_seed(seed)
    model = build_actor_critic("ddppo", env.observation_space, NET)
    env.close()
    return model


def args(**kw):
    base = dict(
        num_envs=2, rollout=24, vector_mode="sync", save_every=SAVE_EVERY, total_steps=2 * 24 * UPDATES
    )
    return PPOArgs(**{**base, **kw})


def comparable(rows):
    return [
        {k: v for k, v in r.items() if k not in ("time", "steps_per_s") and not k.startswith("time/")}
        for r in rows
    ]


def test_resume_after_a_kill_is_bit_for_bit(tmp_path, built_scenes_root):
    fns = env_fns(built_scenes_root)
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"

    log = TrainLog(full_dir, tensorboard=False)
    full = model_for(fns, seed=0)
    run_ppo(args(), full, fns, full_dir, log=log)
    log.close()

    def stop(update, model):
        if update == STOP_AFTER:
            raise Stop  # the process dies here: update 3 is done but not checkpointed

    log = TrainLog(cut_dir, tensorboard=False)
    with pytest.raises(Stop):
        run_ppo(args(), model_for(fns, seed=0), fns, cut_dir, log=log, after_update=stop)
    log.close()
    assert load_checkpoint(cut_dir / "last.pt")["train"]["update"] == 2
    assert [r["update"] for r in read_train_log(cut_dir)] == [1, 2, 3]

    # A fresh process would build a fresh model: other initial weights, all replaced by the checkpoint.
    log = TrainLog(cut_dir, tensorboard=False, resume=True)
    resumed = model_for(fns, seed=123)
    run_ppo(args(), resumed, fns, cut_dir, log=log, start_checkpoint=cut_dir / "last.pt")
    log.close()

    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert comparable(read_train_log(cut_dir)) == comparable(read_train_log(full_dir))
    ca, cb = (load_checkpoint(d / "last.pt") for d in (full_dir, cut_dir))
    assert ca["train"] == cb["train"] and ca["train"]["update"] == UPDATES
    assert all(torch.equal(ca["model"][k], cb["model"][k]) for k in ca["model"])


def test_resume_with_other_settings_is_one_clear_error(tmp_path):
    from tests.ppo_toy import toy_env_fns, toy_model

    toy = dict(num_envs=4, rollout=8, vector_mode="sync", save_every=2, total_steps=4 * 8 * 2)
    run_ppo(PPOArgs(**toy), toy_model(), toy_env_fns(4), tmp_path)
    with pytest.raises(CheckpointError, match=r"other settings \(--lr 0.00025 -> 0.001\)"):
        run_ppo(
            PPOArgs(**toy, lr=1e-3),
            toy_model(),
            toy_env_fns(4),
            tmp_path,
            start_checkpoint=tmp_path / "last.pt",
        )
    # Longer runs are fine: total_steps may grow on resume.
    run_ppo(
        PPOArgs(**{**toy, "total_steps": 4 * 8 * 3}),
        toy_model(),
        toy_env_fns(4),
        tmp_path,
        start_checkpoint=tmp_path / "last.pt",
    )
    assert load_checkpoint(tmp_path / "last.pt")["train"]["update"] == 3
