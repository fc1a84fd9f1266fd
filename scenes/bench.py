"""Benchmarks of the scene-level services: `commnav bench geodesic` and `commnav bench scenes`.

`bench_geodesic` times `GeodesicService` on a house navigation grid: a `NavGrid`, a house folder
(its `navgrid.npy/.json`), or, by default, `synthetic_house_grid` (rooms with doorways, a corridor,
furniture), so the benchmark runs without generated scenes.

`bench_scenes` times the whole `commnav scenes build` command (a fresh process, into a temp folder) and
samples the memory of its process tree; with a baseline checkout it runs that one's build too and
compares the houses' content hashes (docs/SCENES.md "Building many houses").
"""

from __future__ import annotations

import json
import math
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from commnav.checkout import Checkout
from commnav.scenes.config import (
    DOOR_WIDTH,
    GRID_RESOLUTION,
    HOUSE_X_RANGE,
    HOUSE_Y_RANGE,
    NAV_INFLATION_RADIUS,
    ROBOT_STEP_LENGTH,
    WALL_THICKNESS,
)
from commnav.scenes.geodesic import GeodesicService
from commnav.scenes.navgrid import NavGrid

#: Distance an agent covers per step at top speed (robot and humans alike), for the moving case.
STEP_LENGTH = ROBOT_STEP_LENGTH


def synthetic_house_grid(
    seed: int = 0,
    size: tuple[float, float] = (HOUSE_X_RANGE[1], HOUSE_Y_RANGE[1]),
    resolution: float = GRID_RESOLUTION,
    furniture: int = 8,
) -> NavGrid:
    """A house-like navigation grid (already inflated by `NAV_INFLATION_RADIUS`).

    Five rooms off a central corridor, joined by `DOOR_WIDTH` doorways in `WALL_THICKNESS` walls, plus
    `furniture` random boxes; the largest free region is kept, as the scene builder does.
    """
    width, height = size
    if width < 8.0 or height < 6.0:
        raise ValueError(f"synthetic house size {size} is too small: use at least (8, 6) metres")
    rng = np.random.default_rng(seed)
    nx, ny = round(width / resolution), round(height / resolution)
    occ = np.zeros((ny, nx), dtype=bool)

    def cells(v: float) -> int:
        return round(v / resolution)

    t = max(cells(WALL_THICKNESS), 1)
    occ[:t, :] = occ[-t:, :] = occ[:, :t] = occ[:, -t:] = True

    def wall(x0: float, y0: float, x1: float, y1: float, doors: list[float]) -> None:
        """Axis-aligned wall from (x0, y0) to (x1, y1) with doorways centred at `doors`."""
        if x0 == x1:
            c = cells(x0)
            occ[cells(y0) : cells(y1), c : c + t] = True
            for d in doors:
                occ[cells(d - DOOR_WIDTH / 2) : cells(d + DOOR_WIDTH / 2), c : c + t] = False
        else:
            r = cells(y0)
            occ[r : r + t, cells(x0) : cells(x1)] = True
            for d in doors:
                occ[r : r + t, cells(d - DOOR_WIDTH / 2) : cells(d + DOOR_WIDTH / 2)] = False

    # A corridor across the middle; rooms above and below open onto it.
    y_lo, y_hi = 0.42 * height, 0.58 * height
    wall(0, y_lo, width, y_lo, [0.2 * width, 0.62 * width])
    wall(0, y_hi, width, y_hi, [0.15 * width, 0.5 * width, 0.85 * width])
    wall(0.4 * width, 0, 0.4 * width, y_lo, [0.2 * height])
    wall(0.33 * width, y_hi, 0.33 * width, height, [])
    wall(0.7 * width, y_hi, 0.7 * width, height, [0.8 * height])
    for _ in range(furniture):
        bx, by = rng.uniform(0.5, width - 1.5), rng.uniform(0.5, height - 1.5)
        sx, sy = rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.0)
        occ[cells(by) : cells(by + sy), cells(bx) : cells(bx + sx)] = True
    grid = NavGrid(~occ, (0.0, 0.0), resolution, 0.0).inflated(NAV_INFLATION_RADIUS)
    return grid.largest_component()[0]


