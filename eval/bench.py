"""`commnav bench eval`: the whole `commnav eval` command timed, as a user waits for it.

Each timed run is a fresh `python -m commnav_cli eval ...` process (imports, kernel cache load, scene
loading, workers, result writing all counted) into a new out dir. Before the timed runs, each checkout
runs a one-episode eval twice: the first compiles the numba kernels its cache lacks (once per checkout
and machine), the second is warm; their difference is reported as the compile time, and no timed figure
contains it. With `baseline` (another checkout with its own `.venv`, e.g. `git worktree add /tmp/base
COMMIT`), the two run alternately (A B A B ...) on the same episodes, so a load change on a shared
machine hits both alike; the ratio is baseline wall / this wall.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from commnav import checkout
from commnav.jit import COMPILE_NOTICE
from commnav.policies import is_checkpoint_path

from .worker import TIMING_FIELDS


class BenchEvalError(ValueError):
    """Bad input to `bench_eval`: the message names the problem and the fix."""


class Checkout(checkout.Checkout):
    error = BenchEvalError


@dataclass
class EvalTiming:
    wall_s: float  # the whole command
    run_s: float  # the episodes phase (results.json timing.wall_s)
    episodes: int
    env_steps: int
    load: tuple[float, float, float]  # 1/5/15-min load average when the run ended
    compiled: bool  # the numba compile notice was printed
    rows: list  # the episodes' rows without their timing fields, to compare checkouts


def _eval_command(checkout: Checkout, policy: str, episodes: int, workers: int, out: Path, scenes) -> list:
    if is_checkpoint_path(policy) and not Path(policy).is_absolute() and Path(policy).exists():
        policy = str(Path(policy).resolve())  # the same file for both checkouts
    cmd = [checkout.python, "-m", "commnav_cli", "eval", "--policy", policy, "--episodes", str(episodes)]
    cmd += ["--workers", str(workers), "--out", str(out), "--force"]
    if scenes is not None:
        cmd += ["--scenes", str(scenes)]
    return cmd


def run_eval_once(checkout: Checkout, policy: str, episodes: int, workers: int, scenes=None) -> EvalTiming:
    """One whole `commnav eval` command in a fresh process of `checkout`, into a throwaway out dir."""
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        out = Path(tmp) / "out"
        cmd = _eval_command(checkout, policy, episodes, workers, out, scenes)
        env = {**os.environ, "PYTHONPATH": ""}  # each checkout imports its own commnav
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=checkout.root, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            last = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()[-1]
            raise RuntimeError(f"the {checkout.label} checkout's eval failed ({proc.returncode}): {last}")
        results = json.loads((out / "results.json").read_text())
    rows = results["episodes"]
    return EvalTiming(
        wall_s=wall,
        run_s=float(results["timing"]["wall_s"]),
        episodes=len(rows),
        env_steps=sum(int(r["env_steps"]) for r in rows),
        load=os.getloadavg(),
        compiled=COMPILE_NOTICE in proc.stderr,
        rows=[{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows],
    )


def _load(t: EvalTiming) -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*t.load)


def bench_eval(
    policy: str = "explorer",
    episodes: int = 400,
    workers: int = 2,
    baseline: Path | None = None,
    repeats: int = 1,
    scenes_root: Path | None = None,
    print_fn=print,
) -> dict:
    """Time `commnav eval --policy P --episodes N --workers W` (module doc); print and return the figures:
    per checkout and repeat the whole-command wall time, episodes/s and env-steps/s over it (and over
    the episodes phase alone), the load average, the first-run compile time, and the ratio."""
    if episodes < 1 or workers < 1 or repeats < 1:
        raise BenchEvalError(
            f"--episodes, --workers and --repeats must be >= 1 (got {episodes}, {workers}, {repeats})"
        )
    checkouts = [Checkout.this()] + ([Checkout.baseline(baseline)] if baseline is not None else [])
    print_fn(
        f"bench eval: --policy {policy} --episodes {episodes} --workers {workers}, {os.cpu_count()} cores, "
        "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    )
    compile_s = {}
    for c in checkouts:
        first = run_eval_once(c, policy, 1, 1, scenes_root)
        warm = run_eval_once(c, policy, 1, 1, scenes_root)
        compile_s[c.label] = max(0.0, first.wall_s - warm.wall_s)
        what = "numba compiled kernels" if first.compiled else "kernels already cached"
        print_fn(
            f"  {c.label}: first 1-episode run {first.wall_s:.1f} s, warm {warm.wall_s:.1f} s ({what}: "
            f"compile {compile_s[c.label]:.1f} s, in no figure below)"
        )
    timings: dict[str, list[EvalTiming]] = {c.label: [] for c in checkouts}
    for r in range(repeats):
        for c in checkouts:  # alternating: A B A B
            t = run_eval_once(c, policy, episodes, workers, scenes_root)
            timings[c.label].append(t)
            print_fn(
                f"  {c.label} #{r + 1}: whole command {t.wall_s:.1f} s, "
                f"{t.episodes / t.wall_s:.2f} episodes/s, {t.env_steps / t.wall_s:,.0f} env-steps/s "
                f"({t.env_steps:,} steps; episodes phase {t.run_s:.1f} s, "
                f"{t.env_steps / t.run_s:,.0f} env-steps/s), {_load(t)}"
            )
    best = {k: min(v.wall_s for v in ts) for k, ts in timings.items()}
    summary = {"policy": policy, "episodes": episodes, "workers": workers, "compile_s": compile_s}
    summary["runs"] = {
        k: [{f: v for f, v in vars(t).items() if f != "rows"} for t in ts] for k, ts in timings.items()
    }
    summary["best_wall_s"] = best
    if baseline is not None:
        summary["ratio"] = best["baseline"] / best["this"]
        pairs = zip(timings["this"], timings["baseline"], strict=True)
        summary["identical_episodes"] = all(a.rows == b.rows for a, b in pairs)
        print_fn(
            f"  ratio (baseline / this, best of {repeats}): {summary['ratio']:.2f}x "
            f"({best['baseline']:.1f} s -> {best['this']:.1f} s); every episode's row identical "
            f"(timing aside): {summary['identical_episodes']}"
        )
    return summary
