"""`commnav eval`: evaluate a policy on a fixed episode set with the real CommNav env.

Glue between the harness (`eval.runner`, which knows nothing about CommNav) and the env/policies:
picklable env and policy factories, the episode set and scene checks, and one `evaluate()` call the
CLI makes.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from eval.overrides import task_overrides
from eval.runner import run_evaluation
from eval.spec import EvalSpec
from policies import SCRIPTED, make_policy
from policies.base import MapView
from tasks.episodes import DEFAULT_EPISODE_COUNT, SAMPLING_FIELDS, resolve_episode_set, scene_hashes


def policy_class(name: str):
    """The class a policy name builds (its `requires` / `obs_mode` decide how the env is built)."""
    return type(make_policy(name))


def make_eval_env(config: dict, scenes_root: str, policy_name: str, with_images: bool = False):
    """Env factory for the harness: the env the policy needs (obs mode, privileged inputs).

    `with_images` adds the depth/detector images for recordings; the sensors only observe, so the
    episode (and its metrics) is the same either way."""
    from tasks.env import CommNavEnv

    cls = policy_class(policy_name)
    obs_mode = cls.obs_mode if not with_images or "depth" in cls.obs_mode else "depth+state"
    task = dict(config["task"])
    num_humans = task.pop("num_humans")
    return CommNavEnv(
        num_humans=num_humans,
        obs_mode=obs_mode,
        comm_mode=config["comm_mode"],
        mask=frozenset(config["mask"]),
        verbaliser=config.get("verbaliser") or None,
        privileged="target_pose" in cls.requires,
        scenes_root=scenes_root,
        split="all",
        task_overrides=task,
    )


class EvalPolicy:
    """Adapts a policy to the harness: per-episode reset with the seed and the privileged map view."""

    def __init__(self, policy, env):
        self.policy = policy
        self.env = env

    def reset(self, seed: int) -> None:
        world = self.env.unwrapped.world
        map_view = None
        if "map" in self.policy.requires:
            map_view = MapView(world.scene.navgrid, world.geodesic, np.array(world.episode.robot_start))
        if hasattr(self.policy, "seed"):
            self.policy.seed(seed)
        self.policy.reset(map_view)

    def act(self, obs, info):
        return self.policy.act(obs, info)


def make_eval_policy(name: str, env) -> EvalPolicy:
    return EvalPolicy(make_policy(name, env.unwrapped.cfg), env)


def evaluate(
    policy: str,
    out: Path,
    episodes: int = DEFAULT_EPISODE_COUNT,
    split: str | None = None,
    seeds: int = 1,
    num_humans: int | None = None,
    human_speed: float | None = None,
    comm_mode: str | None = None,
    mask: str = "",
    verbaliser: str | None = None,
    workers: int = 1,
    record: int = 0,
    scenes_root: Path | None = None,
    episode_set: Path | None = None,
    houses: list[str] | None = None,
    config_file: Path | None = None,
    set_items: list[str] | tuple[str, ...] = (),
    force: bool = False,
    progress: bool = True,
) -> dict:
    """`commnav eval`: run `policy` on the first `episodes` episodes of the set `resolve_episode_set`
    picks for `scenes_root` (the shipped benchmark set on the default houses; a set built beside your
    own houses otherwise) and write the results into `out`.

    Task constants: `config_file` (JSON/TOML) then `set_items` ("key=value"), see eval/overrides.py;
    `num_humans` / `human_speed` (the paper's study axes) may come from either or from their own
    arguments (defaults 2 and 1.0), but not from both with different values. Both sources and the
    resolved task config are recorded in results.json."""
    from scenes.catalog import default_scenes_root
    from tasks.comm import parse_mask

    if policy not in SCRIPTED:
        raise ValueError(f"unknown policy {policy!r}: choose one of {', '.join(SCRIPTED)}")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1 (got {episodes})")
    scenes_root = Path(scenes_root or default_scenes_root())
    mask_names = sorted(parse_mask(mask))
    task = task_overrides(config_file, set_items)
    baked = sorted(set(task) & set(SAMPLING_FIELDS))
    if baked:
        raise ValueError(
            f"{baked[0]} is fixed by each episode of a set (it decides the episodes' ignore_robot flags), "
            f"so --set/--config cannot change it here: build a set with `commnav episodes build --set "
            f"{baked[0]}=...` and pass it with --episode-set"
        )
    num_humans = _one_value("num_humans", num_humans, task, "--num-humans", 2)
    human_speed = _one_value("human_speed_scale", human_speed, task, "--human-speed", 1.0)
    eps, set_path = resolve_episode_set(
        scenes_root,
        split,
        num_humans,
        episode_set=episode_set,
        houses=houses,
        count=episodes,
        log=print if progress else None,
    )
    hashes = scene_hashes(scenes_root)
    comm = comm_mode or policy_class(policy).comm_mode
    spec = EvalSpec(
        policy=policy,
        episodes=eps["episodes"][:episodes],
        seeds=list(range(seeds)),
        num_humans=num_humans,
        human_speed_scale=human_speed,
        comm_mode=comm,
        mask=mask_names,
        verbaliser=verbaliser or "",
        workers=workers,
        record=record,
        task=task,
        task_sources={
            "config_file": str(config_file) if config_file is not None else None,
            "set": list(set_items),
        },
        episode_set=set_path.name,
        label=policy
        + (f" [{verbaliser}]" if verbaliser else "")
        + (f" -{','.join(mask_names)}" if mask_names else ""),
    )
    env_factory = functools.partial(
        make_eval_env, scenes_root=str(scenes_root), policy_name=policy, with_images=record > 0
    )
    return run_evaluation(
        spec,
        Path(out),
        env_factory=env_factory,
        policy_factory=make_eval_policy,
        progress=progress,
        available_scenes=lambda: sorted(hashes),
        force=force,
    )


def _one_value(key: str, given, task: dict, option: str, default):
    """A study axis set once: by its own option, or by --set/--config (then taken out of `task`, as
    EvalSpec holds it in its own slot)."""
    from_task = task.pop(key, None)
    if given is not None and from_task is not None and given != from_task:
        raise ValueError(
            f"{option} {given} and {key}={from_task} (from --set/--config) disagree: set {key} once"
        )
    return given if given is not None else from_task if from_task is not None else default