def _load(source: NavGrid | str | Path | None) -> tuple[NavGrid, str]:
    if source is None:
        return synthetic_house_grid(), "synthetic house (seed 0)"
    if isinstance(source, NavGrid):
        return source, "given grid"
    return NavGrid.load(Path(source)), str(source)


def _walk(svc: GeodesicService, rng: np.random.Generator, steps: int, step: float) -> np.ndarray:
    """A trajectory of `steps` positions `step` apart along shortest paths to random goals."""
    grid = svc.navgrid
    pos = grid.sample_free(rng, 1)[0]
    out: list[np.ndarray] = []
    while len(out) < steps:
        goal = grid.sample_free(rng, 1)[0]
        if not math.isfinite(svc.distance(pos, goal)):
            continue
        way = svc.path(pos, goal)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(way, axis=0), axis=1))])
        s = np.arange(step, cum[-1], step)
        pts = np.column_stack([np.interp(s, cum, way[:, 0]), np.interp(s, cum, way[:, 1])])
        out.extend(pts[: steps - len(out)])
        if len(pts):
            pos = pts[-1]
    return np.array(out)


def _per_call_us(fn, items, repeat: int = 3) -> float:
    """CPU µs per call (process time, best of `repeat` passes: other load on the machine stays out)."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.process_time()
        for item in items:
            fn(*item)
        best = min(best, time.process_time() - t0)
    return best / max(len(items), 1) * 1e6


def _rss_bytes() -> int:
    """Resident set size of this process (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return 0


_JIT_PROBE = """
import time
t0 = time.process_time()
import numpy as np
import commnav.scenes.geodesic as g
from commnav.scenes.bench import synthetic_house_grid
t1 = time.process_time()
grid = synthetic_house_grid(size=(9.0, 7.0))
a, b = grid.sample_free(np.random.default_rng(0), 2)
def use():
    s = g.GeodesicService(grid)
    f = s.distances_from(a); f(b); f.at([a, b])
    s.distance(a, b); s.batch_distance([a], [b]); s.line_of_sight(a, b); s.path(a, b)
t2 = time.process_time(); use(); t3 = time.process_time(); use(); t4 = time.process_time()
print(t1 - t0, (t3 - t2) - (t4 - t3))
"""


def jit_costs() -> dict:
    """CPU seconds to compile the kernels with an empty numba cache, and to load them from the cache, each
    in a fresh process (the first use of every API minus a second, warm use); plus the module import."""

    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for key in ("compile_s", "cached_load_s"):
            run = subprocess.run(
                [sys.executable, "-c", _JIT_PROBE],
                capture_output=True,
                text=True,
                env=env,
                check=True,
            )
            imp, cost = map(float, run.stdout.split())
            out[key] = cost
            out["import_s"] = imp
    return out


def bench_geodesic(
    source: NavGrid | str | Path | None = None,
    n_queries: int = 500,
    seed: int = 0,
    console=None,
    jit: bool = True,
) -> dict:
    """Time the geodesic service; prints a rich table and returns the figures (CPU µs unless noted).

    Keys: build_s, corners, nbytes (the service's arrays), los_us, nonlos_us (random pairs with /
    without line of sight), moving_us (one robot-target query per step, both moving `STEP_LENGTH` along
    shortest paths), moving_los_share, batch_us (per pair), field_build_us, field_call_us and
    field_at_us (one point per call along the target's walk: the oracle's use), path_us,
    rss_growth_bytes (resident memory after 20 x the moving workload minus before), and with `jit`
    the JIT costs of `jit_costs` (compile_s, cached_load_s, import_s).
    """
    from rich.console import Console
    from rich.table import Table

    if n_queries < 1:
        raise ValueError(f"--queries must be >= 1 (got {n_queries})")
    grid, name = _load(source)
    rng = np.random.default_rng(seed)
    builds = []
    for _ in range(3):
        t0 = time.perf_counter()
        svc = GeodesicService(grid)
        builds.append(time.perf_counter() - t0)
    a, b = grid.sample_free(rng, 4 * n_queries), grid.sample_free(rng, 4 * n_queries)
    seen = np.array([svc.line_of_sight(p, q) for p, q in zip(a, b, strict=True)])
    los = list(zip(a[seen], b[seen], strict=True))[:n_queries]
    hidden = list(zip(a[~seen], b[~seen], strict=True))[:n_queries]
    out: dict = {
        "grid": name,
        "shape": list(grid.free.shape),
        "build_s": min(builds),
        "corners": svc.n_corners,
        "nbytes": svc.nbytes(),
    }
    out["los_us"] = _per_call_us(svc.distance, los)
    out["nonlos_us"] = _per_call_us(svc.distance, hidden)
    steps = max(n_queries, 200)
    robot, target = _walk(svc, rng, steps, STEP_LENGTH), _walk(svc, rng, steps, STEP_LENGTH)
    pairs = list(zip(robot, target, strict=True))
    out["moving_us"] = _per_call_us(svc.distance, pairs)
    out["moving_los_share"] = float(np.mean([svc.line_of_sight(p, q) for p, q in pairs]))
    ha, hb = np.array([p for p, _ in hidden]), np.array([q for _, q in hidden])
    out["batch_us"] = _per_call_us(svc.batch_distance, [(ha, hb)]) / max(len(hidden), 1)
    sources = grid.sample_free(rng, 20)
    out["field_build_us"] = _per_call_us(svc.distances_from, [(s,) for s in sources])
    field = svc.distances_from(robot[0])  # the oracle's use: fixed start, moving target
    out["field_call_us"] = _per_call_us(field, [(p,) for p in target])
    out["field_at_us"] = _per_call_us(lambda p: field.at(p[None]), [(p,) for p in target])
    out["path_us"] = _per_call_us(svc.path, hidden[: max(len(hidden) // 4, 1)])
    # Memory: nothing is cached, so resident memory must not grow with queries.
    rss0 = _rss_bytes()
    for _ in range(20):
        for p, q in pairs:
            svc.distance(p, q)
            field(q)
    out["rss_growth_bytes"] = _rss_bytes() - rss0
    out["queries_for_rss"] = 20 * len(pairs)
    if jit:
        out.update(jit_costs())
    # Machine-speed reference: the Python-side figures include call overhead of this size.
    tiny = np.arange(8.0)
    t0 = time.process_time()
    for _ in range(20_000):
        tiny + tiny  # noqa: B018
    out["numpy_add_us"] = (time.process_time() - t0) / 20_000 * 1e6

    table = Table(title=f"geodesic service: {name}, grid {grid.free.shape[1]}x{grid.free.shape[0]}")
    table.add_column("measurement (CPU time per call)")
    table.add_column("value", justify="right")
    table.add_row("build (s, best of 3)", f"{out['build_s']:.3f}")
    table.add_row("convex corners / service arrays", f"{out['corners']} / {out['nbytes'] / 1e6:.2f} MB")
    table.add_row(f"distance, line of sight ({len(los)} pairs)", f"{out['los_us']:.1f} µs")
    table.add_row(f"distance, no line of sight ({len(hidden)} pairs)", f"{out['nonlos_us']:.1f} µs")
    table.add_row(
        f"moving pair ({steps} steps of {STEP_LENGTH:.3f} m, {100 * out['moving_los_share']:.0f}% in sight)",
        f"{out['moving_us']:.1f} µs",
    )
    table.add_row("batch_distance, no line of sight, per pair", f"{out['batch_us']:.1f} µs")
    table.add_row("distances_from(source) build", f"{out['field_build_us']:.1f} µs")
    table.add_row("DistanceField(point) along the target's walk", f"{out['field_call_us']:.1f} µs")
    table.add_row("DistanceField.at(one point) along the target's walk", f"{out['field_at_us']:.1f} µs")
    table.add_row("path(a, b), no line of sight", f"{out['path_us']:.1f} µs")
    table.add_row(
        f"resident memory growth over {out['queries_for_rss']} queries",
        f"{out['rss_growth_bytes'] / 1e6:.2f} MB",
    )
    if jit:
        table.add_row("JIT: compile, empty cache, new process (s)", f"{out['compile_s']:.2f}")
        table.add_row("JIT: load from the cache, new process (s)", f"{out['cached_load_s']:.3f}")
        table.add_row("import scenes.geodesic (numba included, s)", f"{out['import_s']:.2f}")
    table.add_row("reference: one 8-element numpy add", f"{out['numpy_add_us']:.2f} µs")
    (console or Console()).print(table)
    return out


# --- the scene build, as a user waits for it (`commnav bench scenes`) ------------------------------
#: What the projection is for: the issue-sized build of docs/BENCHMARKS.md.
PROJECT_TO_HOUSES = 10_000
#: Seconds between two samples of the build's process tree (its memory; a worker that lives shorter
#: than this may be missed, so a build of a few houses can show no worker).
_SAMPLE_EVERY_S = 0.1
#: The build's own closing line: "N houses built, M already valid, in S s with W worker(s) -> OUT".
_BUILD_LINE = re.compile(r"(\d+) houses built, (\d+) already valid, in ([0-9.]+) s with (\d+) worker")


class BenchScenesError(ValueError):
    """Bad input to `bench_scenes`: the message names the problem and the fix."""


class BuildCheckout(Checkout):
    error = BenchScenesError


@dataclass
class BuildTiming:
    """One `commnav scenes build` run: times, memory of its process tree, the load, the houses' hashes."""

    label: str
    count: int
    wall_s: float  # the whole command (imports, workers, manifest)
    build_s: float  # the build itself, as the command reports it
    cpu_s: float  # user + system of the command and its workers
    main_peak_rss: int  # bytes (VmHWM of the main process)
    worker_peak_rss: int  # bytes (the largest VmHWM of any worker)
    main_rss_quarter: int  # main's resident memory a quarter into the run, and at its last sample
    main_rss_end: int
    worker_rss_quarter: int  # the largest worker's resident memory then, and at the last sample
    worker_rss_end: int
    load_before: float  # 1-minute load average
    load_after: float
    hashes: dict  # house name -> content hash (manifest.json)

    @property
    def houses_per_s(self) -> float:
        return self.count / self.build_s if self.build_s > 0 else math.inf

    def projected_s(self, houses: int = PROJECT_TO_HOUSES) -> float:
        """The whole command for `houses`: its start-up plus the build at this rate."""
        return (self.wall_s - self.build_s) + houses / self.houses_per_s


def _proc_status(pid: int) -> dict[str, int]:
    """VmRSS / VmHWM of a process in bytes (empty once it is gone, or off Linux)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    key, value = line.split(":", 1)
                    out[key] = int(value.split()[0]) * 1024
    except (OSError, ValueError):
        return {}
    return out


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(p) for p in f.read().split()]
    except (OSError, ValueError):
        return []


class _TreeMemory:
    """Samples the resident memory of a process and its descendants (the build's workers) while it runs:
    the peaks (VmHWM, kept by the kernel, so a spike between samples still counts) and a timeline."""

    def __init__(self, pid: int):
        self.pid = pid
        self.main_peak = 0
        self.worker_peak = 0
        self.timeline: list[tuple[float, int, int]] = []  # (seconds, main RSS, largest worker RSS)
        self._t0 = time.perf_counter()

    def sample(self) -> None:
        main = _proc_status(self.pid)
        if not main:
            return
        self.main_peak = max(self.main_peak, main.get("VmHWM", 0))
        worker_rss = 0
        todo = _children(self.pid)
        while todo:
            pid = todo.pop()
            status = _proc_status(pid)
            self.worker_peak = max(self.worker_peak, status.get("VmHWM", 0))
            worker_rss = max(worker_rss, status.get("VmRSS", 0))
            todo.extend(_children(pid))
        self.timeline.append((time.perf_counter() - self._t0, main.get("VmRSS", 0), worker_rss))

    def at_fraction(self, fraction: float) -> tuple[int, int]:
        """(main RSS, largest worker RSS) at the first sample past `fraction` of the run (workers
        running: the start-up samples before any worker exists are skipped)."""
        running = [s for s in self.timeline if s[2] > 0] or self.timeline or [(0.0, 0, 0)]
        t_end = running[-1][0]
        t0 = running[0][0]
        for t, main, worker in running:
            if t >= t0 + fraction * (t_end - t0):
                return main, worker
        return running[-1][1], running[-1][2]


def _build_command(checkout: BuildCheckout, split: str, count: int, workers: int, out: Path) -> list[str]:
    cmd = [checkout.python, "-m", "commnav_cli", "scenes", "build", "--split", split, "--count", str(count)]
    return cmd + ["--out", str(out), "--workers", str(workers)]


def run_build_once(checkout: BuildCheckout, split: str, count: int, workers: int, out: Path) -> BuildTiming:
    """Run `commnav scenes build` of `checkout` into the new folder `out` as a fresh process, sampling
    its process tree's memory; raises BenchScenesError (with the command's last output) if it fails."""
    load_before = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(
            _build_command(checkout, split, count, workers, out),
            cwd=checkout.root,
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "COLUMNS": "200"},  # the closing line unwrapped
        )
        memory = _TreeMemory(proc.pid)
        while proc.poll() is None:
            memory.sample()
            time.sleep(_SAMPLE_EVERY_S)
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        log.seek(0)
        output = log.read()
    if proc.returncode != 0:
        tail = " | ".join(line.strip() for line in output.strip().splitlines()[-3:])
        raise BenchScenesError(
            f"{checkout.label} checkout ({checkout.root}): `commnav scenes build --count {count}` failed "
            f"(exit {proc.returncode}): {tail}"
        )
    match = _BUILD_LINE.search(output)
    build_s = float(match.group(3)) if match else wall
    manifest = json.loads((out / "manifest.json").read_text())
    quarter, end = memory.at_fraction(0.25), memory.at_fraction(1.0)
    return BuildTiming(
        label=checkout.label,
        count=count,
        wall_s=wall,
        build_s=build_s,
        cpu_s=(cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime),
        main_peak_rss=memory.main_peak,
        worker_peak_rss=memory.worker_peak,
        main_rss_quarter=quarter[0],
        main_rss_end=end[0],
        worker_rss_quarter=quarter[1],
        worker_rss_end=end[1],
        load_before=load_before,
        load_after=os.getloadavg()[0],
        hashes={h["name"]: h["content_hash"] for h in manifest["houses"]},
    )


def _mb(n: int) -> str:
    return f"{n / 2**20:.0f} MB"


def bench_scenes(
    count: int = 200,
    workers: int = 0,
    split: str = "train",
    baseline: Path | str | None = None,
    repeats: int = 1,
    keep: Path | str | None = None,
    print_fn=print,
) -> dict:
    """Time `commnav scenes build --split SPLIT --count N --workers W` into a temp folder, as a fresh
    process: houses/s, the projected time for PROJECT_TO_HOUSES houses, CPU time, the peak resident
    memory of the main process and of its workers (with their memory a quarter into the run and at
    the end: flat memory means these agree), and the 1-minute load before and after. With `baseline`
    (another checkout with its own .venv) the two alternate, baseline first (B A B A ...), `repeats`
    runs each: the ratios (baseline / this, build time and CPU time per house) and whether every
    house's content hash agrees between the checkouts. `keep`: build into this new folder (one
    sub-folder per run) and leave it; by default each run's houses are deleted after it.
    Returns {"runs": [figures], "this": the fastest run of this checkout, "baseline": ..., "ratio",
    "cpu_ratio" (medians over the pairs), "identical"}."""
    from commnav.cores import resolve_workers

    if count < 1 or repeats < 1:
        raise BenchScenesError(
            f"--count and --repeats must be >= 1 (got {count}, {repeats}): e.g. --count 200 --repeats 2"
        )
    if split not in ("train", "val", "test"):
        raise BenchScenesError(f"unknown split '{split}' (--split): use train, val or test")
    workers = resolve_workers(workers)
    checkouts = [BuildCheckout.this()]
    if baseline is not None:
        checkouts.insert(0, BuildCheckout.baseline(baseline))  # the baseline first: this one is not favoured
    if keep is not None and Path(keep).exists():
        raise BenchScenesError(f"--keep {keep} already exists: name a new folder")
    print_fn(
        f"bench scenes: `commnav scenes build --split {split} --count {count} --workers {workers}`, "
        f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}"
    )
    runs: list[BuildTiming] = []
    with tempfile.TemporaryDirectory(prefix="commnav_bench_scenes_") as tmp:
        for r in range(repeats):
            for c in checkouts:
                out = (Path(keep) if keep is not None else Path(tmp)) / f"{c.label}_{r}"
                t = run_build_once(c, split, count, workers, out)
                runs.append(t)
                _print_run(t, print_fn)
                if keep is None:  # 10,000 houses are 1.5 GB (and 90,000 files: minutes to delete)
                    shutil.rmtree(out, ignore_errors=True)
    result: dict = {"runs": [_figures(t) for t in runs]}
    for c in checkouts:
        result[c.label] = _figures(min((t for t in runs if t.label == c.label), key=lambda t: t.build_s))
    if baseline is not None:
        pairs = list(zip(runs[0::2], runs[1::2], strict=True))  # (baseline, this), run next to each other
        result["ratio"] = statistics.median(b.build_s / t.build_s for b, t in pairs)
        result["cpu_ratio"] = statistics.median(b.cpu_s / t.cpu_s for b, t in pairs)
        hashes = {t.label: t.hashes for t in runs}
        names = set(hashes["baseline"]) | set(hashes["this"])
        differ = sorted(n for n in names if hashes["baseline"].get(n) != hashes["this"].get(n))
        result["identical"] = not differ and all(t.hashes == hashes[t.label] for t in runs)
        same = "byte-identical (all content hashes agree)" if result["identical"] else f"DIFFER: {differ[:5]}"
        print_fn(
            f"  ratio baseline / this (median of {len(pairs)} pair(s)): build time {result['ratio']:.2f}x, "
            f"CPU time {result['cpu_ratio']:.2f}x; houses {same}"
        )
    return result


def _figures(t: BuildTiming) -> dict:
    return {**vars(t), "hashes": None, "houses_per_s": t.houses_per_s, "projected_s": t.projected_s()}


def _print_run(t: BuildTiming, print_fn) -> None:
    print_fn(
        f"  {t.label}: {t.houses_per_s:.1f} houses/s ({t.count} in {t.build_s:.1f} s, command "
        f"{t.wall_s:.1f} s, CPU {t.cpu_s:.1f} s = {t.cpu_s / t.count * 1e3:.0f} ms per house); "
        f"projected {PROJECT_TO_HOUSES:,} houses: {t.projected_s() / 60:.1f} min; load "
        f"{t.load_before:.2f} -> {t.load_after:.2f}"
    )
    print_fn(
        f"    peak RSS main {_mb(t.main_peak_rss)}, largest worker {_mb(t.worker_peak_rss)}; "
        f"RSS a quarter in / at the end: main {_mb(t.main_rss_quarter)} / {_mb(t.main_rss_end)}, "
        f"worker {_mb(t.worker_rss_quarter)} / {_mb(t.worker_rss_end)}"
    )
