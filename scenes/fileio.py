"""File writing shared by every package: one home for atomic writes (temp file + rename)."""

from __future__ import annotations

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
