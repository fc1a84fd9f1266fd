"""`commnav bench env`: environment steps per second and where the time goes.

Protocol: steady state inside episodes. Each measurement resets into an episode (seeded, so a given
house), runs `warmup` steps (the house is compiled at the reset and its geodesic cell cache starts
filling), then times `steps` steps with random actions; an episode that ends early (a collision) is
restarted in the same house, so no house is compiled inside a timed window. House compiles and
resets are timed separately. Per depth backend:
1. one env in this process, over `EPISODES` episodes (houses): plain `env.step` steps/s (the 1-core
   figure), then the same protocol split into phases (humans/ORCA, physics, communication, evaluate,
   depth sensor, other observations, the rest = Python overhead), with the geodesic cache hit rate;
2. `cores` independent processes, one env each, stepping at the same time with no communication:
   the most this machine gives for env steps on all cores (the scaling ceiling);
3. `ProcessVectorEnv` (tasks.vector) with `num_envs` envs on `cores` workers and gymnasium's
   `AsyncVectorEnv` (one env per core, `shared_memory=True`): what a lock-step vector env delivers;
4. a `ThreadedVectorEnv` in one process (GIL-bound);
5. one env with obs_mode="state" (what scripted policies in evaluation use);
6. the cost of an episode reset, in a compiled house and in a new one.
Timings on a shared or virtualised machine move by tens of percent between runs: read ratios from one
run, and repeat.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import time
from collections import defaultdict

import numpy as np

#: Steps run in each episode before it is timed (the house's caches start filling).
DEFAULT_WARMUP_STEPS = 300
#: Episodes (seeds, hence houses) one env is measured on.
EPISODES = 3


def _make_env(depth_backend: str, scenes_root, obs_mode: str = "depth", scene_names=None):
    import gymnasium as gym

    import tasks  # noqa: F401

    return gym.make(
        "CommNav-v0",
        depth_backend=depth_backend,
        obs_mode=obs_mode,
        scenes_root=scenes_root,
        scene_names=scene_names,
    ).unwrapped


def _window(steps: int, warmup: int, max_steps: int) -> tuple[int, int]:
    """(warm-up, timed) steps that fit in one episode, so the timed window holds no truncation."""
    warmup = min(warmup, max(0, max_steps // 3))
    return warmup, max(1, min(steps, max_steps - warmup - 1))


def _episode(env, seed: int, warmup: int):
    """Reset into the episode of `seed`, run `warmup` steps; returns a stepping function for the
    rest of it that restarts an episode ended early in the same house (no compile)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    scene = env.world.episode.scene

    def step():
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, size=2))
        if term or trunc:
            env.reset(options={"scene": scene})

    for _ in range(warmup):
        step()
    return step


def time_one_env(
    env, steps: int, warmup: int = DEFAULT_WARMUP_STEPS, episodes: int = EPISODES, seed: int = 0
) -> float:
    """Steady-state steps/s of one env: `steps` timed steps in each of `episodes` episodes."""
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    elapsed = 0.0
    for k in range(episodes):
        step = _episode(env, seed + k, warmup)
        start = time.perf_counter()
        for _ in range(steps):
            step()
        elapsed += time.perf_counter() - start
    return steps * episodes / elapsed


