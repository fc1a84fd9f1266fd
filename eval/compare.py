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


def paired_comparison(run_a: Path, run_b: Path, metrics: tuple[str, ...] = TABLE_METRICS) -> dict:
    """A minus B over the shared episodes, per metric (module doc)."""
    label_a, rows_a = _rows(run_a)
    label_b, rows_b = _rows(run_b)
    id_a, id_b = _identity(rows_a), _identity(rows_b)
    shared = sorted(set(id_a) & set(id_b))
    if not shared:
        raise ValueError(f"{run_a} and {run_b} share no episode: evaluate both on the same episode set")
    clash = [e for e in shared if id_a[e] != id_b[e]]
    if clash:
        raise ValueError(
            f"episode {clash[0]!r} is {id_a[clash[0]]} (house, reset seed) in {run_a} but {id_b[clash[0]]} "
            f"in {run_b}: the runs used different episode sets, so they cannot be paired"
        )
    name_a, name_b = run_names([label_a, label_b], [run_a, run_b])
    out = {
        "a": {"run": str(run_a), "label": label_a, "name": name_a, "episodes": len(id_a)},
        "b": {"run": str(run_b), "label": label_b, "name": name_b, "episodes": len(id_b)},
        "shared_episodes": len(shared),
        "metrics": {},
    }
    for m in metrics:
        va, vb = _per_episode(rows_a, m), _per_episode(rows_b, m)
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
    return out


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
    return "\n".join(head) + "\n" + table


def _no_nan(obj):
    """JSON has no NaN: undefined numbers become null."""
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, float) and math.isnan(obj):
        return None
    return obj


def compare_runs(run_a: Path, run_b: Path, out: Path | None = None) -> tuple[dict, str]:
    """`commnav compare`: the comparison and its markdown; written to `out/compare.{json,md}` if given."""
    result = paired_comparison(Path(run_a), Path(run_b))
    md = comparison_markdown(result)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / COMPARE_MD, md.encode())
        atomic_write_bytes(out / COMPARE_JSON, json.dumps(_no_nan(result), indent=1).encode())
    return result, md
