"""Checkpoints of learned modules: one atomic file holding everything needed to use or resume a model.

A checkpoint is a ``torch.save`` dict:
``{"format", "kind", "config", "versions", "data": {"manifest_sha256", ...}, "normalisation",
"model" (state_dict), "optimizer", "rng", "train" (epoch, best score, history ...)}``.
``optimizer``/``rng``/``train`` are only in resumable checkpoints (``last.pt``); a shipped
checkpoint keeps the weights and what is needed to use them (a few hundred kB).

Writes go through a temp file + rename (``commnav.fileio.atomic_write_bytes``), so a kill mid-save leaves
the previous checkpoint intact. Loads use ``weights_only=True`` (no pickled code runs) and turn a
missing, truncated or foreign file into a one-line :class:`CheckpointError` naming the fix.

Integrity (docs/DESIGN.md, "Checkpoint integrity"): every checkpoint written records ``content_sha256``,
a sha256 over its whole contents in a canonical order (each tensor's key path, dtype, shape and bytes;
every other value's type and repr), so an embedded COMM checkpoint, the optimizer state and the
training state are covered with the weights. A load recomputes it: a changed byte (one flipped bit
changes a weight and still unpickles) is a one-line error naming the file. Loaded weights must be
finite. A checkpoint written before digests is accepted with a one-line :class:`CheckpointWarning`;
:func:`add_digest` (``python -m commnav.policies.checkpoint FILE``) records one.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import io
import os
import platform
import random
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from commnav.fileio import atomic_write_bytes

__all__ = [
    "CHECKPOINT_FORMAT",
    "SHIPPED_DIR",
    "DIGEST_KEY",
    "CheckpointError",
    "CheckpointWarning",
    "add_digest",
    "capture_rng",
    "content_digest",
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
#: The checkpoint entry holding the digest of everything else in it (:func:`content_digest`).
DIGEST_KEY = "content_sha256"
#: Hashed first, so a change to the canonical encoding below can never match a digest of the old one.
_DIGEST_SCHEME = b"commnav-content-sha256-v1"
#: Entries whose floating tensors are data, not weights, and may hold +-inf by design (the DAgger replay
#: buffer keeps observations, whose spaces are unbounded); everything else must be finite.
_NOT_WEIGHTS = ("train", "rng")
#: Values hashed by type + repr (all that loads with weights_only besides tensors and containers).
_PLAIN = (str, bytes, bool, int, float, complex, torch.dtype, torch.device)
#: The files already warned about for lacking a digest, in the environment: processes spawned later (eval
#: and env workers load the same checkpoint) inherit it and do not repeat the warning.
_WARNED_ENV = "COMMNAV_WARNED_UNDIGESTED"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, corrupt, damaged, non-finite, another format or kind):
    one line with the fix."""


class CheckpointWarning(UserWarning):
    """A checkpoint written before digests: it loads, but a damaged byte in it cannot be detected."""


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


def content_digest(body: dict) -> str:
    """sha256 over every entry of a checkpoint but the digest itself, in a canonical order (module doc)."""
    h = hashlib.sha256(_DIGEST_SCHEME)
    _feed(h, "", {k: v for k, v in body.items() if k != DIGEST_KEY})
    return h.hexdigest()


def _feed(h, where: str, obj) -> None:
    """Hash `obj` at key path `where`: containers by their sorted keys / positions (each item under its own
    path, so a value cannot move unnoticed), tensors by dtype, shape and raw bytes, scalars by type + repr
    (a float's repr round-trips exactly)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{where}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):  # dict, OrderedDict (a state_dict): the same contents, the same digest
        h.update(f"D{where}|{len(obj)}|".encode())
        for key, value in sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, repr(kv[0]))):
            _feed(h, f"{where}/{type(key).__name__}:{key!r}", value)
    elif isinstance(obj, list | tuple):  # tuple includes torch.Size
        h.update(f"{'L' if isinstance(obj, list) else 'U'}{where}|{len(obj)}|".encode())
        for i, value in enumerate(obj):
            _feed(h, f"{where}[{i}]", value)
    elif obj is None or isinstance(obj, _PLAIN):
        h.update(f"S{where}|{type(obj).__name__}|{obj!r}|".encode())
    else:  # numpy values and objects would not load (weights_only), and a repr may hold an address
        raise TypeError(
            f"checkpoint entry {where or '/'} is a {type(obj).__name__}: store tensors or plain values"
        )


def save_checkpoint(path: Path | str, payload: dict) -> Path:
    """Write ``payload`` (format and versions added unless it has them, digest recomputed) atomically;
    returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"format": CHECKPOINT_FORMAT, "versions": versions(), **payload}
    body[DIGEST_KEY] = content_digest(body)  # replaces a digest `payload` came with (a re-saved checkpoint)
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
    check_integrity(path, ckpt, fix)
    return ckpt


