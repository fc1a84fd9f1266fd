"""The divergence guard of every training loop (DAgger, PPO, COMM pretraining): one error, one check.

A run diverges when a loss, a gradient norm, a weight or an optimiser moment stops being finite (a too
high learning rate, a poisoned batch). The loops check the loss and the gradient norm before each
optimiser step (so the bad step is never applied) and the weights and optimiser state after each
update, before its checkpoint is written, so ``last.pt`` is always the last good state. The flag is
agreed across ranks (``Dist.any``: an all-reduce), so every rank stops at the same step with the same
one-line message instead of one rank stopping and the others waiting in the next collective.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import torch

__all__ = [
    "DivergenceGuard",
    "TrainingDiverged",
    "nonfinite",
    "nonfinite_grads",
    "nonfinite_state",
    "try_step",
]


class TrainingDiverged(RuntimeError):
    """A non-finite loss, gradient, weight or optimiser state: training stopped (one line, with the fix);
    the last good checkpoint is kept."""


def _finite(value) -> bool:
    if isinstance(value, torch.Tensor):
        return bool(torch.isfinite(value.detach()).all())
    return math.isfinite(float(value))


def _show(value) -> str:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return str(float(value.detach()))
    if isinstance(value, torch.Tensor):
        return "non-finite"
    return str(float(value))


def nonfinite(values: Mapping) -> str | None:
    """``"loss nan, gradient norm inf"`` for the entries that are not finite, else None."""
    bad = [f"{k} is {_show(v)}" for k, v in values.items() if not _finite(v)]
    return ", ".join(bad) or None


def nonfinite_state(model: torch.nn.Module, optimizers=()) -> str | None:
    """The first weight / buffer / optimiser moment that is not finite, by name, else None."""
    for name, t in [*model.named_parameters(), *model.named_buffers()]:
        if t.is_floating_point() and not torch.isfinite(t.detach()).all():
            return f"weight {name} is non-finite"
    for opt in optimizers:
        for p_state in opt.state.values():
            for key, t in p_state.items():
                if isinstance(t, torch.Tensor) and t.is_floating_point() and not torch.isfinite(t).all():
                    return f"optimizer state {key} is non-finite"
    return None


def nonfinite_grads(model: torch.nn.Module) -> str | None:
    """The first parameter whose gradient is not finite, by name, else None."""
    for name, p in model.named_parameters():
        if p.grad is not None and not torch.isfinite(p.grad).all():
            return f"gradient of {name} is non-finite"
    return None


def try_step(optimizer: torch.optim.Optimizer) -> str | None:
    """``optimizer.step()``; a step too large for float32 (Adam's first step is lr / (1 - beta1), so
    lr 1e38 overflows inside torch) is returned as a description instead of raised."""
    try:
        optimizer.step()
    except RuntimeError as exc:
        if "overflow" not in str(exc):
            raise
        lr = optimizer.param_groups[0].get("lr")
        return f"optimizer step overflows float32 (learning rate {lr:g})"
    return None


class DivergenceGuard:
    """Raises :class:`TrainingDiverged` on every rank when any rank saw a non-finite value.

    ``stage``: the loop's name in the message ("DAgger", "PPO"); ``last``: its last checkpoint (named in
    the message when it exists); ``fix``: what to change (the loop's own flags)."""

    def __init__(self, dist, stage: str, last: Path | str, fix: str):
        self.dist, self.stage, self.last, self.fix = dist, stage, Path(last), fix

    def check(self, values: Mapping, where: str) -> None:
        """Before an optimiser step: the losses and the gradient norm (tensors or floats)."""
        self.agree(nonfinite(values), where)

    def step(self, optimizer: torch.optim.Optimizer, where: str) -> None:
        """``optimizer.step()``, with an overflow inside it stopping every rank (one line)."""
        self.agree(try_step(optimizer), where)

    def check_state(self, model: torch.nn.Module, optimizers, where: str) -> None:
        """After an update, before its checkpoint: every weight and optimiser moment."""
        self.agree(nonfinite_state(model, optimizers), where)

    def agree(self, bad: str | None, where: str) -> None:
        """Raise on every rank when ``bad`` (a description of what is not finite) is set on any."""
        if not self.dist.any(bad is not None):
            return
        what = bad or "a non-finite value on another rank"
        keep = (
            f"{self.last} (the last good checkpoint) is kept"
            if self.last.is_file()
            else "no checkpoint was written yet"
        )
        raise TrainingDiverged(
            f"{self.stage} {what} {where}: training stopped before saving it; {keep}: {self.fix}"
        )
