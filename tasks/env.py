"""ManiSkill-style gymnasium API over the composer task.

`CommNavEnv` is one class with a few hooks (`_load_scene`, `_initialize_episode`, `evaluate`,
`compute_dense_reward`, `_get_obs_extra`); a variant is a small subclass (see `SocialNavEnv`).
It drives the composer `CommNavTask` through the same hooks `composer.Environment` calls, without
the observable buffering, so both front ends share one `evaluate()`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from pathlib import Path

import gymnasium as gym
import numpy as np

from commnav.scenes import config as scene_cfg
from commnav.scenes.catalog import default_scenes_root, list_scenes, missing_scenes_hint
from commnav.scenes.geodesic import GeodesicService
from commnav.tasks.comm_data import message_instance
from commnav.tasks.composer_task import CommNavTask
from commnav.tasks.config import TaskConfig
from commnav.tasks.env_spec import COMM_INSTANCE, COMM_MODES, OBS_MODES, EnvSpec, resolve_env_spec
from commnav.tasks.episodes import sample_episode
from commnav.tasks.observations import DEPTH_BACKENDS, check_mode
from commnav.tasks.world import Episode

REWARD_MODES = ("dense", "sparse", "none")


class CommNavEnv(gym.Env):
    """Find one target among `num_humans` residents, asking bystanders, then follow it at 1-2 m."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / scene_cfg.CONTROL_TIMESTEP))}
    SUPPORTED_OBS_MODES = OBS_MODES
    SUPPORTED_REWARD_MODES = REWARD_MODES
    SUPPORTED_COMM_MODES = COMM_MODES
    #: Variant defaults (subclasses override these, not __init__).
    default_num_humans = 2
    default_comm_mode = "structured"

    def __init__(
        self,
        num_humans: int | None = None,
        obs_mode: str | None = None,
        reward_mode: str = "dense",
        comm_mode: str | None = None,
        depth_backend: str = DEPTH_BACKENDS[0],
        privileged: bool | str | Iterable[str] | None = None,
        mask: str | frozenset | None = None,
        verbaliser: str | None = None,
        split: str = "train",
        scenes_root: str | Path | None = None,
        scene_names: list[str] | None = None,
        render_mode: str | None = None,
        task_overrides: dict | None = None,
        env_spec: EnvSpec | None = None,
        **config_overrides,
    ):
        """What the policy sees: `env_spec` (tasks.env_spec.EnvSpec; `make_env` builds the env from one),
        or its option strings obs_mode (default "depth"), comm_mode (the variant's default), privileged
        (True: the privileged observations; or grant names), mask, verbaliser."""
        #: Which observations, comm mode and privileged grants (tasks.env_spec), parsed once.
        self.env_spec = resolve_env_spec(
            env_spec,
            default_comm_mode=self.default_comm_mode,
            obs_mode=obs_mode,
            comm_mode=comm_mode,
            privileged=privileged,
            mask=mask,
            verbaliser=verbaliser,
        )
        check_mode("reward_mode", reward_mode, REWARD_MODES)
        check_mode("depth_backend", depth_backend, DEPTH_BACKENDS)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}: choose rgb_array or None")
        overrides = {**(task_overrides or {}), **config_overrides}
        overrides["num_humans"] = self.default_num_humans if num_humans is None else num_humans
        #: Whether the caller fixed the horizon (TaskHorizon rejects a gym.make max_episode_steps against it).
        self.horizon_given = "max_episode_steps" in overrides
        self.cfg = TaskConfig.from_overrides(**overrides)
        spec = self.env_spec
        # The spec's fields under the env's old names (read by wrappers and callers).
        self.obs_mode, self.comm_mode, self.privileged = spec.obs_mode, spec.comm_mode, spec.privileged_obs
        self.mask, self.verbaliser = spec.mask, spec.voice
        self.reward_mode, self.depth_backend, self.render_mode = reward_mode, depth_backend, render_mode
        self.scenes_root = Path(scenes_root) if scenes_root is not None else default_scenes_root()
        self.split = split
        self._scene_names = self._find_scenes(scene_names)
        self._tasks: dict[str, CommNavTask] = {}
        self._task: CommNavTask | None = None
        self._house_pool: dict[str, list[CommNavTask]] | None = None  # share_houses
        self._task_name: str | None = None
        self._episode_counter = 0
        self._gives_comm_instance = self.env_spec.grants(COMM_INSTANCE)
        self._load_scene({"scene": self._scene_names[0]})
        self.observation_space = self._observation_space()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    # --- hooks (override these in variants) ----------------------------------------------------------
    def share_houses(self, other: CommNavEnv) -> None:
        """Use one pool of compiled houses with `other` (envs of one process, each running its own episode
        at the same time, e.g. eval's batched workers): an env takes an idle compiled copy of the house
        its episode needs from the pool, or compiles one, and gives its previous house back. A house is
        then compiled once per episode running in it at once, not once per env. An episode starts from
        the house's compiled state whichever env ran it before, so the episodes are the same."""
        mine = (self.cfg, self.env_spec, self.depth_backend, self.reward_mode, self.scenes_root)
        theirs = (other.cfg, other.env_spec, other.depth_backend, other.reward_mode, other.scenes_root)
        if mine != theirs:
            raise ValueError("share_houses needs envs of one config (task, spec, backend, reward, scenes)")
        pool = other._house_pool
        if pool is None:
            pool = other._house_pool = {n: [t] for n, t in other._tasks.items() if t is not other._task}
        for n, task in self._tasks.items():
            if task is not self._task:
                pool.setdefault(n, []).append(task)
        self._house_pool = pool

    def _load_scene(self, options: dict) -> None:
        """Compile (once, then cache) the house the episode needs."""
        name = options.get("scene") or self._scene_names[int(self.np_random.integers(len(self._scene_names)))]
        if self._house_pool is not None:
            self._take_house(name)
            return
        if name not in self._tasks:
            self._tasks[name] = self._compile_house(name)
        self._task, self._task_name = self._tasks[name], name

    def _take_house(self, name: str) -> None:
        """`share_houses`: keep the current house, or swap it for an idle copy of `name` (or a new one)."""
        if self._task is not None and self._task_name == name:
            return
        if self._task is not None:
            self._house_pool.setdefault(self._task_name, []).append(self._task)
        idle = self._house_pool.get(name)
        if idle:
            self._task = idle.pop()
        else:
            self._task = self._compile_house(name)
            self._tasks[f"{name}#{len(self._tasks)}"] = self._task  # this env closes what it compiled
        self._task_name = name

    def _compile_house(self, name: str) -> CommNavTask:
        """Load and compile house `name` into a CommNavTask (its physics attached)."""
        from commnav.scenes.catalog import load_scene

        scene = load_scene(self.scenes_root / name)
        task = CommNavTask(
            scene,
            self.cfg,
            env_spec=self.env_spec,
            depth_backend=self.depth_backend,
            reward_mode=self.reward_mode,
            geodesic=GeodesicService(scene.navgrid),
        )
        from dm_control import mjcf

        physics = mjcf.Physics.from_mjcf_model(task.root_entity.mjcf_model)
        task.after_compile(physics, np.random.RandomState(0))
        task.physics = physics
        return task

    def _initialize_episode(self, options: dict) -> None:
        """A fixed episode from options["episode"], else a random one in the current house."""
        if "episode" in options:
            episode = options["episode"]
            episode = episode if isinstance(episode, Episode) else Episode.from_dict(episode)
        else:
            task = self._task
            self._episode_counter += 1
            episode = sample_episode(
                task.scene,
                task.world.geodesic,
                self.cfg.num_humans,
                self.np_random,
                self.cfg,
                episode_id=f"random-{self._episode_counter}",
            )
        self._task.start_episode(episode)

    def evaluate(self) -> dict:
        """Single source of truth for success, failure and the per-step metric inputs."""
        return self._task.evaluate()

    def compute_dense_reward(self, obs, action, info) -> float:
        return self._task.reward(info)

    def compute_sparse_reward(self, obs, action, info) -> float:
        return float(info["success_now"]) - float(info["fail"])

    def _get_obs_extra(self, info: dict) -> dict:
        """Task-specific extra observations; variants add keys here and in `_extra_observation_space`."""
        return {}

    def _extra_observation_space(self) -> dict:
        return {}

    # --- gymnasium API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        if "episode" in options:
            ep = options["episode"]
            options["scene"] = ep.scene if isinstance(ep, Episode) else ep.get("scene")
            if (
                options["scene"] not in self._scene_names
                and not (self.scenes_root / options["scene"]).exists()
            ):
                raise ValueError(
                    f"episode needs house {options['scene']!r}, not found in {self.scenes_root}: run "
                    "`commnav scenes build` or pass scenes_root"
                )
        self._load_scene(options)
        self._initialize_episode(options)
        info = dict(self._task.last_info)
        return self._get_obs(info), info

    def step(self, action):
        task = self._task
        task.world.step(action)  # the one step path (composer.Environment runs the same pieces)
        info = self.evaluate()
        if info["message_received"] and self._gives_comm_instance:
            # The received message as a communication-dataset instance (S + the target's true position,
            # speaker frame; tasks.comm_data): how `commnav collect` reads it. Privileged (the target's
            # true position): only for an env spec with the "comm_instance" grant.
            info[COMM_INSTANCE] = message_instance(task.world, task.world.last_message.speaker)
        task.last_info = info
        obs = self._get_obs(info)
        reward = self.get_reward(obs, action, info)
        terminated, truncated = task.episode_end(info)
        if terminated or truncated:
            info["episode_metrics"] = task.finish_episode()
        return obs, reward, terminated, truncated, info

    def set_max_episode_steps(self, steps: int) -> None:
        """Set the task horizon (`TaskConfig.max_episode_steps`) after construction (`gym.make`'s
        max_episode_steps does, through `TaskHorizon`). Compiled houses hold the config: they are rebuilt."""
        steps = int(steps)
        if steps == self.cfg.max_episode_steps:
            return
        try:
            cfg = dataclasses.replace(self.cfg, max_episode_steps=steps)  # validates
        except ValueError as e:
            raise ValueError(
                f"gym.make(max_episode_steps={steps}) sets the task horizon, and then {e}"
            ) from None
        self.close()
        self.cfg = cfg
        self._load_scene({"scene": self._scene_names[0]})

    def get_reward(self, obs, action, info) -> float:
        if self.reward_mode == "dense":
            return self.compute_dense_reward(obs, action, info)
        if self.reward_mode == "sparse":
            return self.compute_sparse_reward(obs, action, info)
        return 0.0

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from commnav.scenes.preview import render_topdown_state

        w = self._task.world
        return render_topdown_state(self._task.scene, w.robot_pose, w.crowd.positions, w.episode.target_index)

    def close(self):
        for task in self._tasks.values():
            task.obs_builder.close()
        self._tasks.clear()

    # --- internals -------------------------------------------------------------------------------------
    def _get_obs(self, info: dict) -> dict:
        obs = dict(self._task.observation())
        obs.update(self._get_obs_extra(info))
        return obs

    def _observation_space(self) -> gym.spaces.Dict:
        space = self._task.obs_builder.observation_space()
        return gym.spaces.Dict({**space.spaces, **self._extra_observation_space()})

    def _find_scenes(self, scene_names: list[str] | None) -> list[str]:
        if not self.scenes_root.is_dir():
            raise FileNotFoundError(missing_scenes_hint(self.scenes_root))
        if scene_names:
            return list(scene_names)
        names = list_scenes(self.scenes_root, self.split)  # the one listing (scenes/catalog.py)
        if not names:
            how = (
                "--from-mesh FILE" if self.split == "import" else f"--split {self.split}"
            )  # imports are meshes, not a split to generate
            raise FileNotFoundError(
                f"no {self.split!r} houses in {self.scenes_root}: run `commnav scenes build {how}`"
            )
        return names

    @property
    def task(self) -> CommNavTask:
        return self._task

    @property
    def world(self):
        return self._task.world


