"""``verbalise_split``: the language subset of a structured dataset, as JSONL (docs/LANGUAGE.md).

One row per chosen instance, in index order:
``{"index", "split", "house", "verbaliser", "seed", "utterance", "x_h", "target"}``. The ``n`` rows
are a seeded sample of the split (``default_rng(seed).choice``, sorted); row ``i``'s phrasing comes
from ``default_rng([seed, i])``, so it does not depend on which other rows were written or resumed.

Atomic and resumable: rows are appended (flushed per row) to ``<out>.partial`` and the file is renamed
to ``<out>`` only when complete. Rerunning after a kill keeps the partial file's rows (a torn last line
is dropped) and continues with the first index not yet written; nothing is duplicated or lost.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["S_FIELDS", "verbalise_split"]

S_FIELDS = ("x_h", "x_t", "x_l", "x_d", "x_p")
_ROW_FIELDS = (*S_FIELDS, "target", "house")
# Rows verbalised per batch handed to a threaded (LLM) verbaliser; each batch is written in order.
_BATCH = 64


class _Fields:
    """A CommDataset split, read so that only the sampled rows are kept: shard by shard (memory-mapped)
    where the reader has ``iter_shards``, else one field at a time (``load`` copies a whole split into
    memory, and a 2.4 M-instance split's x_p alone is 2.9 GB; the sample needs a few thousand rows)."""

    def __init__(self, dataset, split: str):
        self.dataset, self.split = dataset, split

    def __contains__(self, key) -> bool:
        return key in _ROW_FIELDS

    def __len__(self) -> int:
        if hasattr(self.dataset, "count"):
            return int(self.dataset.count(self.split))
        return len(self.dataset.load(self.split, fields=["x_h"])["x_h"])

    def take(self, chosen: np.ndarray) -> dict:
        if not hasattr(self.dataset, "iter_shards"):
            return {k: self.dataset.load(self.split, fields=[k])[k][chosen] for k in _ROW_FIELDS}
        parts: dict[str, list] = {k: [] for k in _ROW_FIELDS}
        at = 0
        for _, arrays in self.dataset.iter_shards(self.split, list(_ROW_FIELDS)):
            count = len(arrays["x_h"])
            local = chosen[(chosen >= at) & (chosen < at + count)] - at
            for k in _ROW_FIELDS:
                parts[k].append(np.asarray(arrays[k][local]))
            at += count
        return {k: np.concatenate(v) for k, v in parts.items()}


def _arrays_and_manifest(dataset, split: str) -> tuple:
    if hasattr(dataset, "load"):  # tasks.comm_data.CommDataset
        return _Fields(dataset, split), dict(getattr(dataset, "manifest", {}) or {})
    if isinstance(dataset, Mapping):  # {"manifest": {...} (optional), "train": {field: array}, ...}
        if split not in dataset:
            known = sorted(k for k in dataset if k != "manifest")
            raise ValueError(f"dataset has no split {split!r}: choose one of {known}")
        return dataset[split], dict(dataset.get("manifest", {}) or {})
    raise ValueError(f"cannot read instances from a {type(dataset).__name__}: pass a CommDataset or a dict")


def _find(config, key: str):
    """First value of ``key`` anywhere in a nested manifest config (its layout is commdata's)."""
    if isinstance(config, Mapping):
        if key in config:
            return config[key]
        for v in config.values():
            found = _find(v, key)
            if found is not None:
                return found
    return None


def _read_partial(path: Path, split: str, name: str, seed: int) -> list[int]:
    """Indices already in a partial file; drops a torn last line (a kill mid-write)."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    good = raw[: raw.rfind(b"\n") + 1]  # everything up to the last complete line
    done = []
    for lineno, line in enumerate(good.splitlines(), 1):
        try:
            row = json.loads(line)
        except ValueError:
            raise ValueError(f"{path} line {lineno} is not JSON: delete the file to start over") from None
        if (row.get("split"), row.get("verbaliser"), row.get("seed")) != (split, name, seed):
            raise ValueError(
                f"{path} was started with split={row.get('split')!r}, verbaliser={row.get('verbaliser')!r}, "
                f"seed={row.get('seed')!r}: rerun with those or delete the file"
            )
        done.append(int(row["index"]))
    if len(good) != len(raw):
        with open(path, "r+b") as fh:
            fh.truncate(len(good))
    return done


def verbalise_split(dataset, split: str, verbaliser, n: int, seed: int, out_path) -> dict:
    """Write ``n`` verbalised instances of ``split`` to ``out_path`` (JSONL). Returns a summary
    ``{"path", "rows", "written", "resumed"}``. ``n`` larger than the split takes every instance."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a whole number >= 1 (got {n!r})")
    arrays, manifest = _arrays_and_manifest(dataset, split)
    missing = [k for k in _ROW_FIELDS if k not in arrays]
    if missing:
        raise ValueError(
            f"split {split!r} lacks field(s) {missing}: the contract's layout has {list(_ROW_FIELDS)}"
        )
    name = getattr(verbaliser, "name", type(verbaliser).__name__)
    dt = _find(manifest.get("config"), "control_timestep")
    cfg = getattr(verbaliser, "cfg", None)
    if dt is not None and cfg is not None and abs(float(dt) - cfg.control_timestep) > 1e-12:
        raise ValueError(
            f"dataset steps are {dt} s but the verbaliser counts {cfg.control_timestep} s: build it with "
            "make_verbaliser(name, cfg=<the dataset's TaskConfig>)"
        )
    houses = [h["name"] if isinstance(h, Mapping) else str(h) for h in manifest.get("houses", [])]
    total = len(arrays) if isinstance(arrays, _Fields) else len(arrays["x_h"])
    if total == 0:
        raise ValueError(f"split {split!r} has no instances: collect some first (`commnav collect`)")
    chosen = np.sort(np.random.default_rng(seed).choice(total, size=min(int(n), total), replace=False))
    # Only the sampled rows, one field at a time; row i of the file is still index chosen[i].
    arrays = (
        arrays.take(chosen) if isinstance(arrays, _Fields) else {k: arrays[k][chosen] for k in _ROW_FIELDS}
    )
    pos = {int(i): r for r, i in enumerate(chosen)}

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if out_path.exists():
        rows = [json.loads(line) for line in out_path.read_text(encoding="utf-8").splitlines() if line]
        same = [int(r["index"]) for r in rows] == chosen.tolist() and all(
            (r["split"], r["verbaliser"], r["seed"]) == (split, name, seed) for r in rows
        )
        if not same:
            raise ValueError(
                f"{out_path} already holds a different language subset: delete it or choose another path"
            )
        return {"path": str(out_path), "rows": len(rows), "written": 0, "resumed": len(rows)}
    partial = out_path.with_name(out_path.name + ".partial")
    done = _read_partial(partial, split, name, seed)
    if done != chosen[: len(done)].tolist():
        raise ValueError(
            f"{partial} holds rows of another sample (n or dataset changed): delete it to start over"
        )
    todo = chosen[len(done) :].tolist()

    def row(i: int) -> str:
        r = pos[i]
        fields = {k: arrays[k][r] for k in S_FIELDS}
        text = verbaliser(fields, np.random.default_rng([seed, i]))
        h = int(arrays["house"][r])
        return json.dumps(
            {
                "index": i,
                "split": split,
                "house": houses[h] if h < len(houses) else str(h),
                "verbaliser": name,
                "seed": seed,
                "utterance": text,
                "x_h": int(round(float(arrays["x_h"][r]))),
                "target": [float(v) for v in arrays["target"][r]],
            }
        )

    workers = int(getattr(verbaliser, "workers", 1))
    with open(partial, "a", encoding="utf-8") as fh, ThreadPoolExecutor(max_workers=workers) as pool:
        for start in range(0, len(todo), _BATCH):
            batch = todo[start : start + _BATCH]
            lines = pool.map(row, batch) if workers > 1 else map(row, batch)
            for line in lines:  # in index order: a kill leaves a prefix of the sample
                fh.write(line + "\n")
                fh.flush()
        os.fsync(fh.fileno())
    os.replace(partial, out_path)
    return {"path": str(out_path), "rows": len(chosen), "written": len(todo), "resumed": len(done)}
