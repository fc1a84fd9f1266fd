"""policies/dagger.py and policies/train.py at tiny scale: the teacher in the env, DAgger learning,
bit-for-bit resume, the NaN guard, finetune loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from commnav.policies import dagger as dagger_mod
from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.dagger import DAggerArgs, TeacherWrapper, TrainEnvSpec, TrainingDiverged, run_dagger
from commnav.policies.distributed import Dist
from commnav.policies.nets import NetConfig, build_actor_critic, obs_keys

SMALL = NetConfig(hidden=32, embed=32)


class RowLog:
    """A TrainLog stand-in that keeps the rows."""

    def __init__(self):
        self.rows = []

    def log_update(self, row):
        self.rows.append(row)

    def rewind(self, update, steps, phase=None):
        self.rows = [r for r in self.rows if r["update"] <= update]


def spec(root, policy="ddppo", teacher="explorer", comm_mode="none") -> TrainEnvSpec:
    return TrainEnvSpec(
        obs_mode="scan", comm_mode=comm_mode, privileged=False, teacher=teacher, scenes_root=str(root)
    )


def tiny_model(root, policy="ddppo"):
    env = spec(root, teacher=None)()
    spaces = {k: env.observation_space[k] for k in obs_keys(policy, SMALL)}
    env.close()
    torch.manual_seed(0)
    return build_actor_critic(policy, spaces, SMALL)


def test_teacher_in_the_env_is_the_explorer_on_the_same_trajectory(built_scenes_root):
    """Driven by its own labels, the wrapped teacher acts exactly as the explorer does in eval (same
    privileged map view, fed every step): it follows the actual trajectory."""
    from commnav.policies import make_policy
    from commnav.policies.base import MapView
    from commnav.policies.dagger import reset_policy
    from commnav.tasks.env import CommNavEnv

    env = spec(built_scenes_root, teacher="explorer-comm", comm_mode="structured")()
    assert isinstance(env, TeacherWrapper)
    plain = CommNavEnv(obs_mode="state", comm_mode="structured", scenes_root=built_scenes_root)
    obs, info = env.reset(seed=3)
    pobs, pinfo = plain.reset(seed=3)
    w = plain.world
    ref = make_policy("explorer-comm", plain.cfg)
    reset_policy(ref, 3, MapView(w.scene.navgrid, w.geodesic, np.array(w.episode.robot_start)))
    for _ in range(120):
        expected = np.clip(ref.act(pobs, pinfo), -1, 1)
        np.testing.assert_allclose(info["teacher_action"], expected, atol=1e-6)
        obs, _, te, tr, info = env.step(info["teacher_action"])
        pobs, _, pte, ptr, pinfo = plain.step(expected)
        assert (te, tr) == (pte, ptr)
        if te or tr:
            break
    assert "scan_depth" in obs and "humans" in obs  # the student's inputs and the teacher's
    env.close()
    plain.close()


def run(root, tmp, args, log=None, **kw):
    model = tiny_model(root)
    fns = [spec(root)] * 2
    run_dagger(args, model, fns, tmp, Dist(), log, workers=1, meta={"policy": "ddppo"}, **kw)
    return model


def test_dagger_learns_the_teacher(built_scenes_root, tmp_path):
    log = RowLog()
    args = DAggerArgs(
        steps=2 * 16 * 8, rollout=16, lr=3e-3, replay=8, epochs=4, beta_fraction=0.5, save_every=4
    )
    trained = run(built_scenes_root, tmp_path, args, log)
    assert len(log.rows) == 8
    assert log.rows[0]["beta"] == 1.0 and log.rows[-1]["beta"] == 0.0  # teacher -> student
    assert all(r["steps_per_s"] > 0 and "sps" not in r for r in log.rows)  # PPO's throughput key
    ck = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ck["train"]["done"] and ck["train"]["env_steps"] == 2 * 16 * 8
    assert ck["config"]["policy"] == "ddppo" and ck["config"]["dagger"]["rollout"] == 16
    # The imitation loss over every labelled step (all 8 rollouts are in the replay buffer) fell.
    data = dagger_mod._unpack_replay(ck["train"]["replay"])
    assert len(data) == 8
    with torch.no_grad():
        before = np.mean([float(dagger_mod._loss(tiny_model(built_scenes_root), c, "mse")) for c in data])
        after = np.mean([float(dagger_mod._loss(trained, c, "mse")) for c in data])
    assert after < 0.6 * before, (before, after)


def test_resume_is_bit_for_bit(built_scenes_root, tmp_path):
    args = DAggerArgs(
        steps=2 * 8 * 4, rollout=8, lr=1e-3, replay=3, epochs=1, beta_fraction=1.0, save_every=2
    )
    full = run(built_scenes_root, tmp_path / "full", args)
    stopped = run(built_scenes_root, tmp_path / "killed", args, stop_after=2)
    ck = load_checkpoint(tmp_path / "killed" / "last.pt", kind="policy")
    assert ck["train"]["iteration"] == 2 and not ck["train"]["done"]
    assert any(
        not torch.equal(a, b)
        for a, b in zip(full.state_dict().values(), stopped.state_dict().values(), strict=True)
    )
    resumed = run(built_scenes_root, tmp_path / "killed", args, resume=True)
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), k


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_checkpoint(
    built_scenes_root, tmp_path, monkeypatch
):
    calls = {"n": 0}
    real = dagger_mod._loss

    def poisoned(model, chunk, kind):
        calls["n"] += 1
        loss = real(model, chunk, kind)
        return loss * float("nan") if calls["n"] > 3 else loss  # iterations 0-2 fine (1 step each)

    monkeypatch.setattr(dagger_mod, "_loss", poisoned)
    args = DAggerArgs(steps=2 * 8 * 6, rollout=8, replay=1, epochs=1, save_every=2)
    with pytest.raises(TrainingDiverged, match=r"loss is nan at iteration 3.*last good checkpoint"):
        run(built_scenes_root, tmp_path, args)
    ck = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ck["train"]["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in ck["model"].values())


def test_bad_dagger_args_are_clear_errors():
    """The messages name the command-line flags (--bc-*, or --dagger KEY=VALUE), not the fields."""
    with pytest.raises(ValueError, match="--bc-beta-fraction 2.0 is out of range"):
        DAggerArgs(beta_fraction=2.0)
    with pytest.raises(ValueError, match="--dagger max_grad_norm 0.0 is out of range"):
        DAggerArgs(max_grad_norm=0.0)
    with pytest.raises(ValueError, match="unknown --bc-loss 'l1'"):
        DAggerArgs(loss="l1")


def test_train_then_finetune_comm(built_scenes_root, tmp_path):
    from commnav.policies.learned import LearnedPolicy
    from commnav.policies.train import finetune, train

    tiny = DAggerArgs(rollout=8, replay=2, epochs=1, save_every=2)
    common = dict(dagger=tiny, num_envs=2, workers=1, scenes_root=built_scenes_root, net_cfg=SMALL)
    base = train("ddppo", tmp_path / "ddppo", bc_steps=32, log_progress=False, **common)
    ft = finetune(base, tmp_path / "comm", policy="comm", bc_steps=32, log_progress=False, **common)
    ck = load_checkpoint(ft, kind="policy")
    assert ck["config"]["recipe"] == "finetune(dagger)" and ck["config"]["finetuned_from"] == str(base)
    assert ck["config"]["teacher"] == "explorer-comm" and "comm" in ck and "optimizer" not in ck
    policy = LearnedPolicy.from_checkpoint(ft)
    assert (policy.obs_mode, policy.comm_mode, policy.privileged) == ("scan", "structured", False)
    with pytest.raises(ValueError, match="source's network"):
        finetune(
            base, tmp_path / "x", policy="comm", bc_steps=8, **{**common, "net_cfg": NetConfig(hidden=48)}
        )
    with pytest.raises(ValueError, match="--policy must be one of"):
        finetune(ft, tmp_path / "y", policy="ddppo", bc_steps=8, **common)  # cannot drop an input
    again = finetune(ft, tmp_path / "comm2", policy="comm", bc_steps=8, log_progress=False, **common)
    assert load_checkpoint(again, kind="policy")["config"]["comm_checkpoint"].endswith("source_comm.pt")
    kept = load_checkpoint(again, kind="policy")["comm"]["model"]  # it keeps the COMM it was trained with
    assert all(torch.equal(kept[k], v) for k, v in ck["comm"]["model"].items())


def test_finetune_continues_the_same_policy_with_ppo(built_scenes_root, tmp_path):
    """PPO after a DAgger student from its checkpoint: same network, anchored to the start."""
    from commnav.policies.ppo import PPOArgs
    from commnav.policies.train import finetune, train

    tiny = DAggerArgs(rollout=8, replay=2, epochs=1, save_every=2)
    common = dict(num_envs=2, workers=1, scenes_root=built_scenes_root, net_cfg=SMALL, log_progress=False)
    base = train("ddppo", tmp_path / "ddppo", bc_steps=16, dagger=tiny, **common)
    ppo = PPOArgs(rollout=8, epochs=1, minibatches=1, save_every=1, vector_mode="sync", anchor_coef=10.0)
    out = finetune(base, tmp_path / "ppo", policy="ddppo", bc_steps=0, ppo_steps=16, ppo_args=ppo, **common)
    ck = load_checkpoint(out, kind="policy")
    assert ck["config"]["recipe"] == "finetune(ppo)" and ck["config"]["finetuned_from"] == str(base)
    start = load_checkpoint(base, kind="policy")["model"]
    anchor = load_checkpoint(tmp_path / "ppo" / "ppo" / "last.pt", kind="policy")["anchor_model"]
    assert all(torch.equal(anchor[k], v) for k, v in start.items())  # anchored to the loaded student
    assert any(not torch.equal(start[k], v) for k, v in ck["model"].items())


def test_dagger_then_ppo(built_scenes_root, tmp_path):
    """The default recipe: DAgger, then PPO continues from the student's weights (policies.ppo)."""
    from commnav.policies.ppo import PPOArgs
    from commnav.policies.train import train

    tiny = DAggerArgs(rollout=8, replay=2, epochs=1, save_every=2)
    ppo = PPOArgs(rollout=8, epochs=1, minibatches=1, save_every=1, vector_mode="sync")
    out = train(
        "ddppo", tmp_path, bc_steps=16, ppo_steps=16, dagger=tiny, ppo_args=ppo, num_envs=2, workers=1,
        scenes_root=built_scenes_root, net_cfg=SMALL, log_progress=False,
    )  # fmt: skip
    ck = load_checkpoint(out, kind="policy")
    assert ck["config"]["recipe"] == "dagger+ppo"
    student = load_checkpoint(tmp_path / "dagger" / "last.pt", kind="policy")["model"]
    ppo_last = load_checkpoint(tmp_path / "ppo" / "last.pt", kind="policy")["model"]
    assert all(torch.equal(ck["model"][k], v) for k, v in ppo_last.items())
    assert any(not torch.equal(student[k], v) for k, v in ppo_last.items())  # PPO moved the weights
    from commnav.policies.train_log import read_train_log

    assert {r["phase"] for r in read_train_log(tmp_path)} == {"dagger", "ppo"}


