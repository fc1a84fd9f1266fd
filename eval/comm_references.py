"""COMM against honest references (docs/results/comm_references.md): on a `commnav collect` dataset's
instances, a COMM module's ground-plane error beside what a reader of the message gets without learning.

References (all in the speaker's frame, like COMM's estimate):
- ``last_seen``: x_l itself, where the speaker last saw the target;
- ``carried``: x_l carried along the seen heading x_d at the walking speed for x_t steps and stopped at
  the first wall (the house's nav grid, the free space the humans walk in): people turn at walls, so the
  free point before the wall is the better guess (the scripted explorer's dead reckoning);
- ``dead_reckoning``: the same walk not bounded by walls (tasks.comm.geometric_estimate);
- ``mean_target``: the mean target of the dataset's train split, separately for x_h = 1 and x_h = 0.
With x_h = 0 the speaker saw nothing (x_l = x_d = 0): every reference there is the x_h = 0 mean target.

Groups (``GROUPS``): all, x_h = 1, x_h = 1 with x_t > 0, x_h = 1 per message age bin (``AGE_BINS``),
x_h = 0, and x_h = 1, x_t > 0 split by whether the carried walk met a wall (what a wall ahead of the
target is worth: COMM does not see the house). Per group and estimator: n, mean and median error; per
reference the paired difference COMM - reference (mean over the group's instances) with a 95% bootstrap
CI that resamples whole episodes (instances of one episode are not independent: a speaker's message
changes little from one sample to the next); the same for the gated COMM (``GATED``) against x_l.
Deterministic: same data and model -> the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

import commnav.jit  # noqa: F401  (prints the one-time compile notice; commnav/jit.py)
from commnav.policies.comm_net import geometric_estimates
from commnav.scenes.catalog import default_scenes_root
from commnav.scenes.navgrid import NavGrid
from commnav.tasks.comm_data import CommDataset
from commnav.tasks.config import TaskConfig

__all__ = [
    "AGE_BINS",
    "BOOTSTRAP_REPS",
    "GROUPS",
    "REFERENCES",
    "ReferenceData",
    "carried_estimates",
    "cluster_bootstrap_ci",
    "compare_on",
    "load_reference_data",
]

#: Message age bins (x_t, steps since the speaker last saw the target; 10 steps = 1 s), x_h = 1 only:
#: just seen / walked < 4 m / < 17 m / longer.
AGE_BINS = (("x_t = 0", 0, 0), ("x_t 1-50", 1, 50), ("x_t 51-200", 51, 200), ("x_t > 200", 201, math.inf))
#: Group name -> what it holds (the order of the report's rows).
GROUPS = (
    "all",
    "x_h = 1",
    "x_h = 1, x_t > 0",
    *(f"x_h = 1, {name}" for name, _, _ in AGE_BINS),
    "x_h = 0",
    "x_h = 1, x_t > 0, walk met a wall",
    "x_h = 1, x_t > 0, walk met no wall",
)
#: Beside COMM itself: COMM with x_l while the speaker sees the target (x_h = 1, x_t = 0: the target is
#: at x_l), the residual head's gate (policies.comm_net.residual_gate) applied to any COMM after the fact.
GATED = "comm_gated"
#: Reference key -> the label the report shows.
REFERENCES = {
    "last_seen": "last seen x_l",
    "carried": "x_l carried, stopped at walls",
    "dead_reckoning": "dead reckoning, unbounded",
    "mean_target": "mean target",
}
BOOTSTRAP_REPS = 2000
_BOOTSTRAP_SEED = 20261224
_BOOTSTRAP_BLOCK = 250  # replicates per matrix product (bounds the (reps, episodes) weight matrix)
_FIELDS = ("x_h", "x_t", "x_l", "x_d", "target", "house", "episode", "speaker_pose")
_EVAL_BATCH = 8192


@dataclass
class ReferenceData:
    """One split of a dataset with every reference's estimate (speaker frame, float64 (N, 3))."""

    root: Path
    split: str
    mode: str
    fields: dict[str, np.ndarray]  # _FIELDS
    references: dict[str, np.ndarray]  # REFERENCES keys
    episode_ids: np.ndarray  # (N,) int: the instance's episode (house, seed), 0..episodes-1

    def __len__(self) -> int:
        return len(self.fields["target"])

    @property
    def episodes(self) -> int:
        return int(self.episode_ids.max()) + 1 if len(self) else 0