class _Timed:
    """Wraps a callable and adds its run time to `total` (the depth sensor inside `observation()`)."""

    def __init__(self, fn):
        self.fn, self.total = fn, 0.0

    def __call__(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.perf_counter() - t

    def __getattr__(self, name):
        return getattr(self.fn, name)


def profile_phases(
    env, steps: int, warmup: int = DEFAULT_WARMUP_STEPS, episodes: int = EPISODES, seed: int = 0
) -> dict:
    """Time each phase of `CommNavEnv.step`: the env steps as usual, with timers around its phases (the
    world's step pieces, evaluate, observations; the depth sensor inside them), so the profile measures
    the one step path itself. The timers' own cost lands in the phases they wrap (well under 1 us)."""
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    phase_of = {
        "begin_step": "humans (ORCA) + action",
        "run_physics": "physics (substeps)",
        "end_step": "comm + queries",
    }
    t = defaultdict(float)
    sensor = hits = misses = total = 0.0
    for k in range(episodes):
        step = _episode(env, seed + k, warmup)
        task, world = env.task, env.world
        builder = task.obs_builder
        timers = {name: _Timed(getattr(world, name)) for name in phase_of}
        timers["evaluate"], timers["_get_obs"] = _Timed(env.evaluate), _Timed(env._get_obs)
        depth = builder.depth
        for name, timer in timers.items():  # instance attributes shadow the methods step() calls
            setattr(env if name in ("evaluate", "_get_obs") else world, name, timer)
        if depth is not None:
            builder.depth = timed = _Timed(depth)
        cache0 = dict(world.geodesic.cache_info())
        start = time.perf_counter()
        try:
            for _ in range(steps):
                step()  # restarts an early-ended episode in the same house (timed as bookkeeping)
            total += time.perf_counter() - start
        finally:
            for name in timers:
                delattr(env if name in ("evaluate", "_get_obs") else world, name)
            if depth is not None:
                builder.depth = depth
                sensor += timed.total
        for name, label in phase_of.items():
            t[label] += timers[name].total
        t["evaluate (geodesic, metrics)"] += timers["evaluate"].total
        t["observations"] += timers["_get_obs"].total
        info1 = world.geodesic.cache_info()
        hits += info1["hits"] - cache0["hits"]
        misses += info1["misses"] - cache0["misses"]
    n = steps * episodes
    phases = {}
    for key, v in t.items():
        if key == "observations":
            if sensor:
                phases["depth sensor (ray cast / render)"] = sensor / n * 1e6
            phases["other observations (comm, pose, humans)"] = (v - sensor) / n * 1e6
        else:
            phases[key] = v / n * 1e6
    phases["reward, bookkeeping, loop"] = max(0.0, total / n * 1e6 - sum(phases.values()))
    return {
        "steps_per_s": n / total,
        "us_per_step": phases,
        "geodesic_cache_hit_rate": hits / max(hits + misses, 1),
    }


def time_resets(env, seed: int = 0) -> dict:
    """Milliseconds of an episode reset in a compiled house, and of the first one in a new house."""
    env.reset(seed=seed)
    scene = env.world.episode.scene
    start = time.perf_counter()
    for _ in range(5):
        env.reset(options={"scene": scene})
    same = (time.perf_counter() - start) / 5 * 1e3
    fresh = [name for name in env._scene_names if name not in env._tasks]
    new = float("nan")
    if fresh:
        start = time.perf_counter()
        env.reset(options={"scene": fresh[0]})
        new = (time.perf_counter() - start) * 1e3
    return {"reset_ms": same, "new_house_reset_ms": new}


def _independent_worker(
    depth_backend: str,
    scenes_root: str,
    obs_mode: str,
    steps: int,
    warmup: int,
    seed: int,
    barrier,
    results,
    scene_names=None,
) -> None:
    if depth_backend == "gl":
        os.environ.setdefault("MUJOCO_GL", "egl")
    env = _make_env(depth_backend, scenes_root, obs_mode, scene_names)
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    step = _episode(env, seed, warmup)
    barrier.wait()  # all processes time the same wall-clock window
    start = time.perf_counter()
    for _ in range(steps):
        step()
    results.put(steps / (time.perf_counter() - start))
    env.close()


def time_independent(
    processes: int,
    steps: int,
    depth_backend: str,
    scenes_root,
    obs_mode: str = "depth",
    warmup: int = DEFAULT_WARMUP_STEPS,
    seed: int = 0,
    scene_names=None,
) -> list[float]:
    """steps/s of each of `processes` spawned processes stepping their own env at the same time."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    procs = [
        ctx.Process(
            target=_independent_worker,
            daemon=True,
            args=(depth_backend, str(scenes_root), obs_mode, steps, warmup, seed + k, barrier, results),
            kwargs={"scene_names": scene_names},
        )
        for k in range(processes)
    ]
    for p in procs:
        p.start()
    rates = [results.get() for _ in procs]
    for p in procs:
        p.join()
    return rates


def time_vector(
    mode: str,
    num_envs: int,
    steps: int,
    depth_backend: str,
    scenes_root,
    warmup: int = DEFAULT_WARMUP_STEPS,
    workers: int | None = None,
    seed: int = 0,
    scene_names=None,
) -> float:
    """Aggregate steps/s of a vector env: `steps` timed vector steps after `warmup` vector steps in the
    episodes of one reset (auto-resets inside the timed window are rare: an early collision)."""
    from tasks.config import TaskConfig
    from tasks.vector import make_vector_env

    warmup, steps = _window(steps, warmup, TaskConfig().max_episode_steps)
    kwargs = {"workers": workers} if mode == "processes" else {}
    venv = make_vector_env(
        num_envs,
        mode=mode,
        depth_backend=depth_backend,
        scenes_root=str(scenes_root),
        scene_names=scene_names,
        **kwargs,
    )
    rng = np.random.default_rng(seed)
    try:
        venv.reset(seed=seed)
        for _ in range(warmup):
            venv.step(rng.uniform(-1, 1, size=(num_envs, 2)))
        start = time.perf_counter()
        for _ in range(steps):
            venv.step(rng.uniform(-1, 1, size=(num_envs, 2)))
        return steps * num_envs / (time.perf_counter() - start)
    finally:
        venv.close()


def bench_env(
    steps: int = 2000,
    backends: tuple[str, ...] = ("raycast", "gl"),
    scenes_root=None,
    num_envs: int = 8,
    warmup: int = DEFAULT_WARMUP_STEPS,
    episode_set=None,
    houses: list[str] | None = None,
) -> dict:
    """Run the measurements of the module docstring and print them; `steps` = timed steps per window
    (at most an episode minus the warm-up). Houses: `tasks.episodes.bench_houses` (the train split,
    the houses of `episode_set`, the named `houses`, or every house of a folder of imports)."""
    from rich.console import Console
    from rich.table import Table

    from scenes.catalog import default_scenes_root
    from tasks.episodes import bench_houses

    scenes_root = scenes_root or default_scenes_root()
    names = bench_houses(scenes_root, episode_set, houses)
    cores = os.cpu_count() or 1
    console = Console()
    results: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {cores} cores",
        "python": platform.python_version(),
        "warmup": warmup,
        "backends": {},
    }
    for backend in backends:
        if backend == "gl":
            os.environ.setdefault("MUJOCO_GL", "egl")
        env = _make_env(backend, scenes_root, scene_names=names)
        warm, timed = _window(steps, warmup, env.cfg.max_episode_steps)
        plain = time_one_env(env, steps, warmup)
        prof = profile_phases(env, steps, warmup, seed=100)  # other episodes: their own cache misses
        resets = time_resets(env)
        env.close()
        state_env = _make_env(backend, scenes_root, obs_mode="state", scene_names=names)
        state = time_one_env(state_env, steps, warmup)
        state_env.close()
        independent = time_independent(cores, steps, backend, scenes_root, warmup=warmup, scene_names=names)
        vec_steps = max(50, timed // 4)
        vec = {"scene_names": names}
        procs = time_vector(
            "processes", num_envs, vec_steps, backend, scenes_root, warmup, workers=cores, **vec
        )
        async_ = time_vector("async", cores, vec_steps, backend, scenes_root, warmup, **vec)
        threads = time_vector("threads", num_envs, vec_steps, backend, scenes_root, warmup, **vec)
        agg = sum(independent)
        results["backends"][backend] = {
            "one_env_steps_per_s": plain,
            "state_steps_per_s": state,
            "independent_processes_steps_per_s": agg,
            "independent_per_process": independent,
            "process_vector_steps_per_s": procs,
            "async_vector_steps_per_s": async_,
            "threads_steps_per_s": threads,
            "processes": cores,
            "num_envs": num_envs,
            "phases_us_per_step": prof["us_per_step"],
            "geodesic_cache_hit_rate": prof["geodesic_cache_hit_rate"],
            **resets,
        }
        table = Table(
            title=f"commnav bench env — depth_backend={backend}, {cores} cores; {timed} timed steps "
            f"per episode after {warm} warm-up steps"
        )
        table.add_column("measurement")
        table.add_column("steps/s", justify="right")
        table.add_column("vs 1 env", justify="right")
        table.add_row(f"1 env, 1 core ({EPISODES} episodes)", f"{plain:,.0f}", "1.00x")
        each = ", ".join(f"{r:,.0f}" for r in independent)
        table.add_row(
            f"{cores} independent processes, 1 env each (the ceiling; each {each})",
            f"{agg:,.0f}",
            f"{agg / plain:.2f}x",
        )
        table.add_row(
            f"ProcessVectorEnv, {num_envs} envs on {cores} workers", f"{procs:,.0f}", f"{procs / plain:.2f}x"
        )
        table.add_row(
            f"gymnasium AsyncVectorEnv, {cores} processes (shared memory)",
            f"{async_:,.0f}",
            f"{async_ / plain:.2f}x",
        )
        table.add_row(
            f"ThreadedVectorEnv, {num_envs} envs, 1 process", f"{threads:,.0f}", f"{threads / plain:.2f}x"
        )
        table.add_row('1 env, 1 core, obs_mode="state"', f"{state:,.0f}", f"{state / plain:.2f}x")
        console.print(table)
        phases = Table(
            title=f"one step (1 env, depth_backend={backend}; geodesic cache hit rate "
            f"{prof['geodesic_cache_hit_rate']:.0%}); reset {resets['reset_ms']:.1f} ms, "
            f"first reset in a new house {resets['new_house_reset_ms']:.0f} ms"
        )
        phases.add_column("phase")
        phases.add_column("µs/step", justify="right")
        for phase, us in prof["us_per_step"].items():
            phases.add_row(phase, f"{us:,.1f}")
        phases.add_row("total", f"{sum(prof['us_per_step'].values()):,.1f}")
        console.print(phases)
    return results
