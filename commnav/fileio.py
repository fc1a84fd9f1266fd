"""File I/O shared by every package: one home for atomic writes (temp file + rename) and file digests."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write a file through a temp file + rename so a crash never leaves it half written.

    The temp file sits beside the target (same file system, so the rename is atomic) and is named
    after this process, so parallel workers writing different files never share one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():  # a failed write or rename leaves no stray temp file behind
            tmp.unlink()


def file_sha256(path: Path | str) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks (shards, manifests, checkpoints)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