# --- divergence (policies/divergence.py): one line, the last good checkpoint kept ---
def test_an_overflowing_learning_rate_is_a_one_line_stop(built_scenes_root, tmp_path):
    # --bc-lr 1e38: Adam's first step (lr / 0.1) overflows float32 inside torch (was its traceback).
    args = DAggerArgs(steps=2 * 8 * 4, rollout=8, lr=1e38, replay=1, epochs=1, save_every=2)
    with pytest.raises(TrainingDiverged) as err:
        run(built_scenes_root, tmp_path, args)
    msg = str(err.value)
    assert "\n" not in msg and "optimizer step overflows float32" in msg and "--bc-lr" in msg, msg


def test_huge_learning_rate_stops_and_keeps_the_last_good_checkpoint(
    built_scenes_root, tmp_path, monkeypatch
):
    real = dagger_mod.DAggerStage.update

    def lr_jumps(self, it, chunk, guard):  # a good start, then lr 1e30 from iteration 2 on
        if it == 2:
            for g in self.opt.param_groups:
                g["lr"] = 1e30
        return real(self, it, chunk, guard)

    monkeypatch.setattr(dagger_mod.DAggerStage, "update", lr_jumps)
    args = DAggerArgs(steps=2 * 8 * 6, rollout=8, replay=1, epochs=1, save_every=2)
    with pytest.raises(TrainingDiverged) as err:
        run(built_scenes_root, tmp_path, args)
    assert "\n" not in str(err.value) and "at iteration 3" in str(err.value), err.value
    ck = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ck["train"]["iteration"] == 2 and all(torch.isfinite(v).all() for v in ck["model"].values())


