"""Batched stepping: many houses in one process, or in several.

`ThreadedVectorEnv` steps N `CommNavEnv`s with a thread pool. MuJoCo's `mj_step` and `mj_multiRay`
release the GIL, so the physics and ray casting of different houses overlap; the Python parts do not.
For more cores use processes:
- `make_vector_env(..., mode="processes", workers=W)`: `ProcessVectorEnv`, W spawned workers each
  stepping N / W envs in turn, observations and step results in shared memory, one pipe round trip
  per worker and step. The main process does little per step, so the workers keep the cores.
- `mode="async"`: gymnasium's AsyncVectorEnv (one env per worker, obs in shared memory). Its main
  process merges every info dict key by key and deep-copies the observations each step, and each
  env step is a pipe round trip: on a 2-core machine that per-step overhead is of the order of a
  whole CommNav step, so it scales poorly (`commnav bench env` prints both).

Auto-reset is gymnasium's SAME_STEP mode: a finished sub-env is reset inside the step that ended it;
its last observation and info are in `infos["final_obs"]` / `infos["final_info"]`. `ThreadedVectorEnv`
and `ProcessVectorEnv` return per-env infos as `infos["per_env"]` (a list of dicts).
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import traceback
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
        seeds = (
            seed
            if isinstance(seed, list)
            else [None if seed is None else seed + i for i in range(self.num_envs)]
        )
        opts = options if isinstance(options, list) else [options] * self.num_envs
        results = self._run(
            [(env.reset, {"seed": s, "options": o}) for env, s, o in zip(self.envs, seeds, opts, strict=True)]
        )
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
        results = self._run(
            [
                (functools.partial(self._step_one, env), {"action": a})
                for env, a in zip(self.envs, actions, strict=True)
            ]
        )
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


def make_vector_env(
    num_envs: int,
    env_id: str = "CommNav-v0",
    mode: str = "threads",
    seed: int = 0,
    workers: int | None = None,
    **env_kwargs,
) -> VectorEnv:
    """mode: "threads" (ThreadedVectorEnv), "processes" (ProcessVectorEnv, `workers` processes,
    default min(num_envs, cpu count)), "sync" or "async" (gymnasium's own vector envs)."""
    fns = [functools.partial(make_single_env, env_id, env_kwargs) for _ in range(num_envs)]
    if mode == "threads":
        return ThreadedVectorEnv(fns)
    if mode == "processes":
        return ProcessVectorEnv(fns, workers)
    if mode in ("sync", "async"):
        cls = gym.vector.SyncVectorEnv if mode == "sync" else gym.vector.AsyncVectorEnv
        kwargs = {"autoreset_mode": AutoresetMode.SAME_STEP}
        if mode == "async":
            kwargs["context"] = "spawn"
            kwargs["shared_memory"] = True  # observations through shared memory, not the pipes
        return cls(fns, **kwargs)
    raise ValueError(f"unknown vector mode {mode!r}: choose threads, processes, sync or async")


# --- processes ---------------------------------------------------------------------------------------
def _shared_keys(space: gym.spaces.Dict) -> list[str]:
    """Observation keys that travel through shared memory (fixed-shape arrays); others are pickled."""
    return [k for k, sub in space.spaces.items() if isinstance(sub, gym.spaces.Box)]


def _views(buffers: dict, space: gym.spaces.Dict, num_envs: int) -> dict[str, np.ndarray]:
    """numpy views (num_envs, ...) onto the shared buffers."""
    return {
        k: np.frombuffer(buf, dtype=space[k].dtype).reshape((num_envs, *space[k].shape))
        for k, buf in buffers.items()
    }


def _process_worker(pipe, env_fns: list, first: int, buffers: dict | None, results, num_envs: int) -> None:
    """Owns envs first .. first + len(env_fns) - 1; answers ("reset" | "step" | "close", payload)."""
    envs = []
    try:
        envs = [fn() for fn in env_fns]
        space = envs[0].observation_space
        pipe.send(("ok", None))  # ready
        obs_views = _views(buffers, space, num_envs)
        rewards, terms, truncs = (
            np.frombuffer(results[k], dtype=dt)
            for k, dt in (("reward", np.float64), ("terminated", np.bool_), ("truncated", np.bool_))
        )
        actions = np.frombuffer(results["action"], dtype=np.float64).reshape(num_envs, -1)
        pickled = [k for k in space.spaces if k not in obs_views]

        def publish(i: int, obs: dict) -> dict:
            for k, view in obs_views.items():
                view[first + i] = obs[k]
            return {k: obs[k] for k in pickled}

        while True:
            command, payload = pipe.recv()
            if command == "step":
                out = []
                for i, env in enumerate(envs):
                    obs, reward, terminated, truncated, info = env.step(actions[first + i])
                    final = None
                    if terminated or truncated:
                        final = (obs, info)
                        obs, _ = env.reset()
                    rewards[first + i], terms[first + i], truncs[first + i] = reward, terminated, truncated
                    out.append((publish(i, obs), info, final))
                pipe.send(("ok", out))
            elif command == "reset":
                out = []
                for i, env in enumerate(envs):
                    obs, info = env.reset(**payload[i])
                    out.append((publish(i, obs), info))
                pipe.send(("ok", out))
            elif command == "close":
                break
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # noqa: BLE001 - sent to the main process, which raises it there
        pipe.send(("error", traceback.format_exc()))
    finally:
        for env in envs:
            env.close()


class ProcessVectorEnv(VectorEnv):
    """N envs in W spawned worker processes (N / W each, stepped in turn), SAME_STEP auto-reset.

    Observations (their Box entries), rewards and flags come back through shared memory; per-env
    infos, final observations and non-array entries (language-mode utterances) through one pipe
    message per worker and step. Same return format as `ThreadedVectorEnv`.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, env_fns: list, workers: int | None = None):
        import os

        self.num_envs = len(env_fns)
        if self.num_envs < 1:
            raise ValueError("ProcessVectorEnv needs at least one env")
        workers = min(self.num_envs, workers or os.cpu_count() or 1)
        ctx = mp.get_context("spawn")
        # Contiguous blocks of envs per worker.
        bounds = [round(w * self.num_envs / workers) for w in range(workers + 1)]
        self._pipes, self._procs = [], []
        self._closed = False
        self._results = {
            "reward": ctx.RawArray("b", 8 * self.num_envs),
            "terminated": ctx.RawArray("b", self.num_envs),
            "truncated": ctx.RawArray("b", self.num_envs),
        }
        # The spaces size the shared memory, so one env is built here first (as AsyncVectorEnv does).
        probe = env_fns[0]()
        space, action_space = probe.observation_space, probe.action_space
        probe.close()
        adim = int(np.prod(action_space.shape))
        self._results["action"] = ctx.RawArray("b", 8 * self.num_envs * adim)
        self._buffers = {
            k: ctx.RawArray("b", self.num_envs * int(np.prod(space[k].shape)) * space[k].dtype.itemsize)
            for k in _shared_keys(space)
        }
        try:
            for w in range(workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_process_worker,
                    daemon=True,
                    args=(
                        child,
                        env_fns[bounds[w] : bounds[w + 1]],
                        bounds[w],
                        self._buffers,
                        self._results,
                        self.num_envs,
                    ),
                )
                proc.start()
                child.close()
                self._pipes.append(parent)
                self._procs.append(proc)
            for pipe in self._pipes:
                self._receive(pipe)
        except BaseException:
            self.close()
            raise
        self._bounds = bounds
        self.single_observation_space = space
        self.single_action_space = action_space
        self.observation_space = batch_space(space, self.num_envs)
        self.action_space = batch_space(action_space, self.num_envs)
        self._obs = _views(self._buffers, space, self.num_envs)
        self._rewards = np.frombuffer(self._results["reward"], dtype=np.float64)
        self._terms = np.frombuffer(self._results["terminated"], dtype=np.bool_)
        self._truncs = np.frombuffer(self._results["truncated"], dtype=np.bool_)
        self._actions = np.frombuffer(self._results["action"], dtype=np.float64).reshape(self.num_envs, adim)
        self._pickled = [k for k in space.spaces if k not in self._obs]

    def _receive(self, pipe):
        status, payload = pipe.recv()
        if status == "error":
            self.close()
            raise RuntimeError(f"a ProcessVectorEnv worker failed:\n{payload}")
        return payload

    def _gather(self, per_env_extra: list[dict]) -> dict:
        obs = {k: v.copy() for k, v in self._obs.items()}  # copies: the buffers change next step
        for k in self._pickled:
            obs[k] = _stack([extra[k] for extra in per_env_extra])
        return {k: obs[k] for k in self.single_observation_space.spaces}

    def reset(self, *, seed: int | list[int] | None = None, options: dict | list[dict] | None = None):
        seeds = (
            seed
            if isinstance(seed, list)
            else [None if seed is None else seed + i for i in range(self.num_envs)]
        )
        opts = options if isinstance(options, list) else [options] * self.num_envs
        calls = [{"seed": s, "options": o} for s, o in zip(seeds, opts, strict=True)]
        for w, pipe in enumerate(self._pipes):
            pipe.send(("reset", calls[self._bounds[w] : self._bounds[w + 1]]))
        results = [r for pipe in self._pipes for r in self._receive(pipe)]
        return self._gather([r[0] for r in results]), {"per_env": [r[1] for r in results]}

    def step(self, actions: np.ndarray):
        self._actions[:] = np.asarray(actions, dtype=np.float64).reshape(self._actions.shape)
        for pipe in self._pipes:
            pipe.send(("step", None))
        results = [r for pipe in self._pipes for r in self._receive(pipe)]
        obs = self._gather([r[0] for r in results])
        terminated, truncated = self._terms.copy(), self._truncs.copy()
        infos: dict = {"per_env": [r[1] for r in results]}
        done = terminated | truncated
        if done.any():
            infos["final_obs"] = np.array([r[2][0] if r[2] else None for r in results], dtype=object)
            infos["final_info"] = np.array([r[2][1] if r[2] else None for r in results], dtype=object)
            infos["_final_info"] = done
        return obs, self._rewards.copy(), terminated, truncated, infos

    def close_extras(self, **kwargs):
        if self._closed:
            return
        self._closed = True
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for pipe in self._pipes:
            pipe.close()