def check_integrity(path: Path, ckpt: dict, fix: str) -> None:
    """The digest recorded at save matches the contents loaded, and the weights are finite (module doc)."""
    recorded = ckpt.get(DIGEST_KEY)
    if recorded is None:
        warned = os.environ.get(_WARNED_ENV, "").split(os.pathsep)
        if str(path.resolve()) not in warned:  # once per file (a policy load reads its file twice)
            os.environ[_WARNED_ENV] = os.pathsep.join([*filter(None, warned), str(path.resolve())])
            warnings.warn(
                f"checkpoint {path} has no digest (written before CommNav recorded them), so damage to it "
                f"cannot be detected: record one with `python -m commnav.policies.checkpoint {path}`",
                CheckpointWarning,
                stacklevel=3,
            )
    else:
        try:
            actual = content_digest(ckpt)
        except TypeError as exc:
            raise CheckpointError(f"checkpoint {path} is damaged ({exc}): {_restore(path, fix)}") from None
        if actual != recorded:
            raise CheckpointError(
                f"checkpoint {path} is damaged: its contents no longer match the sha256 recorded when it was "
                f"written (recorded {str(recorded)[:12]}, now {actual[:12]}): {_restore(path, fix)}"
            )
    bad = first_non_finite(ckpt)
    if bad is not None:
        name, count = bad
        raise CheckpointError(
            f"checkpoint {path} holds non-finite weights ({name}: {count} NaN/inf values; a diverged run "
            f"or a damaged file): use an earlier checkpoint, or {fix}"
        )


def _restore(path: Path, fix: str) -> str:
    """The fix for a damaged file: a good copy first (the callers' `fix` may already say so)."""
    if path.resolve().parent == SHIPPED_DIR:
        clone = f"git checkout policies/checkpoints/{path.name}"
        return f"restore the shipped file: reinstall commnav (in a clone of the repository: `{clone}`)"
    return f"restore it from a good copy, or {fix.removesuffix(' (or restore the file)')}"


def first_non_finite(obj, where: str = "") -> tuple[str, int] | None:
    """(key path, count) of the first floating tensor with a NaN or inf, in the checkpoint's own order;
    entries in `_NOT_WEIGHTS` are skipped."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() or obj.is_complex():
            count = int((~torch.isfinite(obj)).sum())
            if count:
                return where, count
        return None
    if isinstance(obj, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in obj.items() if k not in _NOT_WEIGHTS)
    elif isinstance(obj, list | tuple):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for name, value in items:
        found = first_non_finite(value, name)
        if found is not None:
            return found
    return None


def add_digest(path: Path | str) -> bool:
    """Record a digest in a checkpoint written before digests (contents otherwise unchanged, its weights
    checked finite first); True when one was added, False when it already had one (then verified)."""
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointWarning)
        ckpt = load_checkpoint(path, fix="write it again with the command that made it")
    if DIGEST_KEY in ckpt:
        return False
    save_checkpoint(path, ckpt)
    return True


def main(argv: list[str]) -> int:
    """``python -m commnav.policies.checkpoint FILE...``: :func:`add_digest` on each file."""
    if not argv:
        print("usage: python -m commnav.policies.checkpoint CHECKPOINT.pt ...", file=sys.stderr)
        return 2
    for name in argv:
        try:
            added = add_digest(name)
        except CheckpointError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{name}: {'digest recorded' if added else 'already has a digest, verified'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
