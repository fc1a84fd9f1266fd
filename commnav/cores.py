"""What `--workers N` means, the same in every command: N worker processes, and 0 = one per CPU core
this process may run on (its affinity mask, so a container or `taskset` limit is respected)."""

from __future__ import annotations

import os

#: The `--workers` value that means "one per usable core".
ALL_CORES = 0


def usable_cores() -> int:
    """CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def resolve_workers(workers: int) -> int:
    """`--workers` -> a process count >= 1: N as given, 0 (ALL_CORES) = `usable_cores()`."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"--workers must be an integer >= 0 (got {workers!r}): 0 means one per CPU core")
    return workers or usable_cores()
