"""The loop skeleton DAgger (policies/dagger.py) and PPO (policies/ppo.py) share.

One iteration, top to bottom::

    sync point?  -> stage.sync_point(i): re-seed and reset every env (and RNG) from (seed, rank, i)
    rollout      -> stage.rollout(i): T steps of every env; says whether the policy's outputs were finite
    update       -> stage.update(i, rollout): optimiser steps, each behind guard.check(loss, grad norm)
    state check  -> guard.check_state(weights, optimiser moments), agreed across ranks
    log          -> stage.log_row(...) + the shared keys (phase, update, steps, steps_per_s)
    checkpoint   -> stage.save(i) every save_every iterations and at the end: the next sync point

A stage implements those five methods; the skeleton owns the order, the divergence guard
(policies/divergence.py) and the one throughput key, ``steps_per_s``, so the two loops cannot drift.
Sync points are where a killed run resumes bit for bit (docs/TRAINING_SETTINGS.md, "Resume").
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import torch

from commnav.policies.divergence import DivergenceGuard
from commnav.policies.train_log import THROUGHPUT_KEY

__all__ = ["LoopStage", "THROUGHPUT_KEY", "run_loop"]


class LoopStage(Protocol):
    phase: str
    model: torch.nn.Module
    optimizers: tuple
    steps_per_iteration: int
    last: Path

    def sync_point(self, index: int) -> None: ...
    def rollout(self, index: int): ...
    def rollout_bad(self, rollout) -> str | None: ...
    def update(self, index: int, rollout, guard: DivergenceGuard) -> dict: ...
    def log_row(self, done: int, rollout, stats: dict) -> dict: ...
    def save(self, done: int, final: bool) -> Path: ...


@contextlib.contextmanager
def unchecked_distributions():
    """torch.distributions' argument checks off: a NaN action mean then reaches the divergence guard
    (one line) instead of raising a ValueError from deep inside the policy's forward pass."""
    old = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        torch.distributions.Distribution.set_default_validate_args(old)


def run_loop(
    stage: LoopStage,
    *,
    start: int,
    total: int,
    save_every: int,
    guard: DivergenceGuard,
    log=None,
    where: Callable[[int], str],
    after: Callable[[int], bool | None] | None = None,
) -> Path:
    """Iterations ``start .. total-1`` of ``stage``; returns its last checkpoint. ``where(i)`` names
    iteration i in a divergence message; ``after(done)`` (tests) may return True to stop there."""
    with unchecked_distributions():
        first = True
        index = start
        while index < total:
            if first or index % save_every == 0:  # also the first iteration of a resumed run
                first = False
                stage.sync_point(index)
            t0 = time.perf_counter()
            rollout = stage.rollout(index)
            guard.agree(stage.rollout_bad(rollout), where(index))
            stats = stage.update(index, rollout, guard)
            guard.check_state(stage.model, stage.optimizers, where(index))
            index += 1
            row = {
                "phase": stage.phase,
                "update": index,
                "steps": index * stage.steps_per_iteration,
                THROUGHPUT_KEY: stage.steps_per_iteration / max(time.perf_counter() - t0, 1e-9),
                **stage.log_row(index, rollout, stats),
            }
            if log is not None:
                log.log_update(row)
            if index % save_every == 0 or index == total:
                stage.save(index, final=index == total)
            if after is not None and after(index):
                break
    return stage.last
