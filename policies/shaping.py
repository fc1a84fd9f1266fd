"""Time-to-collision reward shaping for PPO (``--ppo ttc_coef=C``, docs/TRAINING_SETTINGS.md).

Potential-based shaping (Ng, Harada and Russell 1999): the training reward becomes
``r' = r + gamma * phi(s') - phi(s)`` with ``phi(s) = -C * sum_i max(0, 1 - ttc_i / T)``, where ``ttc_i``
is the time until the robot's and human i's discs (the task's robot_radius + human_radius) touch if both
kept their current velocities: the robot's commanded one, the human's ORCA one (``world.collision_motion``,
what the collision metrics read). ``phi = 0`` on terminal states, so over an episode the added terms sum
(discounted) to ``-phi(s_0)`` plus, at a time-limit cut, the discounted potential of the last state, which
the bootstrapped value carries on: the optimal policy is unchanged. It only speeds up learning that a
person closing in (most human collisions are a person walking into the moving robot) is bad.

Training only: :class:`TTCShaping` wraps each training env inside its worker (the true world state is
there); the term travels as ``info["ttc_shaping"]`` so the trainer can log it. Eval never wraps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym

__all__ = [
    "SHAPING_INFO_KEY",
    "TTCShapedFactory",
    "TTCShaping",
    "shaped_env_fns",
    "time_to_collision",
    "ttc_potential",
]

#: The info key of the shaping term added to a step's reward.
SHAPING_INFO_KEY = "ttc_shaping"


def time_to_collision(
    robot_xy: Sequence[float],
    robot_velocity: Sequence[float],
    human_xy: Sequence[float],
    human_velocity: Sequence[float],
    reach: float,
) -> float:
    """Seconds until the centres are ``reach`` apart, both moving at their current velocities: 0 when
    they already are that close, ``inf`` when they are not closing in or pass each other wider than it.
    The smallest root t >= 0 of ``|p + v t| = reach`` (p, v: the human's position and velocity relative
    to the robot's)."""
    px, py = float(human_xy[0]) - float(robot_xy[0]), float(human_xy[1]) - float(robot_xy[1])
    vx = float(human_velocity[0]) - float(robot_velocity[0])
    vy = float(human_velocity[1]) - float(robot_velocity[1])
    gap = px * px + py * py - reach * reach
    if gap <= 0.0:
        return 0.0
    closing = px * vx + py * vy  # < 0: the distance shrinks
    if closing >= 0.0:
        return math.inf
    speed2 = vx * vx + vy * vy
    disc = closing * closing - speed2 * gap
    if disc < 0.0:
        return math.inf  # the closest approach stays wider than reach
    return (-closing - math.sqrt(disc)) / speed2


def ttc_potential(world, coef: float, horizon: float, reach: float) -> float:
    """``phi(s) = -coef * sum_i max(0, 1 - ttc_i / horizon)`` over the world's humans (module doc)."""
    total = 0.0
    for k in range(len(world.crowd.positions)):
        ttc = time_to_collision(*world.collision_motion(k), reach)
        total += max(0.0, 1.0 - ttc / horizon)
    return -coef * total


class TTCShaping(gym.Wrapper):
    """Adds ``gamma * phi(s') - phi(s)`` (phi(s') = 0 when the step terminates the episode) to every
    reward of a CommNav env and reports it as ``info["ttc_shaping"]``."""

    def __init__(self, env: gym.Env, coef: float, horizon: float, gamma: float):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "world") or not hasattr(base, "cfg"):
            raise ValueError(
                f"--ppo ttc_coef needs CommNav envs (the world's positions and velocities); "
                f"{type(base).__name__} has none: set --ppo ttc_coef=0"
            )
        self.coef, self.horizon, self.gamma = float(coef), float(horizon), float(gamma)
        self.reach = float(base.cfg.robot_radius + base.cfg.human_radius)
        self.phi = 0.0  # phi of the current state

    def potential(self) -> float:
        return ttc_potential(self.env.unwrapped.world, self.coef, self.horizon, self.reach)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.phi = self.potential()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi_next = 0.0 if terminated else self.potential()  # a time-limit cut is not terminal
        shaping = self.gamma * phi_next - self.phi
        self.phi = phi_next
        info[SHAPING_INFO_KEY] = shaping
        return obs, float(reward) + shaping, terminated, truncated, info


@dataclass(frozen=True)
class TTCShapedFactory:
    """A picklable env factory: ``env_fn()`` wrapped in :class:`TTCShaping` (built in the env worker)."""

    env_fn: Callable[[], gym.Env]
    coef: float
    horizon: float
    gamma: float

    def __call__(self) -> gym.Env:
        return TTCShaping(self.env_fn(), self.coef, self.horizon, self.gamma)


def shaped_env_fns(env_fns: Sequence[Callable], coef: float, horizon: float, gamma: float) -> list:
    """The training env factories with the shaping (``coef`` > 0), else the factories themselves."""
    if coef <= 0:
        return list(env_fns)
    return [TTCShapedFactory(fn, coef, horizon, gamma) for fn in env_fns]
