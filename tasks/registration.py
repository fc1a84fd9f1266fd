"""`register_env`, ManiSkill style: one decorator registers a task class with gymnasium."""

from __future__ import annotations

import json

import gymnasium as gym

#: uid -> (entry point, max_episode_steps, default kwargs) of every env registered by CommNav.
REGISTERED_ENVS: dict[str, dict] = {}


def register_env(
    uid: str,
    max_episode_steps: int | None = None,
    override: bool = False,
    additional_wrappers: tuple = (),
    **kwargs,
):
    """Register the decorated class (or an "module:Class" entry point) under `uid` with gymnasium."""
    json.dumps(kwargs)  # ManiSkill rule: default kwargs must be JSON-serialisable (they go into results)

    def decorator(entry):
        if uid in REGISTERED_ENVS and not override:
            raise ValueError(f"env {uid!r} is already registered: pass override=True to replace it")
        gym.register(
            uid,
            entry_point=entry,
            max_episode_steps=max_episode_steps,
            kwargs=kwargs,
            disable_env_checker=True,
            additional_wrappers=additional_wrappers,
        )
        REGISTERED_ENVS[uid] = {
            "entry_point": entry,
            "max_episode_steps": max_episode_steps,
            "kwargs": kwargs,
        }
        return entry

    return decorator
