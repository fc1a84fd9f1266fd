"""A small synthetic communication dataset in the layout of `commnav collect` (written by tasks.comm_data's
own writers), with a learnable S -> target relation, and
a language JSONL beside it. For the COMM pretraining tests: seconds to write, seconds to train on."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from commnav.tasks.comm_data import empty_arrays, write_manifest, write_shard
from commnav.tasks.config import TaskConfig


def synth_arrays(n: int, path_length: int, rng: np.random.Generator, speed: float) -> dict[str, np.ndarray]:
    """x_h = 1: the target walked on from x_l along x_d for x_t steps (plus noise); x_h = 0: it is
    near where the speaker's path started (so x_p carries the information)."""
    # Speaker path: a smooth walk ending at the origin heading +x (the speaker's frame).
    turn = np.cumsum(rng.normal(0.0, 0.08, (n, path_length)), axis=1)
    turn -= turn[:, -1:]
    step = np.stack((np.cos(turn), np.sin(turn), np.zeros_like(turn)), axis=2) * speed
    x_p = -np.flip(np.cumsum(np.flip(step, axis=1), axis=1), axis=1)
    x_p = np.concatenate((x_p[:, 1:], np.zeros((n, 1, 3))), axis=1)
    x_h = (rng.random(n) < 0.6).astype(np.float32)
    x_t = np.where(x_h > 0, rng.integers(0, 60, n), 0).astype(np.float32)
    ang = rng.uniform(-math.pi, math.pi, n)
    dist = rng.uniform(0.5, 4.0, n)
    x_l = np.stack((dist * np.cos(ang), dist * np.sin(ang), np.full(n, 0.9)), axis=1)
    head = rng.uniform(-math.pi, math.pi, n)
    x_d = np.stack((np.cos(head), np.sin(head), np.zeros(n)), axis=1)
    seen = x_l + x_d * (speed * x_t)[:, None] + rng.normal(0.0, 0.3, (n, 3)) * [1, 1, 0]
    unseen = x_p[:, 0] + rng.normal(0.0, 1.5, (n, 3)) * [1, 1, 0] + [0, 0, 0.9]
    target = np.where(x_h[:, None] > 0, seen, unseen)
    x_l *= x_h[:, None]
    x_d *= x_h[:, None]
    return {
        "x_h": x_h,
        "x_t": x_t,
        "x_l": x_l,
        "x_d": x_d,
        "x_p": x_p,
        "target": target,
        "house": rng.integers(0, 2, n),
        "episode": np.arange(n),
        "step": rng.integers(0, 500, n),
        "speaker": np.ones(n),
        "speaker_pose": rng.normal(0, 3, (n, 3)),
        "target_pose": rng.normal(0, 3, (n, 3)),
    }


def write_synthetic_dataset(
    root: Path, n_train: int = 1200, n_val: int = 400, path_length: int = 100, seed: int = 0, shard: int = 500
) -> Path:
    """Shards and manifest written with tasks.comm_data's own writers (the collector's layout)."""
    root = Path(root)
    cfg = TaskConfig(path_length=path_length)
    speed = cfg.walking_speed * cfg.control_timestep
    rng = np.random.default_rng(seed)
    shards = []
    chunk = 0
    for split, n in (("train", n_train), ("val", n_val)):
        arrays = synth_arrays(n, path_length, rng, speed)
        for start in range(0, n, shard):
            part = empty_arrays(min(shard, n - start), path_length)
            for k in part:
                if k in arrays:
                    part[k][:] = arrays[k][start : start + shard]
            part["house"][:] = 0 if split == "train" else 1
            shards.append(write_shard(root, split, 0, chunk, part))
            chunk += 1
    houses = [{"name": "train_000", "split": "train", "content_hash": "x"}]
    houses.append({"name": "val_000", "split": "val", "content_hash": "y"})
    manifest = {"config": {"mode": "synthetic", "seed": seed, "task": cfg.to_dict()}, "versions": {}}
    write_manifest(root, {**manifest, "houses": houses, "shards": shards})
    return root


def _side(y: float) -> str:
    return "left" if y > 0 else "right"


def utterance(row: dict, style: str, rng: np.random.Generator) -> str:
    """A crude verbaliser: enough words for a sentence encoder to carry distance and direction."""
    x, y = float(row["target"][0]), float(row["target"][1])
    d = math.hypot(x, y)
    front = "in front of me" if x > 0 else "behind me"
    if style == "precise":
        return f"I saw them about {d:.0f} m {front} and to my {_side(y)}."
    if not row["x_h"] and rng.random() < 0.5:
        return "no"
    near = "close" if d < 2.5 else "a bit away"
    return f"yeah {near}, {front}, sort of {_side(y)}"


def write_language(root: Path, style: str, n: int = 300, seed: int = 0) -> Path:
    """<root>/language/<style>.jsonl rows (contract fields) over the first rows of both splits."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    rows = []
    for split in ("train", "val"):
        sh = [s for s in json.loads((root / "manifest.json").read_text())["shards"] if s["split"] == split][0]
        folder = root / "shards" / sh["name"]
        target = np.load(folder / "target.npy")
        x_h = np.load(folder / "x_h.npy")
        for i in range(min(n if split == "train" else n // 3, len(target))):
            row = {"target": target[i].tolist(), "x_h": int(x_h[i])}
            rows.append(
                {
                    "index": i,
                    "split": split,
                    "house": f"{split}_000",
                    "verbaliser": style,
                    "seed": seed,
                    "utterance": utterance(row, style, rng),
                    **row,
                }
            )
    # As `commnav collect --verbalise` does: train rows in <style>.jsonl, validation in <style>.val.jsonl.
    path = root / "language" / f"{style}.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows if r["split"] == "train"))
    val = "".join(json.dumps(r) + "\n" for r in rows if r["split"] == "val")
    path.with_name(f"{style}.val.jsonl").write_text(val)
    return path
