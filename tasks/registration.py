"""`register_env`, ManiSkill style: one decorator registers a task class with gymnasium.

`register_vector_env` registers a CommNav vector env (tasks.vector) as a gymnasium `vector_entry_point`,
so `gym.make_vec("CommNavVec-v0", num_envs=N)` builds it. It gets an id of its own: gymnasium (1.x)
refuses `vectorization_mode="vector_entry_point"` for a spec with `additional_wrappers`, and the
single-env ids need theirs (tasks.env.TaskHorizon makes `gym.make(..., max_episode_steps=N)` the task's
horizon), so one id cannot serve both.
"""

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


def register_vector_env(
    uid: str,
    env_uid: str,
    vector_entry_point: str = "commnav.tasks.vector:make_vec_entry",
    override: bool = False,
) -> None:
    """Register `uid` as the vector form of the registered single env `env_uid`:
    `gym.make_vec(uid, num_envs=N, mode=..., info_keys=..., **env_kwargs)` calls `vector_entry_point`."""
    if env_uid not in REGISTERED_ENVS:
        raise ValueError(
            f"env {env_uid!r} is not registered: register it (register_env) before its vector form"
        )
    if uid in REGISTERED_ENVS and not override:
        raise ValueError(f"env {uid!r} is already registered: pass override=True to replace it")
    kwargs = {"env_id": env_uid}
    gym.register(uid, vector_entry_point=vector_entry_point, kwargs=kwargs, disable_env_checker=True)
    REGISTERED_ENVS[uid] = {
        "vector_entry_point": vector_entry_point,
        "max_episode_steps": None,
        "kwargs": kwargs,
    }
