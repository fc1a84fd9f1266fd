"""The resumable on-disk state of a run: `run_config.json` (identity + hash) and `episodes.jsonl`.

Each finished episode is appended as one JSON line and flushed + fsynced, so a crash loses at most the
episode being written. On reopen, a truncated last line is dropped (with a warning) and rewritten away;
a damaged line anywhere else is an error, because silently skipping it would change the results.
A run on more episodes of the same set (`commnav eval --episodes 800` after 400) adopts the folder of
the shorter one: its rows are the first episodes' rows, reused, not rerun.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path

from commnav.fileio import atomic_write_bytes

from .results_io import EPISODES_CSV, RESULTS_JSON, SUMMARY_MD, jsonable
from .spec import EvalConfigError

RUN_CONFIG = "run_config.json"
EPISODES_JSONL = "episodes.jsonl"
#: Files a --force restart deletes (everything the runner and results writer produce).
RUN_OUTPUTS = (RUN_CONFIG, EPISODES_JSONL, RESULTS_JSON, EPISODES_CSV, SUMMARY_MD)
RUN_OUTPUT_DIRS = ("recordings",)


def row_key(row: dict) -> tuple[int, str]:
    return int(row["seed"]), str(row["episode_id"])


class EpisodeLog:
    """Owns `out_dir`: checks the run identity, loads finished rows, appends new ones durably."""

    def __init__(
        self,
        out_dir: Path,
        config_hash: str,
        identity: dict,
        force: bool = False,
        prefix_hash: Callable[[int], str | None] | None = None,
    ):
        """`prefix_hash(n)`: the config hash of this run cut to its first n episodes (None when it has
        no more than n): an out dir holding that run is extended, its rows reused (`extends`)."""
        self.out_dir = Path(out_dir)
        self.prefix_hash = prefix_hash
        self.path = self.out_dir / EPISODES_JSONL
        self.config_hash = config_hash
        self.identity = identity
        self.force = force
        self._fh = None
        self._parsed = None

    # --- opening ---------------------------------------------------------------------------------
    def check(self) -> None:
        """Refuse an out dir that holds a different run or a damaged log (unless force). Writes nothing."""
        cfg_path = self.out_dir / RUN_CONFIG
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise EvalConfigError(f"out dir {self.out_dir} is a file: give a directory path")
        self._parsed = None
        if self.force:
            return
        if not cfg_path.exists():
            if self.path.exists():
                raise EvalConfigError(
                    f"out dir {self.out_dir} has {EPISODES_JSONL} but no {RUN_CONFIG}: "
                    "use a new --out or --force"
                )
            return
        try:
            held_cfg = json.loads(cfg_path.read_text())
            held = held_cfg["config_hash"]
        except (OSError, ValueError, KeyError, TypeError):
            raise EvalConfigError(
                f"out dir {self.out_dir} has an unreadable {RUN_CONFIG}: use a new --out or --force"
            ) from None
        if held != self.config_hash and not self.extends(held_cfg):
            raise EvalConfigError(
                f"out dir {self.out_dir} holds a run with a different config: use a new --out or --force "
                "(only --episodes may grow: the same run on more episodes of its set)"
            )
        self._parsed = self._parse()

    def extends(self, held_cfg: dict) -> bool:
        """This run is the held one on more episodes: the held run is this one cut to its episode count
        (same set order, policy, seeds, task...), so its rows are this run's first ones."""
        n = (held_cfg.get("identity") or {}).get("num_episodes")
        if self.prefix_hash is None or not isinstance(n, int) or n < 1:
            return False
        return self.prefix_hash(n) == held_cfg["config_hash"]

    def open(self) -> dict[tuple[int, str], dict]:
        """Create/adopt the run dir and return the rows already finished, keyed by (seed, episode_id)."""
        self.check()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.force:
            for name in RUN_OUTPUTS:
                (self.out_dir / name).unlink(missing_ok=True)
            for name in RUN_OUTPUT_DIRS:
                shutil.rmtree(self.out_dir / name, ignore_errors=True)
        cfg = {"config_hash": self.config_hash, "identity": self.identity}
        atomic_write_bytes(
            self.out_dir / RUN_CONFIG, (json.dumps(cfg, indent=2, sort_keys=True) + "\n").encode()
        )
        rows, repaired = self._parsed or ({}, None)
        if repaired is not None:
            warnings.warn(
                f"{self.path}: dropped a truncated last line (a crash mid-write); that episode will be rerun",
                stacklevel=2,
            )
            atomic_write_bytes(self.path, repaired)
        self._fh = self.path.open("a", encoding="utf-8")
        return rows

    def _parse(self) -> tuple[dict[tuple[int, str], dict], bytes | None]:
        """(rows by key, the file's bytes without a truncated last line, or None when it ends cleanly)."""
        if not self.path.exists():
            return {}, None
        lines = self.path.read_bytes().split(b"\n")
        # A file written by us ends with "\n"; a non-empty last piece is a line cut off mid-write.
        tail = lines.pop()
        rows: dict[tuple[int, str], dict] = {}
        for i, line in enumerate(lines):
            try:
                row = json.loads(line)
                key = row_key(row)
            except (ValueError, KeyError, TypeError):
                raise EvalConfigError(
                    f"{self.path} line {i + 1} is damaged: fix or delete the line, or rerun with --force"
                ) from None
            rows.setdefault(key, row)
        repaired = b"".join(line + b"\n" for line in lines) if tail else None
        return rows, repaired

    # --- appending -------------------------------------------------------------------------------
    def append(self, row: dict) -> None:
        self._fh.write(json.dumps(jsonable(row), sort_keys=True, allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
