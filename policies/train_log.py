"""Training logs: one JSONL line per update, TensorBoard scalars, a progress bar.

``TrainLog(run_dir, is_main)``:
- ``log_update(row)`` appends ``row`` (plus wall ``time`` and ``run_steps``) as one line of
  ``run_dir/train_log.jsonl`` and writes its numeric values as TensorBoard scalars under ``run_dir/tb/``
  at x = ``run_steps``: the row's ``steps`` (env steps of its phase, over all ranks) plus the steps of
  the phases logged before it (a DAgger warm start, then PPO, on one axis). Keys with a slash group in
  TensorBoard (``loss/policy``).
- ``progress(total_steps)`` is a context: a rich bar with steps/s and the running S / ES, advanced by
  every ``log_update`` (``run_steps``, ``S``, ``ES``). Where stderr is not a terminal (nohup, a pipe) it
  prints one plain line every ``print_every_s`` seconds instead.
- On another rank than 0 (``is_main=False``) every method does nothing: rank 0 logs for all.

Resuming (``TrainLog(..., resume=True)`` keeps the old lines; the trainer then calls
``rewind(update, steps)`` once it has read the checkpoint): the lines after that checkpoint (written by
the killed run after its last save) are dropped, and TensorBoard purges its events past the
checkpoint's step, so the log of a resumed run reads as one uninterrupted run.
``commnav plot-training RUN`` draws the JSONL. Throughput is ``steps_per_s`` in every phase (older DAgger
logs wrote ``sps``: :func:`read_train_log` reads it under the one key).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from pathlib import Path

from commnav.fileio import atomic_write_bytes

__all__ = ["LOG_FILE", "TB_DIR", "THROUGHPUT_KEY", "TrainLog", "read_train_log"]

LOG_FILE = "train_log.jsonl"
TB_DIR = "tb"
#: Env steps per second of an update, in every phase (policies/train_loop.py writes it); DAgger logs
#: written before there was one key said "sps": read as this.
THROUGHPUT_KEY = "steps_per_s"
LEGACY_THROUGHPUT_KEY = "sps"


def read_train_log(run_dir: Path | str) -> list[dict]:
    """The rows of ``run_dir/train_log.jsonl`` (a line cut short by a kill is skipped)."""
    path = Path(run_dir) / LOG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: is {run_dir} a training run folder (commnav train)?")
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # only the last line can be partial (a kill mid-write)
        if LEGACY_THROUGHPUT_KEY in row and THROUGHPUT_KEY not in row:  # DAgger logs before one key
            row[THROUGHPUT_KEY] = row.pop(LEGACY_THROUGHPUT_KEY)
        rows.append(row)
    return rows


def _clean(value):
    """JSON has no NaN/inf: write them as null (the plot skips them)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class TrainLog:
    def __init__(
        self,
        run_dir: Path | str,
        is_main: bool = True,
        *,
        tensorboard: bool = True,
        resume: bool = False,
        print_every_s: float = 30.0,
        stream=None,
    ):
        self.run_dir = Path(run_dir)
        self.is_main = is_main
        self.print_every_s = print_every_s
        self._stream = stream if stream is not None else sys.stderr
        self._want_tb = tensorboard
        self._purge_step = None
        self._tb = None
        self._bar = None  # (rich Progress, task id) inside progress() on a terminal
        self._plain = None  # (total, last print time) inside progress() off a terminal
        self._rate0 = None  # (run_steps, time) of the first row inside progress(): the steps/s baseline
        self._file = None
        # Phases (DAgger then PPO) count their own steps from 0; `run_steps` adds the steps of the
        # phases logged before, so TensorBoard, the bar and the plot have one x axis.
        self._offsets: dict = {}
        self._run_steps = 0
        if not is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / LOG_FILE
        if not resume and path.is_file():
            path.unlink()  # a fresh run in a reused folder (the caller checked --force)
        if path.is_file():
            self._replay(read_train_log(self.run_dir))
        self._file = path.open("a")

    def _replay(self, rows: list[dict]) -> None:
        self._offsets, self._run_steps = {}, 0
        for r in rows:
            self._place(r)

    def _place(self, row: dict) -> int:
        """The row's position on the run's x axis (env steps since the run's first phase began)."""
        phase = row.get("phase")
        if phase not in self._offsets:
            self._offsets[phase] = self._run_steps
        self._run_steps = self._offsets[phase] + int(row.get("steps", 0))
        return self._run_steps

    def rewind(self, update: int, steps: int, phase: str | None = None) -> None:
        """Resuming from the checkpoint taken after ``update`` updates (``steps`` env steps): drop the
        rows logged after it (of ``phase`` only, when given: another phase's rows stay), and purge
        TensorBoard's events past it, so the resumed run's log reads as one run."""
        if not self.is_main:
            return
        self._file.close()
        path = self.run_dir / LOG_FILE

        def keep(r: dict) -> bool:
            if phase is not None and r.get("phase") != phase:
                return True
            return r.get("update", -1) <= update

        kept = [r for r in read_train_log(self.run_dir) if keep(r)]
        atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self._file = path.open("a")
        self._replay(kept)
        if phase is not None and phase not in self._offsets:
            self._offsets[phase] = self._run_steps
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        self._purge_step = self._run_steps + 1 if kept else int(steps) + 1

    def _writer(self):
        if self._tb is None and self._want_tb:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / TB_DIR), purge_step=self._purge_step)
        return self._tb

    # --- per update ---------------------------------------------------------------------------------
    def log_update(self, row: dict) -> None:
        if not self.is_main:
            return
        row = {**row, "time": time.time()}
        row["run_steps"] = self._place(row)
        self._file.write(json.dumps({k: _clean(v) for k, v in row.items()}) + "\n")
        self._file.flush()
        if self._writer() is not None:
            for k, v in row.items():
                if (
                    k in ("time", "steps", "run_steps")
                    or isinstance(v, bool)
                    or not isinstance(v, int | float)
                ):
                    continue
                if math.isfinite(v):
                    self._tb.add_scalar(k, v, row["run_steps"])
        self._advance(row)

    def _rate(self, row: dict) -> float:
        now = time.monotonic()
        if self._rate0 is None:
            self._rate0 = (row["run_steps"], now)
            return float(row.get(THROUGHPUT_KEY) or 0.0)
        steps0, t0 = self._rate0
        return (row["run_steps"] - steps0) / max(now - t0, 1e-9)

    def _advance(self, row: dict) -> None:
        if self._bar is None and self._plain is None:
            return
        fields = {k: row.get(k) for k in ("S", "ES")}
        text = "  ".join(
            f"{k} {v:.2f}" if isinstance(v, int | float) else f"{k} -" for k, v in fields.items()
        )
        rate = self._rate(row)
        if self._bar is not None:
            bar, task = self._bar
            bar.update(task, completed=row["run_steps"], info=f"{rate:,.0f} steps/s  {text}")
        else:
            total, last = self._plain
            now = time.monotonic()
            if now - last >= self.print_every_s:
                phase = f"{row['phase']} " if row.get("phase") else ""
                print(
                    f"{phase}update {row.get('update', '?')}: {row['run_steps']:,}/{total:,} steps, "
                    f"{rate:,.0f} steps/s, {text}",
                    file=self._stream,
                    flush=True,
                )
                self._plain = (total, now)

    @property
    def in_progress(self) -> bool:
        """Inside a ``progress()`` context already (a caller that runs phases opened one for all)."""
        return self._bar is not None or self._plain is not None

    @contextlib.contextmanager
    def progress(self, total_steps: int):
        """A bar to ``total_steps`` env steps over all phases (plain lines off a terminal), advanced by
        every ``log_update``, showing steps/s since it started and the running S / ES."""
        if not self.is_main:
            yield self
            return
        self._rate0 = None
        if not getattr(self._stream, "isatty", lambda: False)():
            self._plain = (total_steps, time.monotonic() - self.print_every_s)  # the first row prints
            try:
                yield self
            finally:
                self._plain = None
            return
        from rich.console import Console

        from commnav.progress import progress_bar

        bar = progress_bar("train", "info", console=Console(file=self._stream))
        task = bar.add_task("train", total=total_steps, completed=self._run_steps, info="S -  ES -")
        with bar:
            self._bar = (bar, task)
            try:
                yield self
            finally:
                self._bar = None

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
