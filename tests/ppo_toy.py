"""A tiny env with the `ddppo` network's observation keys, for PPO tests that must run in seconds.

Each step shows a target point (u, v) in [0, 1]^2 in the first two scan columns; the reward is
-||a - (2u - 1, 2v - 1)||^2, so a policy that learns to read the scan earns more. Episodes last
EPISODE_STEPS steps (a time-limit truncation); the final info carries "episode_metrics" like CommNav's.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import torch

WIDTH = 8
EPISODE_STEPS = 12


class ToyEnv(gym.Env):
    def __init__(self, nan_reward_at: int | None = None, reward_scale: float = 1.0):
        f32 = np.float32
        self.observation_space = gym.spaces.Dict(
            {
                "scan_depth": gym.spaces.Box(0.0, 1.0, (WIDTH,), f32),
                "scan_detector": gym.spaces.Box(0, 2, (WIDTH,), np.uint8),
                "gps_compass": gym.spaces.Box(-np.inf, np.inf, (3,), f32),
                "prev_action": gym.spaces.Box(-1.0, 1.0, (2,), f32),
                "target_identified": gym.spaces.Box(0.0, 1.0, (1,), f32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), f32)
        self._t = 0
        self._ret = 0.0
        self._steps = 0  # over the env's life: nan_reward_at counts these
        self.nan_reward_at = nan_reward_at
        self.reward_scale = reward_scale  # CommNav's returns are ~20x the toy's: test at that scale too

    def _obs(self, action):
        self._goal = self.np_random.uniform(0, 1, 2).astype(np.float32)
        depth = np.zeros(WIDTH, np.float32)
        depth[:2] = self._goal
        return {
            "scan_depth": depth,
            "scan_detector": np.zeros(WIDTH, np.uint8),
            "gps_compass": np.zeros(3, np.float32),
            "prev_action": np.asarray(action, np.float32),
            "target_identified": np.zeros(1, np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t, self._ret = 0, 0.0
        return self._obs(np.zeros(2)), {}

    def step(self, action):
        reward = -self.reward_scale * float(np.sum((np.asarray(action) - (2 * self._goal - 1)) ** 2))
        self._t += 1
        self._steps += 1
        if self._steps == self.nan_reward_at:
            reward = float("nan")  # a broken reward term, as a bad env would give
        self._ret += reward
        truncated = self._t >= EPISODE_STEPS
        info = {}
        if truncated:
            info["episode_metrics"] = {"S": self._ret > -0.5 * EPISODE_STEPS, "ES": False, "steps": self._t}
        return self._obs(action), reward, False, truncated, info


def toy_env_fns(n: int, **kwargs) -> list:
    return [functools.partial(ToyEnv, **kwargs) for _ in range(n)]


def toy_model(seed: int = 0):
    from commnav.policies.nets import NetConfig, build_actor_critic

    torch.manual_seed(seed)
    return build_actor_critic("ddppo", ToyEnv().observation_space, NetConfig(hidden=32, embed=32))


class TeacherToyEnv(ToyEnv):
    """The toy env with a teacher's label in every info (`teacher_action`: the best action), for DAgger."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, "teacher_action": (2 * self._goal - 1).astype(np.float32)}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return (
            obs,
            reward,
            terminated,
            truncated,
            {**info, "teacher_action": (2 * self._goal - 1).astype(np.float32)},
        )


def teacher_toy_env_fns(n: int) -> list:
    return [TeacherToyEnv for _ in range(n)]
