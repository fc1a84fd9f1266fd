"""`commnav compare A B`: the paired difference of two evaluation runs over the episodes they share.

Two policies evaluated on the same fixed episodes differ by much less than their separate CIs suggest:
most of an episode's outcome comes from the episode itself (the house, the target's route), so the
per-episode difference has a much smaller spread. For each metric:
- the unit is the episode: a value is first averaged over the run's seeds (as eval/aggregate.py does);
- episodes are paired by id, and must agree on house and reset seed (else they are not the same
  episode: an error); episodes where the metric is undefined in either run are left out of it;
- `diff` = mean over paired episodes of (A - B), `ci95_half` = 1.96 sd / sqrt(n) (normal approximation,
  sample sd, like every CI in eval/aggregate.py), plus how many episodes A is above / below B.

Runs are named by their label and, where it differs, their folder ("comm (comm-ft) vs comm (comm-ppo)":
`formatting.run_names`). A run is a `commnav eval` output folder (results.json), or a folder holding
only its `episodes.csv` (the per-episode table that docs/results keep).

Training seeds: either side may be several runs, one per training seed of the same method
(`commnav compare A1 A2 A3 --vs B1 B2 B3`). Each episode's value is then the mean over that side's runs
(every run weighs the same, whatever its number of eval seeds; runs where the metric is undefined for
the episode are left out of its mean), the paired difference is taken over the episodes every run
shares, and each side also reports every run's own mean over those episodes and their spread (sd over
runs): a difference the per-episode CI calls clear but the seeds scatter across says "these checkpoints
differ", not "these methods".
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from commnav.fileio import atomic_write_bytes

from .aggregate import TABLE_METRICS, Z95
from .formatting import HEADERS, fmt, markdown_table, run_names
from .results_io import RESULTS_JSON, load_results

COMPARE_JSON = "compare.json"
COMPARE_MD = "compare.md"


def _rows(run_dir: Path) -> tuple[str, list[dict]]:
    run_dir = Path(run_dir)
    if (run_dir / RESULTS_JSON).is_file():
        res = load_results(run_dir)
        return res["config"]["label"], res["episodes"]
    table = run_dir / "episodes.csv"
    if not table.is_file():
        raise FileNotFoundError(
            f"{run_dir} holds neither {RESULTS_JSON} nor episodes.csv: pass a `commnav eval` output folder"
        )
    with table.open(newline="") as f:
        rows = [{k: (None if v == "" else v) for k, v in r.items()} for r in csv.DictReader(f)]
    return run_dir.name, rows


def _per_episode(rows: list[dict], metric: str) -> dict[str, float]:
    """Episode id -> the metric's mean over the run's seeds (NaN where undefined in every seed)."""
    sums: dict[str, list[float]] = {}
    for r in rows:
        if metric not in r:
            raise ValueError(f"episode {r.get('episode_id')!r} has no metric {metric!r}")
        v = r[metric]
        sums.setdefault(r["episode_id"], [])
        if v is not None and not math.isnan(float(v)):
            sums[r["episode_id"]].append(float(v))
    return {k: (sum(v) / len(v) if v else math.nan) for k, v in sums.items()}


def _identity(rows: list[dict]) -> dict[str, tuple[str, str]]:
    return {r["episode_id"]: (str(r["scene"]), str(r["reset_seed"])) for r in rows}


def _per_episode_over_runs(runs: list[list[dict]], metric: str) -> dict[str, float]:
    """Episode id -> the mean over runs of each run's per-episode value (NaN where undefined in all)."""
    per_run = [_per_episode(rows, metric) for rows in runs]
    out = {}
    for ep in per_run[0]:
        vals = [p[ep] for p in per_run if ep in p and not math.isnan(p[ep])]
        out[ep] = sum(vals) / len(vals) if vals else math.nan
    return out


