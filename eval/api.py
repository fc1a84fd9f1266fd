"""`commnav eval`: evaluate a policy on a fixed episode set with the real CommNav env.

Glue between the harness (`eval.runner`, which knows nothing about CommNav) and the env/policies:
picklable env and policy factories, the episode set and scene checks, and one `evaluate()` call the
CLI makes.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from eval.runner import run_evaluation
from eval.spec import EvalSpec
from policies import SCRIPTED, make_policy
from policies.base import MapView
from tasks.episodes import check_scenes_match, load_episode_set, shipped_episode_set_path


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


def available_scene_hashes(scenes_root: Path) -> dict[str, str]:
    out = {}
    for meta in sorted(Path(scenes_root).glob("*/meta.json")):
        try:
            out[meta.parent.name] = json.loads(meta.read_text()).get("content_hash", "")
        except json.JSONDecodeError:
            continue
    return out


def evaluate(
    policy: str,
    out: Path,
    episodes: int = 400,
    split: str = "test",
    seeds: int = 1,
    num_humans: int = 2,
    human_speed: float = 1.0,
    comm_mode: str | None = None,
    mask: str = "",
    workers: int = 1,
    record: int = 0,
    scenes_root: Path | None = None,
    episode_set: Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> dict:
    from scenes.catalog import default_scenes_root
    from tasks.comm import parse_mask

    if policy not in SCRIPTED:
        raise ValueError(f"unknown policy {policy!r}: choose one of {', '.join(SCRIPTED)}")
    scenes_root = Path(scenes_root or default_scenes_root())
    mask_names = sorted(parse_mask(mask))
    set_path = Path(episode_set) if episode_set else shipped_episode_set_path(split, num_humans)
    eps = load_episode_set(set_path)
    hashes = available_scene_hashes(scenes_root)
    check_scenes_match(eps, hashes)
    if episodes > len(eps["episodes"]):
        raise ValueError(
            f"--episodes {episodes} but the set {set_path.name} holds {len(eps['episodes'])}: "
            "ask for fewer or build a larger set with `commnav episodes build`"
        )
    comm = comm_mode or policy_class(policy).comm_mode
    spec = EvalSpec(
        policy=policy,
        episodes=eps["episodes"][:episodes],
        seeds=list(range(seeds)),
        num_humans=num_humans,
        human_speed_scale=human_speed,
        comm_mode=comm,
        mask=mask_names,
        workers=workers,
        record=record,
        episode_set=set_path.name,
        label=policy + (f" -{','.join(mask_names)}" if mask_names else ""),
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