def test_non_finite_weights_are_never_checkpointed(built_scenes_root, tmp_path, monkeypatch):
    real = dagger_mod.DAggerStage.update

    def poisoned(self, it, chunk, guard):
        stats = real(self, it, chunk, guard)
        if it == 1:  # the update of iteration 1 left a NaN weight (finite loss and gradient)
            with torch.no_grad():
                self.model.critic.bias.fill_(float("nan"))
        return stats

    monkeypatch.setattr(dagger_mod.DAggerStage, "update", poisoned)
    args = DAggerArgs(steps=2 * 8 * 4, rollout=8, replay=1, epochs=1, save_every=2)
    with pytest.raises(
        TrainingDiverged, match=r"weight critic.bias is non-finite at iteration 1.*no checkpoint"
    ):
        run(built_scenes_root, tmp_path, args)
    assert not (tmp_path / "last.pt").exists()


def test_one_reset_protocol_for_teacher_eval_and_collect():
    """policies/base.py reset_policy is the one: the map only for a policy that requires it, built lazily."""
    from commnav.eval import api, worker
    from commnav.policies import base

    assert dagger_mod.reset_policy is base.reset_policy

    class Probe:
        def __init__(self, requires):
            self.requires, self.got = frozenset(requires), None

        def reset(self, seed, map_view):
            self.got = (seed, map_view)

    built = []
    for requires, want in (({"map"}, "view"), ((), None)):
        p = Probe(requires)
        base.reset_policy(p, 7, lambda: built.append(1) or "view")
        assert p.got == (7, want)
    assert built == [1]  # not built for the policy without "map"
    p = Probe({"map"})
    worker.reset_policy(p, "env", 3, lambda env: f"view of {env}")
    assert p.got == (3, "view of env")
    assert api.reset_policy.__doc__ and "policies/base.py reset_policy" in api.reset_policy.__doc__