# --- the wall-stopped walk ---------------------------------------------------------------------------------
@numba.njit(cache=True)
def _carry_kernel(free, origin_x, origin_y, resolution, pose, x_l, x_d, length, step, out):
    """Per instance: march from x_l along x_d (speaker frame) in ``step`` metres up to ``length``; the
    last sample whose world cell is free (the start itself when the first one is blocked)."""
    h, w = free.shape
    for i in range(len(length)):
        out[i, 0], out[i, 1], out[i, 2] = x_l[i, 0], x_l[i, 1], x_l[i, 2]
        norm = math.hypot(x_d[i, 0], x_d[i, 1])
        if norm == 0.0 or length[i] <= 0.0:
            continue
        ux, uy = x_d[i, 0] / norm, x_d[i, 1] / norm
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        samples = int(math.ceil(length[i] / step))
        for k in range(1, samples + 1):
            t = min(k * step, length[i])
            px, py = x_l[i, 0] + t * ux, x_l[i, 1] + t * uy
            wx, wy = pose[i, 0] + c * px - s * py, pose[i, 1] + s * px + c * py
            col = math.floor((wx - origin_x) / resolution)
            row = math.floor((wy - origin_y) / resolution)
            if row < 0 or row >= h or col < 0 or col >= w or not free[int(row), int(col)]:
                break
            out[i, 0], out[i, 1] = px, py


def carried_estimates(
    x_l: np.ndarray,
    x_d: np.ndarray,
    x_t: np.ndarray,
    speaker_pose: np.ndarray,
    grid: NavGrid,
    walking_speed_per_step: float,
) -> np.ndarray:
    """x_l (N, 3) carried along the ground direction of x_d for ``walking_speed_per_step * x_t`` metres
    and stopped before the first blocked cell of ``grid`` (world poses ``speaker_pose`` (N, 3) place the
    speaker frame in the house); a zero x_d leaves x_l. Sampled at half the grid resolution, so no
    one-cell wall is stepped over. float64 (N, 3), speaker frame (z: x_l's)."""
    x_l = np.ascontiguousarray(x_l, dtype=np.float64).reshape(-1, 3)
    n = len(x_l)
    out = np.empty((n, 3), dtype=np.float64)
    if n == 0:
        return out
    length = walking_speed_per_step * np.asarray(x_t, dtype=np.float64).reshape(n)
    _carry_kernel(
        np.ascontiguousarray(grid.free, dtype=np.bool_),
        float(grid.origin[0]),
        float(grid.origin[1]),
        float(grid.resolution),
        np.ascontiguousarray(speaker_pose, dtype=np.float64).reshape(n, 3),
        x_l,
        np.ascontiguousarray(x_d, dtype=np.float64).reshape(n, 3),
        np.ascontiguousarray(length),
        0.5 * float(grid.resolution),
        out,
    )
    return out


# --- data ---------------------------------------------------------------------------------------------------
def _mean_targets(ds: CommDataset, split: str) -> dict[int, np.ndarray]:
    """The train split's mean target for x_h = 1 and x_h = 0 (the split's own when there is no train)."""
    source = "train" if ds.count("train") else split
    arr = ds.load(source, fields=["x_h", "target"])
    t = arr["target"].astype(np.float64)
    seen = arr["x_h"] > 0.5
    return {v: (t[seen == bool(v)] if (seen == bool(v)).any() else t).mean(axis=0) for v in (0, 1)}


