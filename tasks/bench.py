"""`commnav bench env`: environment steps per second, where the time goes, and memory.

Protocol: steady state inside episodes. Each measurement resets into an episode (seeded, so a given
house), runs `warmup` steps (the house is compiled at the reset), then times `steps` steps with random
actions; an episode that ends early (a collision) is restarted in the same house, so no house is
compiled inside a timed window. House compiles and resets are timed separately.

Every depth backend asked for (default: `column`, the default backend, and `raycast`, the reference)
is measured in the same run, and speeds are printed as ratios against `raycast`: on a shared or
virtualised machine absolute timings move by tens of percent between runs, ratios from one run much
less. Single-env windows of the backends are interleaved in chunks over the same episodes.
1. one env per backend in this process (default config: 2 humans), over `EPISODES` episodes: plain
   `env.step` steps/s (the 1-core figure) and its ratio to raycast;
2. where the time goes, per phase (humans/ORCA, physics, communication, evaluate/geodesic, depth
   cast, other observations, the rest = Python overhead), for each backend with 2 humans, and for the
   default backend with 3 humans and in an imported house (a mesh built with trimesh, through the
   same `scenes.builder` as `commnav scenes build --from-mesh`);
3. `cores` independent processes, one env each (default backend), stepping at the same time: the
   most this machine gives for env steps on all cores (the scaling ceiling);
4. `ProcessVectorEnv` (tasks.vector) with `num_envs` envs on `cores` workers, per backend, and with
   `main_block` (this process stepping one block, `cores` - 1 workers); gymnasium's
   `AsyncVectorEnv` (one env per core) and a `ThreadedVectorEnv` in one process, default backend;
5. one env with obs_mode="state" (what scripted policies in evaluation use) and obs_mode="scan";
6. the cost of an episode reset, in a compiled house and in a new one;
7. memory: the resident set of one env (in a fresh process) after visiting every train house;
8. the numba JIT: loading the compiled column caster from its on-disk cache in this process.
With `baseline` (another checkout with its own .venv), first an A/B (`bench_against`): one env and
`ProcessVectorEnv` in fresh processes of each checkout, alternating, with the ratios and the load.

Every speed is printed twice: wall-clock steps/s, and steps per CPU-second (`time.process_time` of the
stepping process; for vector envs and independent processes the CPU time of every process involved,
from /proc). On a machine shared with other work the wall-clock figure falls with the load while the
CPU-time figure mostly does not: it is what one core gives when the env has it to itself.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import platform
import queue
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from commnav.checkout import Checkout

#: Steps run in each episode before it is timed (the house's caches start filling).
DEFAULT_WARMUP_STEPS = 300
#: Episodes (seeds, hence houses) one env is measured on.
EPISODES = 3


#: The reference backend every speed is compared with.
REFERENCE_BACKEND = "raycast"
#: Chunks each single-env timed window is cut into, alternating between the backends.
INTERLEAVE_CHUNKS = 4
#: Steps the memory probe runs in each train house.
RSS_STEPS_PER_HOUSE = 200


def _make_env(depth_backend: str, scenes_root, obs_mode: str = "depth", **kwargs):
    import gymnasium as gym

    import commnav.tasks  # noqa: F401

    return gym.make(
        "CommNav-v0", depth_backend=depth_backend, obs_mode=obs_mode, scenes_root=scenes_root, **kwargs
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
) -> tuple[float, float]:
    """Steady-state (steps/s, steps per CPU-second) of one env: `steps` timed steps in each of
    `episodes` episodes."""
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    elapsed = cpu = 0.0
    for k in range(episodes):
        step = _episode(env, seed + k, warmup)
        start, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            step()
        elapsed += time.perf_counter() - start
        cpu += time.process_time() - cpu0
    return steps * episodes / elapsed, steps * episodes / cpu


def time_interleaved(
    envs: dict, steps: int, warmup: int = DEFAULT_WARMUP_STEPS, episodes: int = EPISODES, seed: int = 0
) -> tuple[dict, dict]:
    """Steady-state steps/s and steps per CPU-second of several envs (e.g. one per depth backend) on the
    same episodes, their timed windows cut into `INTERLEAVE_CHUNKS` chunks that alternate between the
    envs, so a change in machine load hits all of them alike."""
    first = next(iter(envs.values()))
    warmup, steps = _window(steps, warmup, first.cfg.max_episode_steps)
    elapsed = dict.fromkeys(envs, 0.0)
    cpu = dict.fromkeys(envs, 0.0)
    chunk = max(1, steps // INTERLEAVE_CHUNKS)
    for k in range(episodes):
        stepping = {name: _episode(env, seed + k, warmup) for name, env in envs.items()}
        for _ in range(steps // chunk):
            for name, step in stepping.items():
                start, cpu0 = time.perf_counter(), time.process_time()
                for _ in range(chunk):
                    step()
                elapsed[name] += time.perf_counter() - start
                cpu[name] += time.process_time() - cpu0
    n = (steps // chunk) * chunk * episodes
    return {name: n / t for name, t in elapsed.items()}, {name: n / t for name, t in cpu.items()}


class _Timed:
    """Wraps a callable and adds its CPU time (`time.process_time`) to `total`, counting `calls` (the
    depth sensor inside `observation()`). CPU time, not wall time: on a shared machine a phase's
    wall-clock time also holds whatever else ran while this process waited for a core."""

    def __init__(self, fn):
        self.fn, self.total, self.calls = fn, 0.0, 0

    def __call__(self, *args, **kwargs):
        t = time.process_time()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.process_time() - t
            self.calls += 1

    def __getattr__(self, name):
        return getattr(self.fn, name)


def _timer_cost(n: int = 5000) -> tuple[float, float]:
    """(CPU seconds one timed call costs in all, CPU seconds it adds to its own phase) for a no-op: the
    phase timers subtract these (a CPU-clock read is a system call here, ~0.3-0.7 us)."""
    timed = _Timed(lambda: None)
    start = time.process_time()
    for _ in range(n):
        timed()
    return (time.process_time() - start) / n, timed.total / n


def profile_phases(
    env, steps: int, warmup: int = DEFAULT_WARMUP_STEPS, episodes: int = EPISODES, seed: int = 0
) -> dict:
    """Time each phase of `CommNavEnv.step`: the env steps as usual, with timers around its phases (the
    world's step pieces, evaluate, observations; the depth sensor inside them), so the profile measures
    the one step path itself. Phases are CPU time; the timers' own cost, calibrated on a no-op
    (`_timer_cost`), is taken out of the phases and the rest."""
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    whole, inside = _timer_cost()
    phase_of = {
        "begin_step": "humans (ORCA) + action",
        "run_physics": "physics (substeps)",
        "end_step": "comm + queries",
    }
    t = defaultdict(float)
    sensor = hits = misses = total = cpu = 0.0
    calls = defaultdict(int)
    sensor_calls = 0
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
        cache_info = getattr(world.geodesic, "cache_info", None)  # a cached geodesic service only
        cache0 = dict(cache_info()) if cache_info else {"hits": 0, "misses": 0}
        start, cpu0 = time.perf_counter(), time.process_time()
        try:
            for _ in range(steps):
                step()  # restarts an early-ended episode in the same house (timed as bookkeeping)
            total += time.perf_counter() - start
            cpu += time.process_time() - cpu0
        finally:
            for name in timers:
                delattr(env if name in ("evaluate", "_get_obs") else world, name)
            if depth is not None:
                builder.depth = depth
                sensor += timed.total
                sensor_calls += timed.calls
        labels = {**phase_of, "evaluate": "evaluate (geodesic, metrics)", "_get_obs": "observations"}
        for name, label in labels.items():
            t[label] += timers[name].total
            calls[label] += timers[name].calls
        info1 = cache_info() if cache_info else cache0
        hits += info1["hits"] - cache0["hits"]
        misses += info1["misses"] - cache0["misses"]
    n = steps * episodes
    phases = {}
    for key, v in t.items():
        v -= calls[key] * inside
        if key == "observations":
            if sensor_calls:
                sensor -= sensor_calls * inside
                phases["depth sensor (ray cast / render)"] = sensor / n * 1e6
            # (the sensor's timer runs inside this phase: all of its cost comes off)
            phases["other observations (comm, pose, humans)"] = (v - sensor - sensor_calls * whole) / n * 1e6
        else:
            phases[key] = v / n * 1e6
    overhead = (sum(calls.values()) + sensor_calls) * whole / n * 1e6  # every timed call, in full
    phases["reward, bookkeeping, loop"] = max(0.0, cpu / n * 1e6 - overhead - sum(phases.values()))
    return {
        "steps_per_s": n / total,
        "cpu_steps_per_s": n / cpu,
        "us_per_step": phases,
        "geodesic_cache_hit_rate": hits / (hits + misses) if hits + misses else None,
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
    env = _make_env(depth_backend, scenes_root, obs_mode, scene_names=scene_names)
    warmup, steps = _window(steps, warmup, env.cfg.max_episode_steps)
    step = _episode(env, seed, warmup)
    barrier.wait()  # all processes time the same wall-clock window
    start, cpu0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        step()
    results.put((steps / (time.perf_counter() - start), steps / (time.process_time() - cpu0)))
    env.close()


def _get_result(results, procs, poll_s: float = 2.0):
    """The next result a worker process puts on `results`; raises (instead of waiting forever) when a
    worker died without one."""

    while True:
        try:
            return results.get(timeout=poll_s)
        except queue.Empty:
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(
                    f"bench worker {dead[0].name} exited with code {dead[0].exitcode}: see its traceback"
                ) from None


def time_independent(
    processes: int,
    steps: int,
    depth_backend: str,
    scenes_root,
    obs_mode: str = "depth",
    warmup: int = DEFAULT_WARMUP_STEPS,
    seed: int = 0,
    scene_names=None,
    with_cpu: bool = False,
):
    """steps/s of each of `processes` spawned processes stepping their own env at the same time (with
    `with_cpu`: that list and the list of each one's steps per CPU-second)."""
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
    rates = [_get_result(results, procs) for _ in procs]
    for p in procs:
        p.join()
    walls, cpus = [r[0] for r in rates], [r[1] for r in rates]
    return (walls, cpus) if with_cpu else walls


def _tree_cpu_s() -> float | None:
    """CPU seconds (user + system) of this process and all its live descendants (Linux /proc), or None
    where /proc does not tell (the vector-env workers' CPU time is then not reported)."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    total, todo, seen = 0, [os.getpid()], set()
    try:
        while todo:
            pid = todo.pop()
            if pid in seen:
                continue
            seen.add(pid)
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
    except (OSError, ValueError, IndexError):
        return None
    return total / tick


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
    with_cpu: bool = False,
    main_block: bool = False,
):
    """Aggregate steps/s of a vector env: `steps` timed vector steps after `warmup` vector steps in the
    episodes of one reset (auto-resets inside the timed window are rare: an early collision). With
    `with_cpu`: (steps/s, steps per CPU-second of this process and its workers together, or None).
    `main_block`: mode "processes" with the main process stepping the first block itself."""
    from commnav.tasks.config import TaskConfig
    from commnav.tasks.vector import gymnasium_async_vector_env, make_vector_env

    warmup, steps = _window(steps, warmup, TaskConfig().max_episode_steps)
    env_kwargs = {"depth_backend": depth_backend, "scenes_root": str(scenes_root), "scene_names": scene_names}
    if mode == "async":  # gymnasium's AsyncVectorEnv, the baseline (not a CommNav vector env mode)
        venv = gymnasium_async_vector_env(num_envs, **env_kwargs)
    else:
        kwargs = {"workers": workers, "main_block": main_block} if mode == "processes" else {}
        venv = make_vector_env(num_envs, mode=mode, **env_kwargs, **kwargs)
    rng = np.random.default_rng(seed)
    try:
        venv.reset(seed=seed)
        for _ in range(warmup):
            venv.step(rng.uniform(-1, 1, size=(num_envs, 2)))
        actions = [rng.uniform(-1, 1, size=(num_envs, 2)) for _ in range(steps)]
        start, cpu0 = time.perf_counter(), _tree_cpu_s()
        for a in actions:
            venv.step(a)
        wall, cpu1 = time.perf_counter() - start, _tree_cpu_s()
    except BaseException:
        # gymnasium's AsyncVectorEnv.close() waits for a step that failed forever: terminate its workers
        venv.close(**({"terminate": True} if mode == "async" else {}))
        raise
    venv.close()
    rate = steps * num_envs / wall
    if not with_cpu:
        return rate
    cpu = None if cpu0 is None or cpu1 is None or cpu1 <= cpu0 else steps * num_envs / (cpu1 - cpu0)
    return rate, cpu


# --- an imported house ---------------------------------------------------------------------------------
def sample_import_mesh():
    """A 10 x 8 m floorplan mesh as a user would import one: outer walls, a partition with a doorway,
    a round table (a 24-sided cylinder) and an L-shaped counter."""
    import trimesh
    from shapely.geometry import box

    from commnav.scenes.config import WALL_HEIGHT

    wall = 0.2
    outer = box(0, 0, 10, 8).difference(box(wall, wall, 10 - wall, 8 - wall))
    partition = box(5.0, wall, 5.2, 3.5).union(box(5.0, 4.6, 5.2, 8 - wall))
    table = trimesh.creation.cylinder(radius=0.6, height=0.75, sections=24)
    table.apply_translation([2.5, 4.0, 0.375])
    counter = box(7.0, 6.0, 9.8, 6.6).union(box(9.2, 4.0, 9.8, 6.6))
    return trimesh.util.concatenate(
        [
            trimesh.creation.extrude_polygon(outer.union(partition), WALL_HEIGHT),
            table,
            trimesh.creation.extrude_polygon(counter, 0.95),
        ]
    )


def build_import_house(root) -> str:
    """Build `sample_import_mesh()` into the folder `root` (as `commnav scenes build --from-mesh`
    would); returns the house name."""

    from commnav.scenes.builder import build_house

    name = "import_bench"
    build_house(sample_import_mesh(), Path(root) / name, name=name, split="import")
    return name


# --- memory --------------------------------------------------------------------------------------------
def _rss_mb() -> tuple[float, float]:
    """(resident set, peak resident set) of this process in MB (Linux /proc; else the peak twice)."""
    try:
        with open("/proc/self/status") as f:
            fields = dict(line.split(":", 1) for line in f)
        return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return peak, peak


def _rss_worker(depth_backend: str, scenes_root: str, steps: int, scene_names, results) -> None:
    env = _make_env(depth_backend, scenes_root, scene_names=scene_names)
    rng = np.random.default_rng(0)
    names = list(env._scene_names)
    first = None
    for i, name in enumerate(names):
        env.reset(seed=i, options={"scene": name})
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, size=2))
            if term or trunc:
                env.reset(options={"scene": name})
        if first is None:
            first = _rss_mb()[0]
    rss, peak = _rss_mb()
    results.put({"houses": len(names), "rss_one_house_mb": first, "rss_mb": rss, "peak_mb": peak})
    env.close()


def rss_after_houses(
    depth_backend: str, scenes_root, steps: int = RSS_STEPS_PER_HOUSE, scene_names=None
) -> dict:
    """Resident memory of one env in a fresh process after `steps` steps in each of its houses (the
    train split unless `scene_names`)."""
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    args = (depth_backend, str(scenes_root), steps, scene_names, results)
    proc = ctx.Process(target=_rss_worker, args=args, daemon=True)
    proc.start()
    out = _get_result(results, [proc])
    proc.join()
    return out


# --- A/B against another checkout ----------------------------------------------------------------------
#: Alternating A/B rounds (this checkout, then the baseline, per measurement) of `bench env --baseline`.
AB_ROUNDS = 3
#: What each A/B run executes in a fresh process of its checkout: only functions this module had before
#: the A/B existed (`_make_env`, `time_one_env`, `time_vector`), so an older checkout runs it too; a
#: measurement that checkout cannot make (`main_block`) prints null.
_AB_RUNNER = """
import inspect, json, sys
from commnav.tasks import bench
a = json.loads(sys.argv[1])
if a["what"] == "one":
    env = bench._make_env(a["backend"], a["scenes"], scene_names=a["houses"])
    out = bench.time_one_env(env, a["steps"], a["warmup"], episodes=a["episodes"], seed=a["seed"])
    env.close()
elif a["main_block"] and "main_block" not in inspect.signature(bench.time_vector).parameters:
    out = None
else:
    kw = {"main_block": True} if a["main_block"] else {}
    out = bench.time_vector("processes", a["num_envs"], a["steps"], a["backend"], a["scenes"], a["warmup"],
        workers=a["workers"], seed=a["seed"], scene_names=a["houses"], with_cpu=True, **kw)
print("AB_RESULT " + json.dumps(out))
"""


class BenchEnvError(ValueError):
    """Bad input to `bench env`: the message names the problem and the fix."""


class EnvCheckout(Checkout):
    error = BenchEnvError


def run_ab_measurement(python: str, root: Path, args: dict):
    """One measurement (`_AB_RUNNER`) in a fresh process of the checkout at `root`: its result (a pair of
    steps/s and steps per CPU-second, or None when that checkout cannot make it)."""
    env = {**os.environ, "PYTHONPATH": ""}  # each checkout imports its own commnav
    proc = subprocess.run(
        [python, "-c", _AB_RUNNER, json.dumps(args)], cwd=root, capture_output=True, text=True, env=env
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("AB_RESULT ")]
    if proc.returncode != 0 or not lines:
        last = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()[-1]
        raise RuntimeError(f"bench env run in {root} failed ({proc.returncode}): {last}")
    return json.loads(lines[-1].split(" ", 1)[1])


def bench_against(
    baseline,
    scenes_root,
    houses: list[str] | None,
    steps: int,
    warmup: int,
    num_envs: int,
    backend: str = "column",
    rounds: int = AB_ROUNDS,
    print_fn=print,
) -> dict:
    """This checkout against `baseline` (another checkout with its own .venv): one env and
    ProcessVectorEnv (`num_envs` envs on all cores; this checkout also with main_block), each run in a
    fresh process, alternating this / baseline per measurement and round so a load change hits both
    alike. Prints each checkout's mean steps/s and steps per CPU-second, the median of the per-round
    ratios (this / baseline) and the 1-minute load around each measurement."""
    this, base = EnvCheckout.this(), EnvCheckout.baseline(baseline)
    cores = os.cpu_count() or 1
    vec_steps = max(50, _window(steps, warmup, 1500)[1] // 4)  # (as bench env's own vector rows)
    common = {"backend": backend, "scenes": str(scenes_root), "houses": houses, "warmup": warmup, "seed": 0}
    what = {
        f"1 env, default config ({backend})": {"what": "one", "steps": steps, "episodes": EPISODES},
        f"ProcessVectorEnv, {num_envs} envs on {cores} workers": {
            "what": "vector",
            "steps": vec_steps,
            "num_envs": num_envs,
            "workers": cores,
            "main_block": False,
        },
        f"ProcessVectorEnv, {num_envs} envs on {cores} workers, main_block": {
            "what": "vector",
            "steps": vec_steps,
            "num_envs": num_envs,
            "workers": cores,
            "main_block": True,
        },
    }
    runs = {label: {"this": [], "baseline": [], "load": []} for label in what}
    for _ in range(rounds):
        for label, args in what.items():
            runs[label]["load"].append(_load_value())
            for side, checkout in (("this", this), ("baseline", base)):
                runs[label][side].append(
                    run_ab_measurement(checkout.python, checkout.root, {**common, **args})
                )
            runs[label]["load"].append(_load_value())
    out = {}
    print_fn(
        f"A/B: this checkout vs {base.root} ({rounds} alternating rounds, a fresh process per run); "
        "ratio = median over rounds of this / baseline"
    )
    plain = runs[next(k for k, a in what.items() if a["what"] == "vector" and not a["main_block"])]
    for label, r in runs.items():
        if what[label].get("main_block") and None in r["baseline"]:
            # A baseline without the option: compared with its plain ProcessVectorEnv of the same rounds.
            r["baseline"] = plain["baseline"]
            label += " (baseline: without main_block)"
        this_runs, base_runs = r["this"], r["baseline"]
        row = {"this": this_runs, "baseline": base_runs, "load": r["load"]}
        mean = [_mean_known(x[k] for x in this_runs) for k in (0, 1)]
        base = [_mean_known(x[k] for x in base_runs) for k in (0, 1)]
        ratios = [_median_ratio(this_runs, base_runs, k) for k in (0, 1)]
        row.update(ratio_wall=ratios[0], ratio_cpu=ratios[1])
        print_fn(
            f"  {label}: this {_fig(mean[0])} steps/s, {_fig(mean[1])} steps/CPU-s; baseline "
            f"{_fig(base[0])} steps/s, {_fig(base[1])} steps/CPU-s; ratio {_fig(ratios[0], '.2f')}x (CPU "
            f"{_fig(ratios[1], '.2f')}x); 1-min load {min(r['load']):.1f}-{max(r['load']):.1f}"
        )
        out[label] = row
    return out


# A run's CPU figure is None when its window was shorter than the kernel's CPU-time tick (10 ms on
# Linux): means and ratios are then taken over the runs that have one (None if none has).
def _mean_known(values) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.fmean(known) if known else None


def _median_ratio(this_runs: list, base_runs: list, k: int) -> float | None:
    ratios = [t[k] / b[k] for t, b in zip(this_runs, base_runs, strict=True) if t[k] and b[k]]
    return statistics.median(ratios) if ratios else None


def _fig(x: float | None, spec: str = ",.0f") -> str:
    return "-" if x is None else format(x, spec)


# --- the command ---------------------------------------------------------------------------------------
def _load() -> str:
    """The 1-minute load average (`uptime`), printed beside every timing."""
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "?"


def _load_value() -> float:
    """The 1-minute load average as a number (NaN where the platform does not tell)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return math.nan


def _ratio(value: float, reference: float | None) -> str:
    return f"{value / reference:.2f}x" if reference else "-"


def bench_env(
    steps: int = 2000,
    backends: tuple[str, ...] = ("column", REFERENCE_BACKEND),
    scenes_root=None,
    num_envs: int = 8,
    warmup: int = DEFAULT_WARMUP_STEPS,
    episode_set=None,
    houses: list[str] | None = None,
    baseline=None,
    rounds: int | None = None,
) -> dict:
    """Run the measurements of the module docstring and print them; `steps` = timed steps per window
    (at most an episode minus the warm-up). Houses: `tasks.episodes.bench_houses` (the train split,
    the houses of `episode_set`, the named `houses`, or every house of a folder of imports). The first
    backend is the one measured in depth (3 humans, imported house, all cores, memory); speeds are
    compared with `raycast` (added if missing). With `baseline` (another checkout with its own .venv):
    first the A/B of `bench_against` (`rounds` alternating rounds), then the rest."""

    from rich.console import Console
    from rich.table import Table

    from commnav.scenes.catalog import default_scenes_root
    from commnav.tasks.episodes import bench_houses
    from commnav.tasks.sensors import DEPTH_BACKENDS

    unknown = [b for b in backends if b not in DEPTH_BACKENDS]
    if unknown:
        raise ValueError(f"unknown --backend(s) {unknown}: choose from {list(DEPTH_BACKENDS)}")
    rounds = AB_ROUNDS if rounds is None else rounds
    if num_envs < 1 or steps < 1 or rounds < 1:
        raise ValueError(f"--num-envs, --steps and --rounds must be >= 1 (got {num_envs}, {steps}, {rounds})")
    if baseline is not None:
        EnvCheckout.baseline(baseline)  # a bad --baseline fails before anything runs
    backends = tuple(dict.fromkeys((*backends, REFERENCE_BACKEND)))  # the reference is always there
    main = backends[0]
    if "gl" in backends:
        os.environ.setdefault("MUJOCO_GL", "egl")
    scenes_root = scenes_root or default_scenes_root()
    names = bench_houses(scenes_root, episode_set, houses)
    cores = os.cpu_count() or 1
    console = Console(width=None if sys.stdout.isatty() else 150)  # wide tables when piped to a file

    from commnav.tasks.column_cast import cast_columns
    from commnav.tasks.sensors import warm_up_column_caster

    jit_s = warm_up_column_caster()  # loaded from numba's cache (or compiled, the first time)
    jit_cached = bool(cast_columns.stats.cache_hits)
    results: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {cores} cores",
        "python": platform.python_version(),
        "warmup": warmup,
        "steps": steps,
        "main_backend": main,
        "jit_load_s": jit_s,
        "jit_from_cache": jit_cached,
        "backends": {b: {} for b in backends},
    }
    if baseline is not None:
        console.print(f"load average (1 min) {_load()}")
        results["against_baseline"] = bench_against(
            baseline, scenes_root, names, steps, warmup, num_envs, main, rounds, print_fn=console.print
        )
    envs = {b: _make_env(b, scenes_root, scene_names=names) for b in backends}
    warm, timed = _window(steps, warmup, envs[main].cfg.max_episode_steps)

    # 1. one env, one process
    load0 = _load()
    rates, cpu_rates = time_interleaved(envs, steps, warmup)
    ref, cpu_ref = rates[REFERENCE_BACKEND], cpu_rates[REFERENCE_BACKEND]
    table = Table(
        title=f"commnav bench env — 1 env, 1 process, default config (2 humans, obs_mode=depth); "
        f"{timed} timed steps x {EPISODES} episodes after {warm} warm-up steps, backends interleaved; "
        f"load average {load0} -> {_load()}"
    )
    cols = ("depth backend", "steps/s", "µs/step", "steps/CPU-s", "CPU µs/step", f"vs {REFERENCE_BACKEND}")
    for col in (*cols, "(CPU)"):
        table.add_column(col, justify="left" if col == "depth backend" else "right")
    for b, r in rates.items():
        c = cpu_rates[b]
        results["backends"][b]["one_env_steps_per_s"] = r
        results["backends"][b]["one_env_steps_per_cpu_s"] = c
        table.add_row(
            b,
            f"{r:,.0f}",
            f"{1e6 / r:,.0f}",
            f"{c:,.0f}",
            f"{1e6 / c:,.0f}",
            _ratio(r, ref),
            _ratio(c, cpu_ref),
        )
    console.print(table)

    # 2. where the time goes
    profiles = {f"{b}, 2 humans": profile_phases(env, steps, warmup, seed=100) for b, env in envs.items()}
    resets = time_resets(envs[main])
    for env in envs.values():
        env.close()
    env3 = _make_env(main, scenes_root, num_humans=3, scene_names=names)
    profiles[f"{main}, 3 humans"] = profile_phases(env3, steps, warmup, seed=100)
    env3.close()
    with tempfile.TemporaryDirectory() as tmp:
        name = build_import_house(tmp)
        env_imp = _make_env(main, tmp, scene_names=[name])
        profiles[f"{main}, imported house"] = profile_phases(env_imp, steps, warmup, seed=100)
        env_imp.close()
    results["phases_us_per_step"] = {k: p["us_per_step"] for k, p in profiles.items()}
    results["geodesic_cache_hit_rate"] = {k: p["geodesic_cache_hit_rate"] for k, p in profiles.items()}
    results.update(resets)
    phases = Table(
        title=f"one step, µs per phase (1 env); reset {resets['reset_ms']:.1f} ms, first reset in a new "
        f"house {resets['new_house_reset_ms']:.0f} ms ({main})"
    )
    phases.add_column("phase")
    for key in profiles:
        phases.add_column(key, justify="right")
    keys = list(dict.fromkeys(k for p in profiles.values() for k in p["us_per_step"]))
    for k in keys:
        phases.add_row(k, *(f"{p['us_per_step'].get(k, 0.0):,.1f}" for p in profiles.values()))
    phases.add_row("total", *(f"{sum(p['us_per_step'].values()):,.1f}" for p in profiles.values()))
    phases.add_row(
        "steps/s (timed with the phase timers)", *(f"{p['steps_per_s']:,.0f}" for p in profiles.values())
    )
    phases.add_row(
        "steps/CPU-s (timed with the phase timers)",
        *(f"{p['cpu_steps_per_s']:,.0f}" for p in profiles.values()),
    )
    hit = [p["geodesic_cache_hit_rate"] for p in profiles.values()]
    if any(h is not None for h in hit):
        phases.add_row("geodesic cache hit rate", *("-" if h is None else f"{h:.0%}" for h in hit))
    console.print(phases)

    # 3-5. all cores, vector envs, other modes
    vec_steps = max(50, timed // 4)
    load0 = _load()
    independent, independent_cpu = time_independent(
        cores, steps, main, scenes_root, warmup=warmup, scene_names=names, with_cpu=True
    )
    vec = {"scene_names": names, "with_cpu": True}
    procs = {
        b: time_vector("processes", num_envs, vec_steps, b, scenes_root, warmup, workers=cores, **vec)
        for b in backends
    }
    main_block = time_vector(
        "processes", num_envs, vec_steps, main, scenes_root, warmup, workers=cores, main_block=True, **vec
    )
    async_ = time_vector("async", cores, vec_steps, main, scenes_root, warmup, **vec)
    threads = time_vector("threads", num_envs, vec_steps, main, scenes_root, warmup, **vec)
    modes = {}
    for obs_mode in ("state", "scan"):
        env = _make_env(main, scenes_root, obs_mode=obs_mode, scene_names=names)
        modes[obs_mode] = time_one_env(env, steps, warmup)
        env.close()
    agg, agg_cpu = sum(independent), sum(independent_cpu)
    one, one_cpu = rates[main], cpu_rates[main]
    results["backends"][main].update(
        independent_processes_steps_per_s=agg,
        independent_per_process=independent,
        independent_per_process_cpu=independent_cpu,
        async_vector_steps_per_s=async_[0],
        async_vector_steps_per_cpu_s=async_[1],
        threads_steps_per_s=threads[0],
        threads_steps_per_cpu_s=threads[1],
        state_steps_per_s=modes["state"][0],
        state_steps_per_cpu_s=modes["state"][1],
        scan_steps_per_s=modes["scan"][0],
        scan_steps_per_cpu_s=modes["scan"][1],
    )
    for b, (r, c) in procs.items():
        results["backends"][b]["process_vector_steps_per_s"] = r
        results["backends"][b]["process_vector_steps_per_cpu_s"] = c
    results.update(processes=cores, num_envs=num_envs)
    table = Table(
        title=f"all {cores} cores and other modes (depth_backend={main} unless named); load average "
        f"{load0} -> {_load()}; steps/CPU-s: steps per CPU-second of every process involved"
    )
    cols = ("measurement", "steps/s", f"vs 1 env ({main})", f"vs {REFERENCE_BACKEND} same setup")
    for col in (*cols, "steps/CPU-s", "vs 1 env (CPU)"):
        table.add_column(col, justify="left" if col == "measurement" else "right")

    def cpu_cells(c):
        return ("-", "-") if c is None else (f"{c:,.0f}", _ratio(c, one_cpu))

    each = ", ".join(f"{r:,.0f}" for r in independent)
    label = f"{cores} independent processes, 1 env each (the ceiling; each {each})"
    table.add_row(
        label, f"{agg:,.0f}", _ratio(agg, one), "", f"{agg_cpu:,.0f} (sum)", _ratio(agg_cpu, one_cpu)
    )
    for b, (r, c) in procs.items():
        label = f"ProcessVectorEnv, {num_envs} envs on {cores} workers, {b}"
        table.add_row(
            label, f"{r:,.0f}", _ratio(r, one), _ratio(r, procs[REFERENCE_BACKEND][0]), *cpu_cells(c)
        )
    results["backends"][main]["process_vector_main_block_steps_per_s"] = main_block[0]
    results["backends"][main]["process_vector_main_block_steps_per_cpu_s"] = main_block[1]
    label = f"ProcessVectorEnv, {num_envs} envs on {cores} workers, main_block (this process steps one)"
    table.add_row(label, f"{main_block[0]:,.0f}", _ratio(main_block[0], one), "", *cpu_cells(main_block[1]))
    label = f"gymnasium AsyncVectorEnv, {cores} processes"
    table.add_row(label, f"{async_[0]:,.0f}", _ratio(async_[0], one), "", *cpu_cells(async_[1]))
    label = f"ThreadedVectorEnv, {num_envs} envs, 1 process"
    table.add_row(label, f"{threads[0]:,.0f}", _ratio(threads[0], one), "", *cpu_cells(threads[1]))
    for obs_mode, label in (
        ("state", '1 env, obs_mode="state" (no images)'),
        ("scan", '1 env, obs_mode="scan"'),
    ):
        r, c = modes[obs_mode]
        table.add_row(label, f"{r:,.0f}", _ratio(r, one), "", *cpu_cells(c))
    console.print(table)

    # 7-8. memory, JIT
    rss = rss_after_houses(main, scenes_root, scene_names=names)
    results["memory"] = rss
    console.print(
        f"memory ({main}): one env in a fresh process, RSS {rss['rss_one_house_mb']:,.0f} MB after one "
        f"house, {rss['rss_mb']:,.0f} MB (peak {rss['peak_mb']:,.0f} MB) after {RSS_STEPS_PER_HOUSE} "
        f"steps in each of its {rss['houses']} houses"
    )
    how = (
        "loaded from numba's on-disk cache" if jit_cached else "compiled (first run here: cached from now on)"
    )
    console.print(f"numba JIT: the column caster {how} in {jit_s:.2f} s in this process")
    return results
