"""Batched stepping: many houses in one process.

`ThreadedVectorEnv` steps N `CommNavEnv`s with a thread pool. MuJoCo's `mj_step` and `mj_multiRay`
release the GIL, so the physics and ray casting of different houses overlap; the Python parts do not.
For more cores use processes: `make_vector_env(..., mode="async")` is gymnasium's AsyncVectorEnv over
the same env (one house set per worker), and a `ThreadedVectorEnv` per process composes with it.

Auto-reset is gymnasium's SAME_STEP mode: a finished sub-env is reset inside the step that ended it;
its last observation and info are in `infos["final_obs"]` / `infos["final_info"]`.
"""

from __future__ import annotations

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

    def __init__(self, env_fns: list, num_threads: int | None = None):
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._pool = ThreadPoolExecutor(max_workers=num_threads or min(self.num_envs, 8))

    def reset(self, *, seed: int | list[int] | None = None, options: dict | list[dict] | None = None):
        seeds = seed if isinstance(seed, list) else [None if seed is None else seed + i for i in range(self.num_envs)]
        opts = options if isinstance(options, list) else [options] * self.num_envs
        results = list(self._pool.map(lambda a: a[0].reset(seed=a[1], options=a[2]),
                                      zip(self.envs, seeds, opts, strict=True)))
        obs = _stack([r[0] for r in results])
        return obs, {"per_env": [r[1] for r in results]}

    def _step_one(self, env: gym.Env, action: np.ndarray):
        obs, reward, terminated, truncated, info = env.step(action)
        final = None
        if terminated or truncated:
            final = (obs, info)
            obs, _ = env.reset()
        return obs, reward, terminated, truncated, info, final

    def step(self, actions: np.ndarray):
        results = list(self._pool.map(self._step_one, self.envs, list(actions)))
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
        for env in self.envs:
            env.close()
        self._pool.shutdown(wait=True)


def make_vector_env(num_envs: int, env_id: str = "CommNav-v0", mode: str = "threads", seed: int = 0,
                    **env_kwargs) -> VectorEnv:
    """mode: "threads" (ThreadedVectorEnv), "sync" or "async" (gymnasium's own vector envs)."""
    import tasks  # noqa: F401  (registers the env ids)

    fns = [lambda: gym.make(env_id, **env_kwargs).unwrapped for _ in range(num_envs)]
    if mode == "threads":
        return ThreadedVectorEnv(fns)
    if mode in ("sync", "async"):
        cls = gym.vector.SyncVectorEnv if mode == "sync" else gym.vector.AsyncVectorEnv
        kwargs = {"autoreset_mode": AutoresetMode.SAME_STEP}
        if mode == "async":
            kwargs["context"] = "spawn"
        return cls(fns, **kwargs)
    raise ValueError(f"unknown vector mode {mode!r}: choose threads, sync or async")