def load_reference_data(
    root: Path | str, split: str = "val", scenes_root: Path | None = None
) -> ReferenceData:
    """A dataset split's fields and every reference's estimate on it."""
    ds = CommDataset(root)
    if not ds.shards(split):  # (an unknown split name raises there)
        raise ValueError(
            f"{ds.root} has no {split!r} instances: collect it with `commnav collect --out {ds.root}` "
            "(the validation houses hold the instances a module was not trained on)"
        )
    f = ds.load(split, fields=list(_FIELDS))
    cfg = TaskConfig.from_overrides(**ds.manifest["config"]["task"])
    speed = cfg.walking_speed * cfg.control_timestep
    seen = f["x_h"] > 0.5
    means = _mean_targets(ds, split)
    unseen_guess = means[0]

    carried = np.empty((len(seen), 3), dtype=np.float64)
    scenes = Path(scenes_root or default_scenes_root())
    names = ds.house_names()
    for h in np.unique(f["house"]):
        rows = np.flatnonzero(f["house"] == h)
        grid = NavGrid.load(scenes / names[int(h)], "navgrid")  # the grid the crowd walks on
        carried[rows] = carried_estimates(
            f["x_l"][rows], f["x_d"][rows], f["x_t"][rows], f["speaker_pose"][rows], grid, speed
        )
    refs = {
        "last_seen": f["x_l"].astype(np.float64),
        "carried": carried,
        "dead_reckoning": geometric_estimates(f, speed),
        "mean_target": np.where(seen[:, None], means[1], means[0]),
    }
    for est in refs.values():
        est[~seen] = unseen_guess
    pairs = np.stack([f["house"].astype(np.int64), f["episode"].astype(np.int64)], axis=1)
    _, episode_ids = np.unique(pairs, axis=0, return_inverse=True)
    return ReferenceData(
        root=ds.root,
        split=split,
        mode=str(ds.manifest["config"].get("mode", "sampled")),
        fields=f,
        references=refs,
        episode_ids=episode_ids.reshape(-1),
    )


def predict_comm(comm, data: ReferenceData) -> np.ndarray:
    """``comm.estimate`` over the split (x_p read shard by shard, never all in memory): float64 (N, 3)."""
    ds = CommDataset(data.root)
    out, at = np.empty((len(data), 3), dtype=np.float64), 0
    for _, arrays in ds.iter_shards(data.split, fields=["x_h", "x_t", "x_l", "x_d", "x_p"]):
        n = len(arrays["x_h"])
        for i in range(0, n, _EVAL_BATCH):
            batch = {k: np.array(v[i : i + _EVAL_BATCH]) for k, v in arrays.items()}  # a writable copy
            out[at + i : at + i + len(batch["x_h"])] = comm.estimate(batch)
        at += n
    return out


