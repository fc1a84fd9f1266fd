"""policies/nets.py: the learned policies' network family (shapes, recurrence, finetune, COMM input)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from commnav.policies.nets import (
    COMM_ESTIMATE_KEY,
    POLICY_INPUTS,
    CommFeature,
    NetConfig,
    build_actor_critic,
    env_requirements,
    obs_to_tensors,
    transfer_weights,
)
from commnav.tasks import comm as comm_lib

P = 100
LAYOUT = comm_lib.message_layout(P)
N_HUMANS = 2


def spaces(encoder: str = "scan") -> dict:
    f32 = np.float32
    s = {
        "gps_compass": gym.spaces.Box(-np.inf, np.inf, (3,), f32),
        "prev_action": gym.spaces.Box(-1, 1, (2,), f32),
        "target_identified": gym.spaces.Box(0, 1, (1,), f32),
        "comm": gym.spaces.Box(-np.inf, np.inf, (LAYOUT.dim,), f32),
        "humans_history": gym.spaces.Box(-np.inf, np.inf, (N_HUMANS, 20, 3), f32),
        COMM_ESTIMATE_KEY: gym.spaces.Box(-np.inf, np.inf, (4,), f32),
    }
    if encoder == "scan":
        s["scan_depth"] = gym.spaces.Box(0, 1, (32,), f32)
        s["scan_detector"] = gym.spaces.Box(0, 2, (32,), np.uint8)
    else:
        s["depth"] = gym.spaces.Box(0, 1, (24, 32, 1), f32)
        s["detector"] = gym.spaces.Box(0, 2, (24, 32, 1), np.uint8)
    return s


def random_obs(rng: np.random.Generator, n: int, encoder: str = "scan", lead: tuple = ()) -> dict:
    shape = (*lead, n)
    obs = {
        "gps_compass": rng.normal(size=(*shape, 3)),
        "prev_action": rng.uniform(-1, 1, (*shape, 2)),
        "target_identified": rng.integers(0, 2, (*shape, 1)),
        "comm": rng.normal(size=(*shape, LAYOUT.dim)),
        "humans_history": rng.normal(size=(*shape, N_HUMANS, 20, 3)),
        COMM_ESTIMATE_KEY: np.concatenate(
            [
                rng.uniform(0, 8, (*shape, 1)),
                rng.uniform(-3, 3, (*shape, 1)),
                rng.integers(0, 200, (*shape, 2)),
            ],
            axis=-1,
        ),
    }
    obs[COMM_ESTIMATE_KEY][..., 3] = rng.integers(0, 2, shape)
    if encoder == "scan":
        obs["scan_depth"] = rng.uniform(0, 1, (*shape, 32))
        obs["scan_detector"] = rng.integers(0, 3, (*shape, 32))
    else:
        obs["depth"] = rng.uniform(0, 1, (*shape, 24, 32, 1))
        obs["detector"] = rng.integers(0, 3, (*shape, 24, 32, 1))
    return obs


@pytest.mark.parametrize("policy", list(POLICY_INPUTS))
def test_act_shapes_every_config(policy):
    torch.manual_seed(0)
    model = build_actor_critic(policy, spaces(), NetConfig(hidden=32, embed=32))
    obs = obs_to_tensors(random_obs(np.random.default_rng(0), 5), model.keys)
    action, logp, value, state = model.act(obs, model.initial_state(5), torch.zeros(5))
    assert action.shape == (5, 2) and logp.shape == (5,) and value.shape == (5,)
    assert state.shape == (5, 32)
    assert torch.allclose(model.log_std, torch.full((2,), -1.0))
    assert torch.isfinite(logp).all()


def test_inputs_differ_per_config():
    keys = {
        p: set(build_actor_critic(p, spaces(), NetConfig(hidden=16, embed=16)).keys) for p in POLICY_INPUTS
    }
    assert "comm" in keys["ddppo-int"] and "comm" not in keys["ddppo"]
    assert "humans_history" in keys["sda"] and "humans_history" not in keys["ddppo"]
    assert COMM_ESTIMATE_KEY in keys["comm"] and COMM_ESTIMATE_KEY in keys["comm-l"]
    assert env_requirements("comm-l", NetConfig())["comm_mode"] == "language"
    assert env_requirements("sda", NetConfig())["privileged"]
    assert env_requirements("ddppo", NetConfig(encoder="cnn"))["obs_mode"] == "depth"


def test_missing_input_is_a_clear_error():
    s = spaces()
    del s["comm"]
    with pytest.raises(ValueError, match="comm_mode 'structured'"):
        build_actor_critic("ddppo-int", s, NetConfig())
    with pytest.raises(ValueError, match="unknown learned policy"):
        build_actor_critic("ppo", s, NetConfig())
    with pytest.raises(ValueError, match="unknown encoder"):
        NetConfig(encoder="vit")


@pytest.mark.parametrize(("encoder", "core"), [("scan", "gru"), ("scan", "lstm"), ("cnn", "gru")])
def test_episode_start_resets_the_state(encoder, core):
    torch.manual_seed(1)
    model = build_actor_critic("ddppo", spaces(encoder), NetConfig(encoder=encoder, core=core, hidden=24))
    obs = obs_to_tensors(random_obs(np.random.default_rng(1), 3, encoder), model.keys)
    fresh = model.act(obs, model.initial_state(3), torch.zeros(3), deterministic=True)
    stale = torch.randn(3, model.state_size)
    kept = model.act(obs, stale, torch.zeros(3), deterministic=True)
    reset = model.act(obs, stale, torch.tensor([1.0, 0.0, 1.0]), deterministic=True)
    for i in (0, 2):
        assert torch.allclose(reset[0][i], fresh[0][i]) and torch.allclose(reset[3][i], fresh[3][i])
    assert torch.allclose(reset[0][1], kept[0][1])
    assert not torch.allclose(kept[0][0], fresh[0][0])  # the state matters at all


@pytest.mark.parametrize(("policy", "core"), [("ddppo", "gru"), ("ddppo-int", "lstm"), ("sda", "gru")])
def test_evaluate_actions_matches_act_step_by_step(policy, core):
    torch.manual_seed(2)
    T, N = 9, 4
    model = build_actor_critic(policy, spaces(), NetConfig(core=core, hidden=32, embed=32))
    rng = np.random.default_rng(2)
    seq = obs_to_tensors(random_obs(rng, N, lead=(T,)), model.keys)
    starts = torch.zeros(T, N)
    starts[0] = 1.0
    starts[3, 1] = 1.0
    starts[6, [0, 2]] = 1.0
    state0 = torch.randn(N, model.state_size)
    state, logps, values, actions = state0, [], [], []
    with torch.no_grad():
        for t in range(T):
            a, lp, v, state = model.act({k: x[t] for k, x in seq.items()}, state, starts[t])
            actions.append(a)
            logps.append(lp)
            values.append(v)
        logp, entropy, value = model.evaluate_actions(seq, state0, starts, torch.stack(actions))
    assert logp.shape == (T, N) and entropy.shape == (T, N)
    assert torch.allclose(logp, torch.stack(logps), atol=1e-5)
    assert torch.allclose(value, torch.stack(values), atol=1e-5)


def test_comm_branch_zero_init_leaves_a_loaded_policy_unchanged():
    torch.manual_seed(3)
    cfg = NetConfig(hidden=32, embed=32)
    src = build_actor_critic("ddppo", spaces(), cfg)
    dst = build_actor_critic("comm", spaces(), cfg)
    obs = obs_to_tensors(random_obs(np.random.default_rng(3), 6), dst.keys)
    before = dst.act(obs, dst.initial_state(6), torch.ones(6), deterministic=True)
    assert transfer_weights(dst, src.state_dict()) == ["comm_estimate"]
    a_src, _, v_src, s_src = src.act(obs, src.initial_state(6), torch.ones(6), deterministic=True)
    a_dst, _, v_dst, s_dst = dst.act(obs, dst.initial_state(6), torch.ones(6), deterministic=True)
    assert torch.equal(a_src, a_dst) and torch.equal(v_src, v_dst) and torch.equal(s_src, s_dst)
    assert not torch.allclose(before[0], a_dst)  # the weights did move
    # ... and the new branch learns: its input reaches the gradient.
    a, _, _, _ = dst.act(obs, dst.initial_state(6), torch.ones(6), deterministic=True)
    a.sum().backward()
    assert dst.branches["comm_estimate"].net[-1].weight.grad.abs().sum() > 0


def test_transfer_weights_rejects_another_architecture():
    src = build_actor_critic("ddppo", spaces(), NetConfig(hidden=32))
    dst = build_actor_critic("comm", spaces(), NetConfig(hidden=48))
    with pytest.raises(ValueError, match="shape"):
        transfer_weights(dst, src.state_dict())
    wide = build_actor_critic("sda", spaces(), NetConfig(hidden=32))
    with pytest.raises(ValueError, match="lacks"):
        transfer_weights(build_actor_critic("comm", spaces(), NetConfig(hidden=32)), wide.state_dict())


class FakeComm:
    """A COMM that always answers (1, 0, 0) in the speaker frame."""

    kind = "structured"
    path_length = P

    def __init__(self):
        self.calls = 0

    def estimate(self, fields):
        self.calls += 1
        return np.array([1.0, 0.0, 0.0], dtype=np.float32)


def message(age: int, speaker=(2.0, 0.0, math.pi / 2), x_h=1.0) -> np.ndarray:
    c = np.zeros(LAYOUT.dim, dtype=np.float32)
    c[LAYOUT["valid"]] = 1.0
    c[LAYOUT["age"]] = age
    c[LAYOUT["x_h"]] = x_h
    c[LAYOUT["speaker_pose"]] = speaker
    return c


def test_comm_feature_holds_the_estimate_and_follows_the_robot():
    comm = FakeComm()
    feat = CommFeature(comm)
    none = feat({"gps_compass": np.zeros(3), "comm": np.zeros(LAYOUT.dim, np.float32)})
    assert np.array_equal(none, np.zeros(4))
    # Speaker 2 m ahead facing left; the target 1 m ahead of the speaker: (2, 1) in the robot frame.
    f0 = feat({"gps_compass": np.zeros(3), "comm": message(0)})
    assert np.allclose(f0, [math.hypot(2, 1), math.atan2(1, 2), 0, 1], atol=1e-6)
    # The robot drives to (2, 0) and turns left: the estimate is 1 m straight ahead, 5 steps old.
    for age in range(1, 6):
        f = feat({"gps_compass": np.array([2.0, 0.0, math.pi / 2]), "comm": message(age)})
    assert np.allclose(f, [1.0, 0.0, 5, 1], atol=1e-6)
    assert comm.calls == 1  # COMM runs once per message, not per step
    # "I have not seen them": held, but not usable.
    f = feat({"gps_compass": np.zeros(3), "comm": message(0, x_h=0.0)})
    assert f[3] == 0.0 and f[2] == 0
    feat.reset()
    assert np.array_equal(feat({"gps_compass": np.zeros(3), "comm": message(3)}), np.zeros(4))


def test_comm_feature_with_the_shipped_comm():
    from commnav.policies.comm_net import load_comm

    feat = CommFeature(load_comm("policies/checkpoints/comm_st_mlp.pt"))
    f = feat({"gps_compass": np.zeros(3), "comm": message(0)})
    assert f.shape == (4,) and np.isfinite(f).all() and f[3] == 1.0