def _side(paths: list[Path]) -> tuple[list[str], list[list[dict]], dict[str, tuple[str, str]]]:
    """One side of a comparison: its runs' labels, rows, and the episodes all of them share (with the
    house and reset seed each agrees on)."""
    labels, runs, ident = [], [], None
    for p in paths:
        label, rows = _rows(p)
        ids = _identity(rows)
        if ident is not None:
            _check_same_episodes(ident, ids, paths[0], p)
            ident = {e: ident[e] for e in ident if e in ids}
        else:
            ident = ids
        labels.append(label)
        runs.append(rows)
    return labels, runs, ident


def _check_same_episodes(id_a: dict, id_b: dict, run_a: Path, run_b: Path) -> None:
    clash = [e for e in sorted(set(id_a) & set(id_b)) if id_a[e] != id_b[e]]
    if clash:
        raise ValueError(
            f"episode {clash[0]!r} is {id_a[clash[0]]} (house, reset seed) in {run_a} but {id_b[clash[0]]} "
            f"in {run_b}: the runs used different episode sets, so they cannot be paired"
        )


def _as_paths(runs) -> list[Path]:
    paths = [Path(runs)] if isinstance(runs, str | Path) else [Path(r) for r in runs]
    if not paths:
        raise ValueError("a side of the comparison names no run: give at least one evaluation folder")
    if len(set(p.resolve() for p in paths)) < len(paths):
        raise ValueError("a side names the same run twice: give each training seed's run once")
    return paths


def compare_sides(runs: list[Path], vs: list[Path] | None) -> tuple[list[Path], list[Path]]:
    """The command line's sides: `A B`, or `A1 A2 ... --vs B1 --vs B2 ...`."""
    if vs:
        return list(runs), list(vs)
    if len(runs) != 2:
        raise ValueError(
            f"compare takes two runs A B (got {len(runs)}); for several training seeds per side give "
            "A's runs and each of B's with --vs: `commnav compare A1 A2 --vs B1 --vs B2`"
        )
    return [runs[0]], [runs[1]]