class SocialNavEnv(CommNavEnv):
    """Habitat 3.0's single-human social navigation: one human (the target), no communication."""

    default_num_humans = 1
    default_comm_mode = "none"


def make_env(
    env_spec: EnvSpec,
    task: dict | TaskConfig | None = None,
    *,
    scenes_root: str | Path | None = None,
    split: str = "train",
    scene_names: list[str] | None = None,
    reward_mode: str = "dense",
    depth_backend: str = DEPTH_BACKENDS[0],
    env_cls: type[CommNavEnv] | None = None,
) -> CommNavEnv:
    """The one env factory (evaluation, recordings, collection, DAgger and PPO workers): the env
    `env_spec` asks for, with the task constants `task` (a TaskConfig or its overrides, num_humans
    included; None: the defaults) and the houses of `split` (or `scene_names`) under `scenes_root`."""
    if not isinstance(env_spec, EnvSpec):
        raise TypeError(f"make_env needs a tasks.env_spec.EnvSpec (got {type(env_spec).__name__})")
    overrides = task.to_dict() if isinstance(task, TaskConfig) else dict(task or {})
    num_humans = overrides.pop("num_humans", None)
    return (env_cls or CommNavEnv)(
        num_humans=num_humans,
        env_spec=env_spec,
        reward_mode=reward_mode,
        depth_backend=depth_backend,
        split=split,
        scenes_root=scenes_root,
        scene_names=scene_names,
        task_overrides=overrides,
    )


