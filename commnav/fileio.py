"""File I/O shared by every package: one home for atomic writes (temp file + rename), temp folders
that follow the umask, and file digests."""

from __future__ import annotations

import hashlib
import os
import secrets
from pathlib import Path


def atomic_write_bytes(path: Path | str, data: bytes, fsync: bool = False) -> None:
    """Write a file through a temp file + rename so a crash never leaves it half written.

    The temp file sits beside the target (same file system, so the rename is atomic) and is named
    after this process, so parallel workers writing different files never share one. It is made like
    any file (mode 0666 less the umask: tempfile.mkstemp's 0600 would stay on the target). `fsync`:
    the bytes are on disk before the rename (a manifest that must never name lost data)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with tmp.open("wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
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


def make_temp_dir(parent: Path | str, prefix: str) -> Path:
    """A new, uniquely named folder in `parent` (e.g. a shard being written, renamed into place when
    complete), made like any folder: mode 0777 less the umask (tempfile.mkdtemp's 0700 stays on the
    folder after the rename, so other users of a shared dataset could not read it)."""
    parent = Path(parent)
    while True:
        path = parent / f"{prefix}{secrets.token_hex(4)}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