def paired_comparison(run_a, run_b, metrics: tuple[str, ...] = TABLE_METRICS) -> dict:
    """A minus B over the shared episodes, per metric (module doc). `run_a` / `run_b`: a run folder, or a
    list of them (one per training seed of the same method)."""
    paths_a, paths_b = _as_paths(run_a), _as_paths(run_b)
    labels_a, runs_a, id_a = _side(paths_a)
    labels_b, runs_b, id_b = _side(paths_b)
    shared = sorted(set(id_a) & set(id_b))
    if not shared:
        raise ValueError(
            f"{paths_a[0]} and {paths_b[0]} share no episode: evaluate both on the same episode set"
        )
    _check_same_episodes(id_a, id_b, paths_a[0], paths_b[0])
    label_a, label_b = (" / ".join(dict.fromkeys(labels)) for labels in (labels_a, labels_b))
    name_a, name_b = run_names([label_a, label_b], [paths_a[0], paths_b[0]])
    if len(paths_a) > 1 or len(paths_b) > 1:
        name_a, name_b = (
            f"{label} ({len(paths)} runs)" for label, paths in ((label_a, paths_a), (label_b, paths_b))
        )
    out = {
        "a": _side_summary(paths_a, label_a, name_a, id_a),
        "b": _side_summary(paths_b, label_b, name_b, id_b),
        "shared_episodes": len(shared),
        "metrics": {},
    }
    for m in metrics:
        va, vb = _per_episode_over_runs(runs_a, m), _per_episode_over_runs(runs_b, m)
        a = np.array([va[e] for e in shared])
        b = np.array([vb[e] for e in shared])
        ok = ~(np.isnan(a) | np.isnan(b))
        d = a[ok] - b[ok]
        n = int(d.size)
        out["metrics"][m] = {
            "n": n,
            "a_mean": float(a[ok].mean()) if n else math.nan,
            "b_mean": float(b[ok].mean()) if n else math.nan,
            "diff": float(d.mean()) if n else math.nan,
            "ci95_half": float(Z95 * d.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
            "a_higher": int((d > 0).sum()),
            "b_higher": int((d < 0).sum()),
        }
        if len(runs_a) > 1 or len(runs_b) > 1:
            for key, runs in (("a", runs_a), ("b", runs_b)):
                means = [_mean_over(_per_episode(rows, m), shared) for rows in runs]
                out["metrics"][m][f"{key}_run_means"] = means
                out["metrics"][m][f"{key}_run_sd"] = (
                    float(np.std(means, ddof=1)) if len(means) > 1 else math.nan
                )
    return out


def _mean_over(values: dict[str, float], episodes: list[str]) -> float:
    v = np.array([values[e] for e in episodes])
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else math.nan


def _side_summary(paths: list[Path], label: str, name: str, ident: dict) -> dict:
    side = {"run": str(paths[0]), "label": label, "name": name, "episodes": len(ident)}
    if len(paths) > 1:
        side["runs"] = [str(p) for p in paths]
    return side


def _diff(metric: str, x: float, sign: bool = False) -> str:
    """A difference: one more decimal than the means (rates to 0.001, step counts to 0.1)."""
    if math.isnan(x):
        return "-"
    d = 1 if metric == "S_steps" else 3
    return f"{x:+.{d}f}" if sign else f"{x:.{d}f}"


def comparison_markdown(result: dict) -> str:
    # "name" (label and folder): compare.json files written before it existed hold only the label.
    a, b = (result[k].get("name", result[k]["label"]) for k in ("a", "b"))
    body = []
    for m, s in result["metrics"].items():
        half = s["ci95_half"]
        lo, hi = s["diff"] - half, s["diff"] + half
        ci = "-" if math.isnan(half) else f"[{_diff(m, lo)}, {_diff(m, hi)}]"
        body.append(
            [
                HEADERS.get(m, m),
                fmt(m, s["a_mean"]),
                fmt(m, s["b_mean"]),
                _diff(m, s["diff"], sign=True),
                ci,
                f"{s['a_higher']} : {s['b_higher']}",
                str(s["n"]),
            ]
        )
    head = [
        f"# {a} vs {b}: paired over {result['shared_episodes']} shared episodes",
        "",
        f"A = `{result['a']['run']}`, B = `{result['b']['run']}`. diff = mean of (A - B) per episode, "
        "95% CI = 1.96 sd / sqrt(n); 'A : B higher' counts the episodes where each is higher.",
        "",
    ]
    table = markdown_table(["metric", "A", "B", "A - B", "95% CI", "A : B higher", "n"], body)
    return "\n".join(head) + "\n" + table + _runs_markdown(result)


def _runs_markdown(result: dict) -> str:
    """With several runs on a side: each run's own mean over the shared episodes, and their spread."""
    metrics = result["metrics"]
    if not any("a_run_means" in s for s in metrics.values()):
        return ""
    names = list(metrics)
    rows = []
    for key in ("a", "b"):
        side = result[key]
        runs = side.get("runs", [side["run"]])
        for i, run in enumerate(runs):
            rows.append(
                [f"{key.upper()}: `{run}`"] + [fmt(m, metrics[m][f"{key}_run_means"][i]) for m in names]
            )
        if len(runs) > 1:
            rows.append(
                [f"{key.upper()}: sd over {len(runs)} runs"]
                + [_sd(m, metrics[m][f"{key}_run_sd"]) for m in names]
            )
    head = [
        "",
        "Each run's own mean over the shared episodes (one run per training seed); the paired rows above "
        "average each episode over a side's runs first.",
        "",
    ]
    return "\n".join(head) + "\n" + markdown_table(["run"] + [HEADERS.get(m, m) for m in names], rows)


def _sd(metric: str, x: float) -> str:
    return "-" if math.isnan(x) else _diff(metric, x)


def _no_nan(obj):
    """JSON has no NaN: undefined numbers become null."""
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, float) and math.isnan(obj):
        return None
    return obj


def compare_runs(run_a, run_b, out: Path | None = None) -> tuple[dict, str]:
    """`commnav compare`: the comparison and its markdown; written to `out/compare.{json,md}` if given.
    Either side: a run folder or a list of them (training seeds)."""
    result = paired_comparison(run_a, run_b)
    md = comparison_markdown(result)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / COMPARE_MD, md.encode())
        atomic_write_bytes(out / COMPARE_JSON, json.dumps(_no_nan(result), indent=1).encode())
    return result, md
