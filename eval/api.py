"""`commnav eval`: evaluate a policy on a fixed episode set with the real CommNav env.

Glue between the harness (`eval.runner`, which knows nothing about CommNav) and the env/policies:
picklable env and policy factories, the episode set and scene checks, and one `evaluate()` call the
CLI makes.
"""

from __future__ import annotations

import functools
from pathlib import Path

from commnav.cores import resolve_workers
from commnav.eval.overrides import task_overrides
from commnav.eval.runner import run_evaluation
from commnav.eval.spec import EvalConfigError, EvalSpec
from commnav.policies import is_checkpoint_path, load_policy
from commnav.policies.base import MapView, Policy
from commnav.policies.base import reset_policy as base_reset_policy
from commnav.tasks.config import TaskConfig
from commnav.tasks.env import make_env
from commnav.tasks.env_spec import EnvSpec
from commnav.tasks.episodes import (
    DEFAULT_EPISODE_COUNT,
    SAMPLING_FIELDS,
    resolve_episode_set,
    scene_hashes,
    skipped_houses,
)


def _task_config(config_or_env) -> TaskConfig:
    """The TaskConfig of an env (its own) or of an env config dict (what the env will be built with)."""
    if hasattr(config_or_env, "unwrapped"):
        return config_or_env.unwrapped.cfg
    return TaskConfig.from_overrides(**config_or_env["task"])


def make_eval_policy(policy: str, config_or_env, checkpoint: str | None = None) -> Policy:
    """Policy factory for the harness: `load_policy` with the run's task config (scripted policies read
    the message layout from it). Takes the env config dict (the harness builds the policy first, then the
    env it asks for) or a built env."""
    return load_policy(policy, checkpoint, cfg=_task_config(config_or_env))


def eval_env_spec(config: dict, policy: Policy, with_images: bool = False) -> EnvSpec:
    """The env spec of an evaluation: the policy's (observations, privileged grants) with the run's comm
    mode, mask and voice from `config`.

    `with_images` adds the depth/detector images (and person rows) for recordings; the sensors only
    observe, so the episode (and its metrics) is the same either way."""
    spec = policy.env_spec.with_comm(
        config["comm_mode"], mask=config["mask"], verbaliser=config.get("verbaliser") or None
    )
    if with_images and not spec.has("depth"):  # a recording adds the images to what the policy reads
        spec = spec.with_parts("depth", "state")
    return spec


def make_eval_env(config: dict, scenes_root: str, policy, with_images: bool = False):
    """The env `policy` (an instance, or a name / .pt path loaded here to read it) needs
    (`eval_env_spec`), in every house under `scenes_root`, with the task constants of `config`."""
    if not isinstance(policy, Policy):
        policy = make_eval_policy(policy, config)
    return make_env(
        eval_env_spec(config, policy, with_images),
        config["task"],
        scenes_root=scenes_root,
        split="all",
        scene_names=config.get("houses"),
    )


def harness_env(config: dict, policy: Policy, scenes_root: str, with_images: bool = False):
    """Env factory for the harness (`env_factory(env_config, policy)`)."""
    return make_eval_env(config, scenes_root, policy, with_images)


def env_map_view(env) -> MapView:
    """The harness's map view factory: the privileged map of the env's current episode."""
    return MapView.from_env(env)


def reset_policy(policy: Policy, env, seed: int) -> None:
    """`policy.reset(seed, map_view)` after `env.reset`, with the map view when the policy requires it
    (policies/base.py reset_policy)."""
    base_reset_policy(policy, seed, lambda: MapView.from_env(env))


def evaluate(
    policy: str,
    out: Path,
    checkpoint: str | Path | None = None,
    episodes: int = DEFAULT_EPISODE_COUNT,
    split: str | None = None,
    seeds: int = 1,
    num_humans: int | None = None,
    human_speed: float | None = None,
    comm_mode: str | None = None,
    mask: str | None = None,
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
    strict: bool = False,
) -> dict:
    """`commnav eval`: run `policy` (a scripted name, a learned name with `checkpoint`, or a .pt path:
    policies.load_policy) on the first `episodes` episodes of the set `resolve_episode_set`
    picks for `scenes_root` (the shipped benchmark set on the default houses; a set built beside your
    own houses otherwise) and write the results into `out`.

    `mask` None: the message mask a learned policy was trained with (`commnav train --message-mask`;
    none for every other policy); "" masks nothing.

    Task constants: `config_file` (JSON/TOML) then `set_items` ("key=value"), see eval/overrides.py;
    `num_humans` / `human_speed` (the paper's study axes) may come from either or from their own
    arguments (defaults 2 and 1.0), but not from both with different values. Both sources and the
    resolved task config are recorded in results.json. Houses of the folder that cannot host an episode
    are skipped with a warning and recorded ("skipped_houses"); `strict` makes one an error."""
    from commnav.scenes.catalog import default_scenes_root
    from commnav.tasks.comm import parse_mask

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1 (got {episodes})")
    scenes_root = Path(scenes_root or default_scenes_root())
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
    # Loaded here once, before any house or episode is touched (a bad name or checkpoint fails first):
    # the instance says which comm mode to default to; the harness loads it again where it runs the
    # episodes (in each worker).
    try:
        cfg = TaskConfig.from_overrides(**task, num_humans=num_humans, human_speed_scale=human_speed)
    except (TypeError, ValueError) as exc:
        raise EvalConfigError(f"bad task config: {exc}") from None
    instance = load_policy(policy, checkpoint, cfg=cfg)
    if mask is None:  # a masked-message twin is evaluated as it was trained, unless told otherwise
        mask = getattr(instance, "training_mask", "")
    mask_names = sorted(parse_mask(mask))
    if checkpoint is None and is_checkpoint_path(policy):
        checkpoint, policy = policy, None
    if checkpoint is not None:  # recorded as (policy name, checkpoint file): both spellings alike
        policy = (instance.provenance or {}).get("policy") or policy or Path(checkpoint).stem
    eps, set_path = resolve_episode_set(
        scenes_root,
        split,
        num_humans,
        episode_set=episode_set,
        houses=houses,
        count=episodes,
        log=print if progress else None,
        strict=strict,
    )
    hashes = scene_hashes(scenes_root)
    comm = comm_mode or instance.comm_mode
    if comm == "language" and not verbaliser:
        verbaliser = getattr(instance, "verbaliser", None)  # e.g. a comm-l checkpoint's training voice
    spec = EvalSpec(
        policy=policy,
        checkpoint=str(checkpoint) if checkpoint is not None else "",
        episodes=eps["episodes"][:episodes],
        seeds=list(range(seeds)),
        num_humans=num_humans,
        human_speed_scale=human_speed,
        comm_mode=comm,
        mask=mask_names,
        verbaliser=verbaliser or "",
        workers=resolve_workers(workers),
        record=record,
        task=task,
        task_sources={
            "config_file": str(config_file) if config_file is not None else None,
            "set": list(set_items),
        },
        episode_set=set_path.name,
        skipped_houses=skipped_houses(eps),
        label=policy
        + (f" [{verbaliser}]" if verbaliser else "")
        + (f" -{','.join(mask_names)}" if mask_names else ""),
    )
    env_factory = functools.partial(harness_env, scenes_root=str(scenes_root), with_images=record > 0)
    return run_evaluation(
        spec,
        Path(out),
        env_factory=env_factory,
        policy_factory=functools.partial(make_eval_policy, checkpoint=spec.checkpoint or None),
        map_view_factory=env_map_view,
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
