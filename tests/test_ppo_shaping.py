"""Time-to-collision potential shaping (`--ppo ttc_coef`, policies/shaping.py): the ttc by hand, phi = 0 at
terminal states, the shaped return telescopes, off leaves the rewards alone, PPO logs the term."""

from __future__ import annotations

import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.shaping import (
    SHAPING_INFO_KEY,
    TTCShaping,
    shaped_env_fns,
    time_to_collision,
    ttc_potential,
)
from commnav.policies.train_log import TrainLog, read_train_log
from tests.ppo_toy import toy_env_fns, toy_model

REACH = 0.5  # robot radius + human radius in the hand cases


@pytest.mark.parametrize(
    "robot, robot_v, human, human_v, expected",
    [
        # head-on along x: 5 m apart, closing at 2 m/s, discs touch 0.5 m apart: (5 - 0.5) / 2
        ((0, 0), (1, 0), (5, 0), (-1, 0), 2.25),
        # a still robot, a person walking straight at it at 1 m/s from 3 m
        ((0, 0), (0, 0), (3, 0), (-1, 0), 2.5),
        # crossing paths that meet: relative position (2, -2), relative velocity (-1, 1): straight in
        ((0, 0), (1, 0), (2, -2), (0, 1), (math.sqrt(8) - 0.5) / math.sqrt(2)),
        # crossing paths that miss: closest approach sqrt(18 - 81/5) = 1.34 m > 0.5 m
        ((0, 0), (1, 0), (3, -3), (0, 2), math.inf),
        # receding, and both still
        ((0, 0), (0, 0), (3, 0), (1, 0), math.inf),
        ((0, 0), (0, 0), (3, 0), (0, 0), math.inf),
        # touching already (0.4 m < 0.5 m), even when moving apart
        ((1, 1), (0, 0), (1.4, 1), (1, 0), 0.0),
    ],
)
def test_time_to_collision_by_hand(robot, robot_v, human, human_v, expected):
    ttc = time_to_collision(robot, robot_v, human, human_v, REACH)
    assert ttc == pytest.approx(expected, rel=1e-12)
    if math.isfinite(ttc) and ttc > 0:  # at ttc the centres are reach apart
        gap = np.subtract(human, robot) + ttc * np.subtract(human_v, robot_v)
        assert np.hypot(*gap) == pytest.approx(REACH, rel=1e-12)


class WalkerWorld:
    """One still robot at the origin, people walking at constant velocities (what ttc reads)."""

    def __init__(self, humans, velocities):
        self.crowd = SimpleNamespace(positions=np.array(humans, float))
        self.velocities = np.array(velocities, float)

    def collision_motion(self, k):
        return (0.0, 0.0), (0.0, 0.0), self.crowd.positions[k].tolist(), self.velocities[k].tolist()


class WalkerEnv(gym.Env):
    """Reward 1 per step; people walk DT s per step; terminates after `end_at` steps, else a time limit."""

    DT = 0.5
    cfg = SimpleNamespace(robot_radius=0.3, human_radius=0.2)
    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self, end_at=None, limit=8):
        self.end_at, self.limit = end_at, limit
        self.reset()

    def reset(self, *, seed=None, options=None):
        self.world = WalkerWorld([(5.0, 0.0), (0.0, -2.0)], [(-1.0, 0.0), (0.0, -1.0)])  # in, away
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.world.crowd.positions += self.DT * self.world.velocities
        self.t += 1
        terminated = self.end_at is not None and self.t >= self.end_at
        return np.zeros(1, np.float32), 1.0, terminated, self.t >= self.limit, {}


def _phi_by_hand(distance, coef, horizon):
    """The walker's one closing person at `distance` m: ttc = distance - reach at 1 m/s."""
    return -coef * max(0.0, 1.0 - max(distance - REACH, 0.0) / horizon)


def _episode(env):
    env.reset()
    phis, terms, rewards = [env.phi], [], []
    while True:
        _, r, terminated, truncated, info = env.step(np.zeros(1))
        terms.append(info[SHAPING_INFO_KEY])
        rewards.append(r)
        phis.append(env.phi)
        if terminated or truncated:
            return phis, terms, rewards, terminated


@pytest.mark.parametrize("end_at", [5, None])  # terminated at step 5, or cut by the time limit at 8
def test_shaping_is_gamma_phi_next_minus_phi_and_zero_potential_at_terminal(end_at):
    coef, horizon, gamma = 2.0, 4.0, 0.9
    env = TTCShaping(WalkerEnv(end_at=end_at), coef, horizon, gamma)
    phis, terms, rewards, terminated = _episode(env)
    distances = [5.0 - WalkerEnv.DT * t for t in range(len(phis))]
    expected = [_phi_by_hand(d, coef, horizon) for d in distances]
    if terminated:
        expected[-1] = 0.0  # phi = 0 on the terminal state
    assert phis == pytest.approx(expected, abs=1e-12)
    assert phis[0] == 0.0 and phis[2] < 0  # far at first (ttc 4.5 s > 4 s), then closing in
    for t, term in enumerate(terms):
        assert term == pytest.approx(gamma * phis[t + 1] - phis[t], abs=1e-12)
        assert rewards[t] == pytest.approx(1.0 + term, abs=1e-12)
    # The discounted shaping telescopes: -phi(s_0), plus gamma^n phi(s_n) at a time-limit cut.
    n = len(terms)
    discounted = sum(gamma**t * term for t, term in enumerate(terms))
    assert discounted == pytest.approx(gamma**n * phis[-1] - phis[0], abs=1e-12)
    assert (phis[-1] == 0.0) == terminated


