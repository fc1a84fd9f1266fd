"""Baseline policies. `make_policy(name)` builds one by name; learned policies load checkpoints."""

from __future__ import annotations

from policies.base import MapView, Policy, RandomPolicy, StillPolicy

SCRIPTED = ("oracle", "explorer", "explorer-comm", "random", "still")


def make_policy(name: str, cfg=None, seed: int = 0) -> Policy:
    """A scripted policy by name (learned checkpoints come with the training issues)."""
    from policies import scripted

    builders = {
        "oracle": lambda: scripted.OraclePolicy(),
        "explorer": lambda: scripted.ExplorerPolicy(cfg),
        "explorer-comm": lambda: scripted.ExplorerCommPolicy(cfg),
        "random": lambda: RandomPolicy(seed),
        "still": lambda: StillPolicy(),
    }
    if name not in builders:
        raise ValueError(f"unknown policy {name!r}: choose one of {', '.join(SCRIPTED)} or a checkpoint path")
    return builders[name]()


__all__ = ["SCRIPTED", "MapView", "Policy", "make_policy"]