class TaskHorizon(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Makes the task's horizon (`TaskConfig.max_episode_steps`) the one horizon of a `gym.make` env.

    `gym.make` applies it (the registered additional wrapper) around its own TimeLimit. CommNav envs are
    registered without a default TimeLimit: the task truncates at its horizon itself, so
    `task_overrides={"max_episode_steps": N}` (or `max_episode_steps=N` as an env kwarg) moves the end of
    the episode, S_steps and F together. `gym.make(id, max_episode_steps=N)` means the same: it sets the
    task horizon to N (the TimeLimit gymnasium adds then ends episodes at the same step as the task).
    `env.spec.max_episode_steps` reports the task horizon.
    """

    def __init__(self, env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        inner = env
        while isinstance(inner, gym.Wrapper):
            if isinstance(inner, gym.wrappers.TimeLimit):
                base, steps = self.env.unwrapped, inner._max_episode_steps
                if base.horizon_given and steps != base.cfg.max_episode_steps:
                    raise ValueError(
                        f"gym.make(..., max_episode_steps={steps}) contradicts the task's max_episode_steps "
                        f"{base.cfg.max_episode_steps}: give the horizon once (either sets it)"
                    )
                base.set_max_episode_steps(steps)
                break
            inner = inner.env

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if (terminated or truncated) and "episode_metrics" not in info:  # an unexpected outer cut
            info["episode_metrics"] = self.env.unwrapped.task.finish_episode()
        return obs, reward, terminated, truncated, info

    @property
    def spec(self):
        spec = super().spec
        if spec is not None:
            spec.max_episode_steps = self.env.unwrapped.cfg.max_episode_steps
        return spec
