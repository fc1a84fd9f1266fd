"""Checkpoints of learned modules: one atomic file holding everything needed to use or resume a model.

A checkpoint is a ``torch.save`` dict:
``{"format", "kind", "config", "versions", "data": {"manifest_sha256", ...}, "normalisation",
"model" (state_dict), "optimizer", "rng", "train" (epoch, best score, history ...)}``.
``optimizer``/``rng``/``train`` are only in resumable checkpoints (``last.pt``); a shipped
checkpoint keeps the weights and what is needed to use them (a few hundred kB).

Writes go through a temp file + rename (``commnav.fileio.atomic_write_bytes``), so a kill mid-save leaves
the previous checkpoint intact. Loads use ``weights_only=True`` (no pickled code runs) and turn a
missing, truncated or foreign file into a one-line :class:`CheckpointError` naming the fix.
"""

from __future__ import annotations

import importlib.metadata
import io
import platform
import random
from pathlib import Path

import numpy as np
import torch

from commnav.fileio import atomic_write_bytes

__all__ = [
    "CHECKPOINT_FORMAT",
    "SHIPPED_DIR",
    "CheckpointError",
    "capture_rng",
    "load_checkpoint",
    "resolve_checkpoint_path",
    "restore_rng",
    "save_checkpoint",
    "versions",
]

CHECKPOINT_FORMAT = "commnav-checkpoint-v1"
#: The checkpoints CommNav ships (package data: installed beside this module, in the repository
#: policies/checkpoints/).
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, corrupt, another format or kind): one line with the fix."""


def versions() -> dict:
    """Library versions that can change a trained model's numbers (from package metadata)."""

    def v(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    return {
        "commnav": v("commnav"),
        "python": platform.python_version(),
        "torch": v("torch"),
        "numpy": v("numpy"),
    }


def capture_rng() -> dict:
    """Every random stream training draws from (torch CPU, numpy legacy, python), for an exact resume."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2])},
        "python": list(random.getstate()[1]),
    }


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    key = state["numpy"]["key"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", key, state["numpy"]["pos"], 0, 0.0))
    py = tuple(int(x) for x in state["python"])
    random.setstate((3, py, None))


def save_checkpoint(path: Path | str, payload: dict) -> Path:
    """Write ``payload`` (format and versions added) atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"format": CHECKPOINT_FORMAT, "versions": versions(), **payload}
    buf = io.BytesIO()
    torch.save(body, buf)
    atomic_write_bytes(path, buf.getvalue())
    return path


def resolve_checkpoint_path(path: Path | str) -> Path:
    """`path` itself when it exists; else, for a shipped checkpoint named the way the docs name it
    (``policies/checkpoints/ddppo.pt``), the installed copy: the documented commands then work from any
    folder, not only the repository root. Anything else is returned unchanged (the loader names it)."""
    path = Path(path)
    if path.exists() or path.parent.name != "checkpoints" or path.parent.parent.name not in ("", "policies"):
        return path
    shipped = SHIPPED_DIR / path.name
    return shipped if shipped.is_file() else path


def load_checkpoint(path: Path | str, kind: str | None = None, fix: str | None = None) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`.

    ``kind`` (e.g. "comm") is checked when given. ``fix`` is the advice appended to every error
    (default: retrain with ``commnav pretrain-comm``).
    """
    path = resolve_checkpoint_path(path)
    fix = fix or "train it again with `commnav pretrain-comm` (or restore the file)"
    if not path.is_file():
        what = "is a directory, not a checkpoint file" if path.is_dir() else "does not exist"
        raise CheckpointError(f"checkpoint {path} {what}: {fix}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, zip errors...
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(exc).__name__}): {fix}"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"checkpoint {path} has format {got!r}, expected {CHECKPOINT_FORMAT!r}: {fix}")
    if kind is not None and ckpt.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a {ckpt.get('kind')!r} model, not {kind!r}: {fix}")
    return ckpt