def test_ttc_potential_sums_over_people():
    world = WalkerWorld([(1.5, 0.0), (0.0, 1.5), (4, 4)], [(-1.0, 0.0), (0.0, -0.5), (0, 0)])
    # ttc 1.0 s and 2.0 s with horizon 4: (1 - 1/4) + (1 - 2/4); the still one adds nothing
    assert ttc_potential(world, 1.5, 4.0, REACH) == pytest.approx(-1.5 * (0.75 + 0.5))


def test_off_leaves_the_env_factories_alone_and_a_non_commnav_env_is_refused(tmp_path):
    fns = toy_env_fns(2)
    assert all(a is b for a, b in zip(shaped_env_fns(fns, 0.0, 2.0, 0.99), fns, strict=True))
    with pytest.raises(ValueError, match=r"--ppo ttc_coef needs CommNav envs.*set --ppo ttc_coef=0"):
        run_ppo(
            PPOArgs(num_envs=2, rollout=4, minibatches=1, vector_mode="sync", total_steps=8, ttc_coef=1.0),
            toy_model(),
            toy_env_fns(2),
            tmp_path,
        )
    for bad, match in (({"ttc_coef": -1.0}, "ttc_coef must be >= 0"), ({"ttc_horizon": 0.0}, "> 0 seconds")):
        with pytest.raises(ValueError, match=match):
            PPOArgs(**bad)


# --- on the real env ---------------------------------------------------------------------------------------
def _spec(scenes, **kw):
    from commnav.policies.dagger import TrainEnvSpec

    task = {"max_episode_steps": 30, "episode_success_steps": 30}
    return TrainEnvSpec("scan", "none", privileged=False, scenes_root=str(scenes), task_overrides=task, **kw)


def test_on_the_real_env_the_shaping_adds_to_the_rewards_and_telescopes(built_scenes_root):
    gamma = 0.99
    plain, shaped = _spec(built_scenes_root)(), TTCShaping(_spec(built_scenes_root)(), 1.0, 1e3, gamma)
    try:
        plain.reset(seed=4)
        shaped.reset(seed=4)
        phi0, terms, step = shaped.phi, [], 0
        while True:
            action = np.array([1.0, 0.3 * math.sin(step / 3)], np.float32)
            _, r_plain, term_a, trunc_a, _ = plain.step(action)
            _, r_shaped, term_b, trunc_b, info = shaped.step(action)
            assert (term_a, trunc_a) == (term_b, trunc_b)
            terms.append(info[SHAPING_INFO_KEY])
            assert r_shaped - terms[-1] == pytest.approx(r_plain, abs=1e-9)  # the env's own reward + the term
            step += 1
            if term_b or trunc_b:
                break
        assert any(t != 0 for t in terms)  # someone was closing in within the (long) horizon
        discounted = sum(gamma**t * x for t, x in enumerate(terms))
        last = 0.0 if term_b else shaped.phi
        assert discounted == pytest.approx(gamma ** len(terms) * last - phi0, abs=1e-9)
    finally:
        plain.close()
        shaped.close()


def test_ppo_logs_the_shaping_term_and_the_envs_own_rewards(tmp_path, built_scenes_root):
    from commnav.policies.nets import NetConfig, build_actor_critic

    fns = [_spec(built_scenes_root, num_humans=6)] * 2  # enough people that one comes at the robot
    env = fns[0]()
    space = env.observation_space
    env.close()
    rows = {}
    for coef in (0.0, 1.0):
        torch.manual_seed(0)
        model = build_actor_critic("ddppo", space, NetConfig(hidden=32, embed=32))
        with torch.no_grad():
            model.actor.bias[0] = 1.0  # drive forward: a moving robot meets people
        args = PPOArgs(
            num_envs=2, rollout=24, minibatches=1, vector_mode="sync", total_steps=48, ttc_coef=coef,
            ttc_horizon=1e3,
        )  # fmt: skip
        log = TrainLog(tmp_path / str(coef), tensorboard=False)
        run_ppo(args, model, fns, tmp_path / str(coef), log=log)
        log.close()
        rows[coef] = read_train_log(tmp_path / str(coef))[0]
    assert "shaping_mean" not in rows[0.0] and rows[1.0]["shaping_mean"] != 0
    # The first rollout is the same trajectory: the log's reward is the env's own in both runs.
    assert rows[1.0]["reward_mean"] == pytest.approx(rows[0.0]["reward_mean"], rel=1e-5, abs=1e-6)
    assert rows[1.0]["value_mean"] == rows[0.0]["value_mean"]
