"""Micro-benchmarks of the scene-level services (`commnav bench geodesic`).

`bench_geodesic` times `GeodesicService` on a house navigation grid: a `NavGrid`, a house folder
(its `navgrid.npy/.json`), or, by default, `synthetic_house_grid` (rooms with doorways, a corridor,
furniture), so the benchmark runs without generated scenes.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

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
