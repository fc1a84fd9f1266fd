"""The CommNav search-and-follow task as a dm_control composer `Task`.

`composer.Environment(CommNavTask(...))` is a working `dm_env`; the gymnasium env in `tasks.env`
drives the very same task object, so both front ends share one step path (`CommNavWorld.step`, whose
pieces the composer hooks below call) and one `evaluate()` (success, failure and every per-step
quantity the reward and metrics read). The task ends its own episodes at its horizon
(`TaskConfig.max_episode_steps`, a truncation: discount 1), so `composer.Environment(task)` needs no
`time_limit`.
"""

from __future__ import annotations

import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable

from commnav.tasks import metrics as metrics_lib
from commnav.tasks.config import TaskConfig
from commnav.tasks.entities import HouseArena, Humanoid, Robot
from commnav.tasks.env_spec import BASE_KEYS, EnvSpec, resolve_env_spec
from commnav.tasks.episodes import sample_episode
from commnav.tasks.observations import DEPTH_BACKENDS, ObservationBuilder
from commnav.tasks.world import CommNavWorld, Episode

#: dm_env cannot carry strings: in language mode the composer observable holds the utterance as
#: UTF-8 bytes, zero padded to this length.
COMPOSER_UTTERANCE_BYTES = 512


class CommNavTask(composer.Task):
    """Find the target among the residents (asking bystanders), then follow it at 1-2 m."""

    def __init__(
        self,
        scene,
        cfg: TaskConfig,
        episodes: list[Episode] | None = None,
        env_spec: EnvSpec | None = None,
        depth_backend: str = DEPTH_BACKENDS[0],
        reward_mode: str = "dense",
        geodesic=None,
        **options,
    ):
        """`env_spec` (tasks.env_spec), or its option strings (obs_mode, comm_mode, privileged, mask,
        verbaliser) as keywords."""
        cfg.validate()
        self.cfg = cfg
        self.scene = scene
        self._episodes = episodes
        self._random_episodes = 0
        self.env_spec = resolve_env_spec(env_spec, **options)
        self.depth_backend = depth_backend
        self.reward_mode = reward_mode
        self._geodesic = geodesic
        self._arena = HouseArena(scene.house_xml_path)
        self.robot = Robot()
        self._arena.attach(self.robot)
        self.humans = [Humanoid(k) for k in range(cfg.num_humans)]
        for h in self.humans:
            h.attach_to(self._arena)
        self.set_timesteps(control_timestep=cfg.control_timestep, physics_timestep=cfg.physics_timestep)
        self.world: CommNavWorld | None = None
        self.obs_builder: ObservationBuilder | None = None
        self._obs_cache: tuple[int, dict] = (-1, {})
        self._task_observables = self._make_observables()

    # --- composer plumbing ----------------------------------------------------------------------
    @property
    def root_entity(self):
        return self._arena

    @property
    def task_observables(self):
        return self._task_observables

    def _make_observables(self) -> dict:
        # The always-present keys first (the composer's observation order since the first version).
        keys = [*BASE_KEYS, *(k for k in self.env_spec.observation_keys() if k not in BASE_KEYS)]
        obs = {}
        for key in keys:
            obs[key] = observable.Generic(lambda physics, k=key: self._composer_value(k))
            obs[key].enabled = True
        return obs

    def _composer_value(self, key: str):
        value = self.observation()[key]
        if isinstance(value, str):
            raw = value.encode("utf-8")[:COMPOSER_UTTERANCE_BYTES]
            return np.frombuffer(raw.ljust(COMPOSER_UTTERANCE_BYTES, b"\0"), dtype=np.uint8).copy()
        return value

    def after_compile(self, physics, random_state):
        # dm_control's legacy Physics.step runs mj_step2 then mj_step1, so the contacts it leaves (and the
        # velocities set before a substep) are one substep apart from a plain mj_step: the task steps with
        # plain mj_step in both front ends (CommNavWorld.run_physics is the same loop).
        physics.legacy_step = False
        self.world = CommNavWorld(
            physics,
            self.scene,
            self.robot,
            self.humans,
            self.cfg,
            self._geodesic,
            comm_enabled=self.env_spec.comm_mode != "none",
        )
        self.obs_builder = ObservationBuilder(self.world, self.env_spec, self.depth_backend)
        # composer.Environment reads the observables (for its specs) before the first episode starts.
        self.start_episode(self.next_episode(random_state))

    def initialize_episode(self, physics, random_state):
        self.start_episode(self.next_episode(random_state))

    def next_episode(self, random_state: np.random.RandomState) -> Episode:
        """One of the fixed `episodes` (drawn with random_state), else a fresh random episode."""
        if self._episodes:
            return self._episodes[random_state.randint(len(self._episodes))]
        self._random_episodes += 1
        rng = np.random.default_rng(int(random_state.randint(2**31 - 1)))
        return sample_episode(
            self.scene,
            self.world.geodesic,
            self.cfg.num_humans,
            rng,
            self.cfg,
            episode_id=f"random-{self._random_episodes}",
        )

    # composer.Environment.step = before_step, n x (before_substep, physics.step() = mj_step,
    # after_substep), after_step: the pieces of CommNavWorld.step, in its order.
    def before_step(self, physics, action, random_state):
        self._check_plain_stepping(physics)
        self.world.begin_step(action)

    def before_substep(self, physics, action, random_state):
        self.world.set_base_velocity()

    def after_substep(self, physics, random_state):
        self.world.after_substep()

    def after_step(self, physics, random_state):
        self.world.end_step()
        self.last_info = self.evaluate()
        self._end = self.episode_end(self.last_info)
        if any(self._end):
            self.last_info["episode_metrics"] = self.finish_episode()

    def get_reward(self, physics) -> float:
        return self.reward(self.last_info)

    def should_terminate_episode(self, physics) -> bool:
        return any(self._end)

    def get_discount(self, physics) -> float:
        # Shimmy maps LAST with discount 0 to `terminated`, > 0 to `truncated` (the horizon).
        return 0.0 if self._end[0] else 1.0

    @staticmethod
    def _check_plain_stepping(physics) -> None:
        if physics.legacy_step:
            raise RuntimeError(
                "CommNavTask steps with plain mj_step (Physics.legacy_step = False, set in after_compile): "
                "something turned legacy stepping back on; leave composer.Environment's legacy_step alone"
            )

    def action_spec(self, physics):
        from dm_env import specs

        return specs.BoundedArray((2,), np.float64, -1.0, 1.0, name="linear\tangular")

    # --- the task logic shared with the gymnasium env -------------------------------------------------
    def start_episode(self, episode: Episode) -> None:
        self.world.reset(episode)
        self.episode_metrics = metrics_lib.EpisodeMetrics(
            self.cfg, episode.robot_start, self.world.path_from_start
        )
        self._prev_geodesic: float | None = None
        self._success_reached = False
        self.last_info = self.evaluate(update_metrics=False)
        self._end = (False, False)
        self._obs_cache = (-1, {})

    def evaluate(self, update_metrics: bool = True) -> dict:
        """The one source of truth: per-step quantities, success and failure (ManiSkill's evaluate)."""
        w = self.world
        # The start-to-target geodesic only feeds the oracle minimum: not needed once it is known.
        info = w.measure(oracle=not self.episode_metrics.oracle.reached)
        step = w.step_count
        if update_metrics and step > 0:
            self.episode_metrics.update(
                step=step,
                found=info["found"],
                collided_human=info["collided_human"],
                collided_target=info["collided_target"],
                message_received=info["message_received"],
                target_identified=info["target_identified"],
                comm_error=info["comm_error"],
                oracle_distance=info["oracle_distance"],
                oracle_target=w.target_xy,
                target_in_view=info["target_in_view"],
                message_x_h=info["message_x_h"],
                queries=info["queries"],
                wall_collision=info["wall_collision"],
                collision_motion=info["collision_motion"],
            )
        found_steps = self.episode_metrics.found_steps
        success = found_steps >= self.cfg.episode_success_steps
        info["success_now"] = bool(success and not self._success_reached)
        if success:
            self._success_reached = True
        info["success"] = bool(success)
        info["fail"] = bool(info["collided_human"] >= 0)
        info["found_steps"] = int(found_steps)
        info["elapsed_steps"] = int(step)
        info["first_step"] = step <= 1
        return info

    def reward(self, info: dict) -> float:
        if self.reward_mode == "none":
            return 0.0
        if self.reward_mode == "sparse":
            return float(info["success_now"]) - float(info["fail"])
        terms = metrics_lib.reward_terms(
            d=info["geodesic"],
            d_prev=self._prev_geodesic,
            facing_cos=info["facing_cos"],
            first_step=info["first_step"] or self._prev_geodesic is None,
            new_wall_collision=info["wall_collision"],
            human_collision=info["fail"],
            success_now=info["success_now"],
            cfg=self.cfg,
        )
        self._prev_geodesic = info["geodesic"]
        info["reward_terms"] = terms
        return float(terms["total"])

    def is_terminal(self, info: dict) -> bool:
        return bool(info["fail"] or (self.cfg.end_on_success and info["success"]))

    @property
    def horizon(self) -> int:
        """Steps per episode (`TaskConfig.max_episode_steps`): the one horizon of both front ends, gym.make's
        TimeLimit and the metrics (S_steps, F)."""
        return self.cfg.max_episode_steps

    def episode_end(self, info: dict) -> tuple[bool, bool]:
        """(terminated, truncated) after a step: a human contact (or success with end_on_success) ends
        it; reaching the horizon truncates it."""
        terminated = self.is_terminal(info)
        return terminated, (not terminated) and self.world.step_count >= self.horizon

    def finish_episode(self) -> dict:
        return self.episode_metrics.finalize(self.world.step_count)

    def observation(self) -> dict:
        step = self.world.step_count
        if self._obs_cache[0] != step:
            self._obs_cache = (step, self.obs_builder.build())
        return self._obs_cache[1]
