"""Batched stepping: many houses in one process.

`ThreadedVectorEnv` steps N `CommNavEnv`s with a thread pool. MuJoCo's `mj_step` and `mj_multiRay`
release the GIL, so the physics and ray casting of different houses overlap; the Python parts do not.
For more cores use processes: `make_vector_env(..., mode="async")` is gymnasium's AsyncVectorEnv over
the same env (one house set per worker), and a `ThreadedVectorEnv` per process composes with it.

Auto-reset is gymnasium's SAME_STEP mode: a finished sub-env is reset inside the step that ended it;
its last observation and info are in `infos["final_obs"]` / `infos["final_info"]`.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space


def _stack(values: list):
    first = values[0]
    if isinstance(first, dict):
        return {k: _stack([v[k] for v in values]) for k in first}
    if isinstance(first, str):
        return np.array(values, dtype=object)
    return np.stack(values)


class ThreadedVectorEnv(VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, env_fns: list):
        self.num_envs = len(env_fns)
        # One thread per env, always the same one: an OpenGL context (depth_backend="gl") may only be
        # current on one thread, and MuJoCo's ray casts and steps release the GIL on any thread.
        self._threads = [ThreadPoolExecutor(max_workers=1) for _ in env_fns]
        self.envs = self._run([(fn, {}) for fn in env_fns])
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | list[dict] | None = None):
        seeds = seed if isinstance(seed, list) else [None if seed is None else seed + i for i in range(self.num_envs)]
        opts = options if isinstance(options, list) else [options] * self.num_envs
        results = self._run([(env.reset, {"seed": s, "options": o}) for env, s, o in zip(self.envs, seeds, opts, strict=True)])
        obs = _stack([r[0] for r in results])
        return obs, {"per_env": [r[1] for r in results]}

    def _run(self, calls: list) -> list:
        futures = [pool.submit(fn, **kwargs) for pool, (fn, kwargs) in zip(self._threads, calls, strict=True)]
        return [f.result() for f in futures]

    def _step_one(self, env: gym.Env, action: np.ndarray):
        obs, reward, terminated, truncated, info = env.step(action)
        final = None
        if terminated or truncated:
            final = (obs, info)
            obs, _ = env.reset()
        return obs, reward, terminated, truncated, info, final

    def step(self, actions: np.ndarray):
        results = self._run([(functools.partial(self._step_one, env), {"action": a})
                             for env, a in zip(self.envs, actions, strict=True)])
        obs = _stack([r[0] for r in results])
        rewards = np.array([r[1] for r in results], dtype=np.float64)
        terminated = np.array([r[2] for r in results], dtype=bool)
        truncated = np.array([r[3] for r in results], dtype=bool)
        infos: dict = {"per_env": [r[4] for r in results]}
        done = terminated | truncated
        if done.any():
            infos["final_obs"] = np.array([r[5][0] if r[5] else None for r in results], dtype=object)
            infos["final_info"] = np.array([r[5][1] if r[5] else None for r in results], dtype=object)
            infos["_final_info"] = done
        return obs, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs):
        self._run([(env.close, {}) for env in self.envs])
        for pool in self._threads:
            pool.shutdown(wait=True)


def make_single_env(env_id: str, env_kwargs: dict):
    """Picklable env constructor (spawned workers import `tasks` here, which registers the ids)."""
    import tasks  # noqa: F401

    return gym.make(env_id, **env_kwargs).unwrapped


def make_vector_env(num_envs: int, env_id: str = "CommNav-v0", mode: str = "threads", seed: int = 0,
                    **env_kwargs) -> VectorEnv:
    """mode: "threads" (ThreadedVectorEnv), "sync" or "async" (gymnasium's own vector envs)."""
    fns = [functools.partial(make_single_env, env_id, env_kwargs) for _ in range(num_envs)]
    if mode == "threads":
        return ThreadedVectorEnv(fns)
    if mode in ("sync", "async"):
        cls = gym.vector.SyncVectorEnv if mode == "sync" else gym.vector.AsyncVectorEnv
        kwargs = {"autoreset_mode": AutoresetMode.SAME_STEP}
        if mode == "async":
            kwargs["context"] = "spawn"
        return cls(fns, **kwargs)
    raise ValueError(f"unknown vector mode {mode!r}: choose threads, sync or async")
