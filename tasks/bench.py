"""`commnav bench env`: environment steps per second and where the time goes.

Three measurements per depth backend:
1. one env in this process, stepping with random actions, split into phases (physics, humans/ORCA,
   communication + queries, evaluate (geodesic, metrics), observations (sensors), the rest = Python
   overhead of the gymnasium step);
2. a `ThreadedVectorEnv` in one process;
3. gymnasium's AsyncVectorEnv with one process per core (the aggregate figure).
"""

from __future__ import annotations

import os
import platform
import time
from collections import defaultdict

import numpy as np


def _make_env(depth_backend: str, scenes_root, obs_mode: str = "depth"):
    import gymnasium as gym

    import tasks  # noqa: F401

    return gym.make("CommNav-v0", depth_backend=depth_backend, obs_mode=obs_mode,
                    scenes_root=scenes_root).unwrapped


def profile_phases(env, steps: int, seed: int = 0) -> dict:
    """Time each phase of CommNavEnv.step by replaying its body with timers around the phases."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t = defaultdict(float)
    done_steps = 0
    start = time.perf_counter()
    for _ in range(steps):
        task, world = env.task, env.world
        action = rng.uniform(-1, 1, size=2)
        t0 = time.perf_counter()
        world.apply_action(action)
        world.move_humans()
        t1 = time.perf_counter()
        world.run_physics()
        t2 = time.perf_counter()
        world.after_step()
        t3 = time.perf_counter()
        env._elapsed += 1
        info = env.evaluate()
        task.last_info = info
        t4 = time.perf_counter()
        obs = env._get_obs(info)
        t5 = time.perf_counter()
        env.get_reward(obs, action, info)
        terminated = task.is_terminal(info)
        truncated = env._elapsed >= env.cfg.max_episode_steps
        if terminated or truncated:
            task.finish_episode()
            env.reset()
        t6 = time.perf_counter()
        t["humans (ORCA) + action"] += t1 - t0
        t["physics"] += t2 - t1
        t["comm + queries"] += t3 - t2
        t["evaluate (geodesic, metrics)"] += t4 - t3
        t["observations (sensors)"] += t5 - t4
        t["reward + bookkeeping"] += t6 - t5
        done_steps += 1
    total = time.perf_counter() - start
    phases = {k: v / done_steps * 1e6 for k, v in t.items()}
    phases["python overhead (loop)"] = max(0.0, total / done_steps * 1e6 - sum(phases.values()))
    return {"steps_per_s": done_steps / total, "us_per_step": phases}


def time_plain_steps(env, steps: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, size=2))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def time_vector(mode: str, num_envs: int, steps: int, depth_backend: str, scenes_root) -> float:
    from tasks.vector import make_vector_env

    venv = make_vector_env(num_envs, mode=mode, depth_backend=depth_backend, scenes_root=str(scenes_root))
    rng = np.random.default_rng(0)
    venv.reset(seed=0)
    venv.step(rng.uniform(-1, 1, size=(num_envs, 2)))  # warm-up (worker start, first compile)
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, size=(num_envs, 2)))
    rate = steps * num_envs / (time.perf_counter() - start)
    venv.close()
    return rate


def bench_env(steps: int = 2000, backends: tuple[str, ...] = ("raycast", "gl"), scenes_root=None,
              num_envs: int = 8) -> dict:
    from rich.console import Console
    from rich.table import Table

    from tasks.env import default_scenes_root

    scenes_root = scenes_root or default_scenes_root()
    cores = os.cpu_count() or 1
    console = Console()
    results: dict = {"machine": f"{platform.processor() or platform.machine()}, {cores} cores",
                     "python": platform.python_version(), "backends": {}}
    for backend in backends:
        if backend == "gl":
            os.environ.setdefault("MUJOCO_GL", "egl")
        env = _make_env(backend, scenes_root)
        plain = time_plain_steps(env, steps)
        prof = profile_phases(env, steps)
        env.close()
        threads = time_vector("threads", num_envs, max(50, steps // num_envs), backend, scenes_root)
        procs = time_vector("async", cores, max(100, steps // 2), backend, scenes_root)
        results["backends"][backend] = {"one_env_steps_per_s": plain, "threads_steps_per_s": threads,
                                        "processes_steps_per_s": procs, "processes": cores,
                                        "phases_us_per_step": prof["us_per_step"]}
        table = Table(title=f"commnav bench env — depth_backend={backend}, {cores} cores")
        table.add_column("measurement")
        table.add_column("value", justify="right")
        table.add_row("1 env, 1 core (steps/s)", f"{plain:,.0f}")
        table.add_row(f"threaded vector env, {num_envs} houses, 1 process (steps/s)", f"{threads:,.0f}")
        table.add_row(f"async vector env, {cores} processes (steps/s)", f"{procs:,.0f}")
        table.add_row("processes / 1 env (ratio)", f"{procs / plain:.2f}x")
        for phase, us in prof["us_per_step"].items():
            table.add_row(f"  {phase} (µs/step)", f"{us:,.1f}")
        console.print(table)
    return results
