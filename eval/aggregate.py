"""Per-episode rows -> per-metric aggregates (docs/TASK.md §9).

Statistics, for each metric (NaN / None = "not defined for this episode", e.g. `comm_error_mean` with
no message; such episodes are left out of that metric only):
- The unit is the episode. With several evaluation seeds an episode's value is first averaged over
  its seeds, because the seeds re-run the *same* episodes and are not independent samples.
- `mean`: mean over episodes. `ci95`: normal approximation, mean +- 1.96 * sd / sqrt(n) with the sample
  sd (ddof=1) over the n episodes; used for every metric, binary ones included (with n = 400 the
  normal and Wilson intervals differ by < 0.01 except at rates near 0 or 1, where this one is narrower
  and can leave [0, 1]; it is left unclipped so it stays symmetric). NaN when n < 2.
- `seed_means`: one mean over episodes per seed; `seed_mean` / `seed_std` (ddof=1): their mean and
  sample std, the paper's +- values. `seed_std` is NaN with fewer than two seeds.
"""

from __future__ import annotations

import math

import numpy as np

from commnav.tasks.metrics import PAPER_METRICS

#: Metric order of the paper's tables, then the communication extras (keys from tasks/metrics.py).
METRICS = (*PAPER_METRICS, "messages", "any_message", "identified", "comm_error_mean")
#: The columns of the paper's Tables I-III.
TABLE_METRICS = PAPER_METRICS
#: z for a two-sided 95% normal interval (as documented above; 1.96, not 1.959964).
Z95 = 1.96


def _value(row: dict, metric: str) -> float:
    if metric not in row:
        raise ValueError(
            f"row for episode {row.get('episode_id')!r} seed {row.get('seed')!r} lacks metric "
            f"{metric!r}: rows must carry every aggregated metric (None when undefined)"
        )
    v = row[metric]
    return math.nan if v is None else float(v)


def _nanmean(a: np.ndarray, axis=None):
    """Mean ignoring NaN; NaN (no warning) where every value is NaN."""
    finite = ~np.isnan(a)
    count = finite.sum(axis=axis)
    total = np.where(finite, a, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def metric_stats(values: np.ndarray) -> dict:
    """Aggregate one metric from values[n_episodes, n_seeds] (NaN = undefined)."""
    ep = _nanmean(values, axis=1)
    ep = ep[~np.isnan(ep)]
    n = int(ep.size)
    mean = float(ep.mean()) if n else math.nan
    sd = float(ep.std(ddof=1)) if n > 1 else math.nan
    half = Z95 * sd / math.sqrt(n) if n > 1 else math.nan
    seed_means = [float(x) for x in _nanmean(values, axis=0)]
    finite_seeds = [x for x in seed_means if not math.isnan(x)]
    return {
        "mean": mean,
        "sd": sd,
        "n": n,
        "ci95": [mean - half, mean + half],
        "ci95_half": half,
        "seed_means": seed_means,
        "seed_mean": float(np.mean(finite_seeds)) if finite_seeds else math.nan,
        "seed_std": float(np.std(finite_seeds, ddof=1)) if len(finite_seeds) > 1 else math.nan,
    }


def aggregate(rows: list[dict], metrics=METRICS) -> dict:
    """Rows (each with "seed", "episode_id", metrics) -> {"n_episodes", "seeds", "metrics": {m: stats}}.

    The statistics are described in the module docstring. Missing (seed, episode) pairs count as NaN.
    """
    if not rows:
        raise ValueError("no episode rows to aggregate: run at least one episode")
    seeds = sorted({int(r["seed"]) for r in rows})
    episode_ids = sorted({str(r["episode_id"]) for r in rows})
    s_index = {s: j for j, s in enumerate(seeds)}
    e_index = {e: i for i, e in enumerate(episode_ids)}
    keys = [(int(r["seed"]), str(r["episode_id"])) for r in rows]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise ValueError(f"two rows for episode {dup[1]!r} seed {dup[0]}: each (seed, episode) once")
    out = {}
    for m in metrics:
        values = np.full((len(episode_ids), len(seeds)), np.nan)
        for r in rows:
            values[e_index[str(r["episode_id"])], s_index[int(r["seed"])]] = _value(r, m)
        out[m] = metric_stats(values)
    return {"n_episodes": len(episode_ids), "n_rows": len(rows), "seeds": seeds, "metrics": out}
