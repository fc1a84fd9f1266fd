"""Policies: scripted baselines by name, learned ones from checkpoints, behind one loader.

`load_policy(spec, checkpoint=None, cfg=None)` is the one way in (evaluation, recordings, collection):
- a scripted name (`SCRIPTED`): built with the task config `cfg`;
- a learned policy name with `checkpoint=PATH` (the checkpoint must hold that policy);
- a path ending in `.pt`: the checkpoint says which policy it holds.
A checkpoint is read once here (policies.checkpoint.load_checkpoint: a missing, truncated or foreign file
is a one-line error naming the fix), then handed to the loader registered for its `kind`
(`POLICY_LOADERS`; "policy", what `commnav train` writes, loads with
`policies.learned.LearnedPolicy.from_checkpoint`). The instance carries `provenance` (path, sha256, the
recipe and config recorded in the checkpoint) so results say which file made the numbers.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from commnav.fileio import file_sha256
from commnav.policies.base import MapView, Policy, RandomPolicy, StillPolicy

SCRIPTED = ("oracle", "explorer", "explorer-comm", "asker", "asker-masked", "random", "still")
#: Checkpoint kind -> "module:attribute" of the loader (called with the checkpoint path, returns a Policy).
#: Strings, so importing this module stays cheap (no torch) and spawned workers resolve them alike.
POLICY_LOADERS: dict[str, str] = {"policy": "commnav.policies.learned:LearnedPolicy.from_checkpoint"}
#: What a bad checkpoint's error message suggests.
CHECKPOINT_FIX = "train one with `commnav train` (or pass the path of a policy checkpoint .pt file)"


class PolicySpecError(ValueError):
    """A policy that cannot be built from what was given: the message names the problem and the fix."""


def make_policy(name: str, cfg=None, seed: int = 0) -> Policy:
    """A scripted policy by name (`load_policy` also takes learned ones)."""
    from commnav.policies import asker, scripted

    builders = {
        "oracle": lambda: scripted.OraclePolicy(cfg),
        "explorer": lambda: scripted.ExplorerPolicy(cfg),
        "explorer-comm": lambda: scripted.ExplorerCommPolicy(cfg),
        "asker": lambda: asker.AskerPolicy(cfg),
        "asker-masked": lambda: asker.AskerMaskedPolicy(cfg),
        "random": lambda: RandomPolicy(seed),
        "still": lambda: StillPolicy(),
    }
    if name not in builders:
        raise PolicySpecError(
            f"unknown policy {name!r}: choose one of {', '.join(SCRIPTED)}, a learned policy name with "
            "--checkpoint PATH, or a checkpoint path ending in .pt"
        )
    return builders[name]()


def is_checkpoint_path(spec: str) -> bool:
    return str(spec).endswith(".pt")


def load_policy(spec: str, checkpoint: str | Path | None = None, cfg=None) -> Policy:
    """A ready policy instance from a scripted name, a learned name + checkpoint, or a .pt path (module doc).

    `cfg`: the run's TaskConfig (scripted policies read e.g. the message layout from it; a learned
    policy's config comes from its checkpoint)."""
    spec = str(spec)
    if is_checkpoint_path(spec):
        if checkpoint is not None:
            raise PolicySpecError(
                f"--policy {spec} is a checkpoint and --checkpoint {checkpoint} another: give the file once"
            )
        return load_learned(spec)
    if spec in SCRIPTED:
        if checkpoint is not None:
            raise PolicySpecError(
                f"{spec!r} is a scripted policy and takes no checkpoint: drop --checkpoint {checkpoint}"
            )
        return make_policy(spec, cfg)
    if checkpoint is not None:
        return load_learned(checkpoint, expected=spec)
    if spec in learned_names():
        raise PolicySpecError(
            f"{spec!r} is a learned policy: pass its checkpoint (--checkpoint PATH) or --policy PATH.pt"
        )
    return make_policy(spec, cfg)  # the unknown-policy error


def learned_names() -> tuple[str, ...]:
    """The learned policy configs (policies.nets.POLICY_INPUTS), or () where policies.nets is absent."""
    try:
        from commnav.policies.nets import POLICY_INPUTS
    except ImportError:
        return ()
    return tuple(POLICY_INPUTS)


def load_learned(path: str | Path, expected: str | None = None) -> Policy:
    """A policy from a checkpoint file (module doc); `expected`: the policy name it must hold."""
    from commnav.policies.checkpoint import load_checkpoint, resolve_checkpoint_path

    path = resolve_checkpoint_path(path)  # policies/checkpoints/X.pt: the installed copy from any folder
    ckpt = load_checkpoint(path, fix=CHECKPOINT_FIX)
    kind = ckpt.get("kind")
    if kind not in POLICY_LOADERS:
        raise PolicySpecError(
            f"checkpoint {path} holds a {kind!r} model, not a policy (kinds: {', '.join(POLICY_LOADERS)}): "
            f"pass a policy checkpoint; {CHECKPOINT_FIX}"
        )
    config = ckpt.get("config") if isinstance(ckpt.get("config"), dict) else {}
    held = config.get("policy")
    if expected is not None and held is not None and held != expected:
        raise PolicySpecError(
            f"checkpoint {path} holds policy {held!r}, not {expected!r}: pass --policy {held} "
            f"(or --policy {path})"
        )
    loader = _resolve(POLICY_LOADERS[kind])
    policy = loader(path)
    if not isinstance(policy, Policy):
        raise TypeError(
            f"{POLICY_LOADERS[kind]} returned a {type(policy).__name__}, not a policies.base.Policy"
        )
    policy.provenance = {
        "path": str(path),
        "sha256": file_sha256(path),
        "kind": kind,
        "policy": held if held is not None else expected,
        "recipe": config.get("recipe"),
        # JSON-safe (results.json records it): anything exotic becomes its repr.
        "config": json.loads(json.dumps(config, default=repr)),
    }
    return policy


def _resolve(target: str):
    module, _, attr = target.partition(":")
    try:
        obj = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:  # the loader's own import failed: a bug or a broken install, not input
            raise
        raise PolicySpecError(
            f"cannot load learned policies: {module} is missing ({exc}); update CommNav to a version with "
            "policies/learned.py"
        ) from None
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


__all__ = [
    "POLICY_LOADERS",
    "SCRIPTED",
    "MapView",
    "Policy",
    "PolicySpecError",
    "load_learned",
    "load_policy",
    "make_policy",
]