# --- statistics ---------------------------------------------------------------------------------------------
def group_masks(x_h: np.ndarray, x_t: np.ndarray, walled: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """GROUPS -> (N,) bool; ``walled``: where the carried walk stopped at a wall (None: nowhere)."""
    seen = np.asarray(x_h) > 0.5
    x_t = np.asarray(x_t)
    walled = np.zeros(len(seen), bool) if walled is None else np.asarray(walled, bool)
    moving = seen & (x_t > 0)
    masks = {"all": np.ones(len(seen), bool), "x_h = 1": seen, "x_h = 1, x_t > 0": moving}
    for name, lo, hi in AGE_BINS:
        masks[f"x_h = 1, {name}"] = seen & (x_t >= lo) & (x_t <= hi)
    masks["x_h = 0"] = ~seen
    masks["x_h = 1, x_t > 0, walk met a wall"] = moving & walled
    masks["x_h = 1, x_t > 0, walk met no wall"] = moving & ~walled
    return masks


def walk_met_a_wall(data: ReferenceData) -> np.ndarray:
    """(N,) bool: the wall-stopped walk ended short of the unbounded one."""
    gap = data.references["carried"][:, :2] - data.references["dead_reckoning"][:, :2]
    return np.hypot(gap[:, 0], gap[:, 1]) > 1e-6


def cluster_bootstrap_ci(
    values: np.ndarray,
    clusters: np.ndarray,
    masks: dict[str, np.ndarray],
    reps: int = BOOTSTRAP_REPS,
    seed: int = _BOOTSTRAP_SEED,
) -> dict[str, tuple[float, float]]:
    """95% percentile CI of the mean of ``values`` within each mask, resampling whole clusters (episodes)
    with replacement: every replicate draws as many clusters as there are and takes the mean over the
    masked instances they hold. The same draws serve every mask (one set of replicates per call)."""
    values = np.asarray(values, dtype=np.float64)
    clusters = np.asarray(clusters)
    k = int(clusters.max()) + 1 if len(clusters) else 0
    out = {name: (math.nan, math.nan) for name in masks}
    if k == 0:
        return out
    sums = {n: np.bincount(clusters[m], values[m], minlength=k) for n, m in masks.items()}
    counts = {n: np.bincount(clusters[m], minlength=k).astype(np.float64) for n, m in masks.items()}
    rng = np.random.default_rng(seed)
    means = {n: [] for n in masks}
    for start in range(0, reps, _BOOTSTRAP_BLOCK):
        w = rng.multinomial(k, np.full(k, 1.0 / k), size=min(_BOOTSTRAP_BLOCK, reps - start)).astype(float)
        for n in masks:
            num, den = w @ sums[n], w @ counts[n]
            means[n].append(np.divide(num, den, out=np.full_like(num, np.nan), where=den > 0))
    for n in masks:
        m = np.concatenate(means[n])
        m = m[np.isfinite(m)]
        if len(m) and counts[n].sum() > 0:
            out[n] = (float(np.percentile(m, 2.5)), float(np.percentile(m, 97.5)))
    return out


def _errors(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.hypot(pred[:, 0] - target[:, 0], pred[:, 1] - target[:, 1])


def compare_on(data: ReferenceData, comm_pred: np.ndarray, label: str) -> dict:
    """The section of one model on one dataset split: per group, every estimator's n / mean / median and
    the paired COMM - reference differences with their cluster-bootstrap CIs."""
    target = data.fields["target"].astype(np.float64)
    masks = group_masks(data.fields["x_h"], data.fields["x_t"], walk_met_a_wall(data))
    seen_now = (data.fields["x_h"] > 0.5) & (data.fields["x_t"] == 0)
    gated = np.where(seen_now[:, None], data.references["last_seen"], comm_pred)
    errors = {"comm": _errors(comm_pred, target), GATED: _errors(gated, target)}
    errors.update({k: _errors(v, target) for k, v in data.references.items()})
    cis = {
        ref: cluster_bootstrap_ci(errors["comm"] - errors[ref], data.episode_ids, masks) for ref in REFERENCES
    }
    gated_ci = cluster_bootstrap_ci(errors[GATED] - errors["last_seen"], data.episode_ids, masks)
    groups = []
    for name, m in masks.items():
        n = int(m.sum())
        row = {"group": name, "n": n, "episodes": int(len(np.unique(data.episode_ids[m])))}
        row["mean_error_m"] = {k: float(e[m].mean()) if n else None for k, e in errors.items()}
        row["median_error_m"] = {k: float(np.median(e[m])) if n else None for k, e in errors.items()}
        row["comm_minus"] = {
            ref: {
                "mean": float((errors["comm"][m] - errors[ref][m]).mean()) if n else None,
                "ci95": [None if math.isnan(v) else v for v in cis[ref][name]],
            }
            for ref in REFERENCES
        }
        row["gated_minus_last_seen"] = {
            "mean": float((errors[GATED][m] - errors["last_seen"][m]).mean()) if n else None,
            "ci95": [None if math.isnan(v) else v for v in gated_ci[name]],
        }
        groups.append(row)
    return {
        "model": label,
        "data": str(data.root),
        "split": data.split,
        "mode": data.mode,
        "instances": len(data),
        "episodes": data.episodes,
        "groups": groups,
    }


def beats(section: dict, group: str, ref: str = "last_seen") -> bool | None:
    """True when COMM's error is lower than ``ref``'s in ``group`` with the CI below 0 (None: no data)."""
    row = next(g for g in section["groups"] if g["group"] == group)
    hi = row["comm_minus"][ref]["ci95"][1]
    return None if hi is None else bool(hi < 0)
