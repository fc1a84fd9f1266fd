"""Per-episode rows -> per-metric aggregates (docs/TASK.md §9).

Statistics, for each metric (NaN / None = "not defined for this episode", e.g. `comm_error_mean` with
no message; such episodes are left out of that metric only):
- The unit is the episode. With several evaluation seeds an episode's value is first averaged over
  its seeds, because the seeds re-run the *same* episodes and are not independent samples.
- `mean`: mean over episodes. `ci95` (`ci95_method` names which):
  - "wilson" for a rate (every defined value of the metric, over all seeds, is 0 or 1: S, any message,
    identified...): the Wilson score interval for the mean over the n episodes, so it stays in [0, 1]
    (the normal approximation left it near rates of 0 or 1 and collapsed to a point at 0 and 1).
    With several seeds an episode's value is a fraction of its seeds; the interval treats the mean as
    a rate over n episodes, which is conservative (a value in [0, 1] varies at most as a 0/1 one).
  - "normal" otherwise: mean +- 1.96 * sd / sqrt(n) with the sample sd (ddof=1) over the n episodes.
  `ci95_half` is half the interval's width (for "normal", the +- value). NaN when n < 2.
  Results files written before `ci95_method` existed hold normal intervals for every metric.
- `seed_means`: one mean over episodes per seed; `seed_mean` / `seed_std` (ddof=1): their mean and
  sample std, the paper's +- values. `seed_std` is NaN with fewer than two seeds.
"""

from __future__ import annotations

import math

import numpy as np

from commnav.tasks.metrics import COLLISION_KINDS, PAPER_METRICS

#: Metric order of the paper's tables, then the communication extras (keys from tasks/metrics.py).
METRICS = (*PAPER_METRICS, "messages", "any_message", "identified", "comm_error_mean")
#: The columns of the paper's Tables I-III.
TABLE_METRICS = PAPER_METRICS
#: z for a two-sided 95% normal interval (as documented above; 1.96, not 1.959964).
Z95 = 1.96
#: `ci95_method` values (module doc).
WILSON, NORMAL = "wilson", "normal"


def wilson_interval(p: float, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a rate p observed over n trials: always within [0, 1]."""
    z2n = z * z / n
    centre = (p + z2n / 2) / (1 + z2n)
    half = z / (1 + z2n) * math.sqrt(max(p * (1 - p), 0.0) / n + z2n / (4 * n))
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _is_rate(values: np.ndarray) -> bool:
    """Every defined value is 0 or 1 (a success flag, not a score)."""
    defined = values[~np.isnan(values)]
    return bool(defined.size) and bool(np.isin(defined, (0.0, 1.0)).all())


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
    method = WILSON if _is_rate(values) else NORMAL
    if n < 2:
        ci = [math.nan, math.nan]
    elif method == WILSON:
        ci = list(wilson_interval(mean, n))
    else:
        ci = [mean - Z95 * sd / math.sqrt(n), mean + Z95 * sd / math.sqrt(n)]
    half = (ci[1] - ci[0]) / 2
    seed_means = [float(x) for x in _nanmean(values, axis=0)]
    finite_seeds = [x for x in seed_means if not math.isnan(x)]
    return {
        "mean": mean,
        "sd": sd,
        "n": n,
        "ci95": ci,
        "ci95_half": half,
        "ci95_method": method,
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


# --- ES-loss decomposition (docs/EVALUATION.md) ------------------------------------------------------------
#: Why an episode is not an ES success, in report order ("ok" = ES); each episode (x seed) is in exactly one.
LOSS_CATEGORIES = ("never_found", "collision_after_found", "too_few_found_steps", "ok")


def _flag(row: dict, key: str) -> bool:
    v = row.get(key)
    return v is not None and not (isinstance(v, float) and math.isnan(v)) and bool(v)


def loss_category(row: dict) -> str:
    """ok (ES), else never found (not S), else a collision after found (CR: a human collision ends the
    episode, so after the first found step), else too few found steps."""
    if _flag(row, "ES"):
        return "ok"
    if not _flag(row, "S"):
        return "never_found"
    return "collision_after_found" if _flag(row, "CR") else "too_few_found_steps"


def es_loss_decomposition(rows: list[dict]) -> dict:
    """Counts over the rows (one per episode and seed) of each :data:`LOSS_CATEGORIES`, and of each
    collision kind (tasks.metrics.COLLISION_KINDS) among the collisions after found; ``kinds`` is None when
    a row of those lacks the kind fields (a results file written before the episode log)."""
    counts = dict.fromkeys(LOSS_CATEGORIES, 0)
    kinds: dict | None = dict.fromkeys(COLLISION_KINDS, 0)
    for row in rows:
        cat = loss_category(row)
        counts[cat] += 1
        if cat != "collision_after_found" or kinds is None:
            continue
        if any(row.get(f"CR_{k}") is None for k in COLLISION_KINDS):
            kinds = None
            continue
        for k in COLLISION_KINDS:
            kinds[k] += int(_flag(row, f"CR_{k}"))
    return {"n": len(rows), "counts": counts, "kinds": kinds}
