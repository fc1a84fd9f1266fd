"""Task constants (TASK_SPEC sections 1, 3-9): one place for each, as one dataclass.

Every field is a documented configuration value; `TaskConfig.from_overrides` takes CLI/config-file
overrides and every results file records `asdict(cfg)`. Scene geometry (radii, heights, timesteps)
comes from `scenes.config` so the scene builder and the task can never disagree.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from scenes import config as scene_cfg


@dataclass(frozen=True)
class TaskConfig:
    # --- time (spec 1) --------------------------------------------------------------------------
    control_timestep: float = scene_cfg.CONTROL_TIMESTEP
    physics_timestep: float = scene_cfg.PHYSICS_TIMESTEP
    max_episode_steps: int = 1500  # Habitat 3.0

    # --- robot (spec 3) --------------------------------------------------------------------------
    #: A full command moves 1/12 m and 1/12 rad per step (Habitat 3.0: speed 10 at 120 Hz).
    max_linear_per_step: float = scene_cfg.ROBOT_STEP_LENGTH
    max_angular_per_step: float = 1.0 / 12.0
    robot_radius: float = scene_cfg.ROBOT_RADIUS
    camera_height: float = scene_cfg.ROBOT_CAMERA_HEIGHT

    # --- humans (spec 4) -------------------------------------------------------------------------
    num_humans: int = 2
    human_radius: float = scene_cfg.HUMAN_RADIUS
    #: Preferred walking speed in m/s = the robot's top speed (1/12 m per 0.1 s step).
    human_speed: float = (1.0 / 12.0) / scene_cfg.CONTROL_TIMESTEP
    #: Multiplier on human_speed ("half speed" study: 0.5).
    human_speed_scale: float = 1.0
    #: Probability that a human ignores the robot for a whole episode.
    ignore_robot_prob: float = 0.25
    #: ORCA parameters *(ours, RVO2 defaults scaled to people)*.
    orca_neighbor_dist: float = 3.0
    orca_max_neighbors: int = 8
    orca_time_horizon: float = 2.0
    orca_time_horizon_obst: float = 0.5
    #: Extra gap (m) that humans who do not ignore the robot keep from it *(ours)*: ORCA assumes the
    #: robot does half of the avoiding; without a margin its cut-to-contact makes them brush the robot.
    human_robot_clearance: float = 0.15
    #: A waypoint counts as reached within this distance *(ours)*.
    waypoint_tolerance: float = 0.2
    #: A human's next goal is at least this far (straight line, so also geodesically) *(ours)*.
    human_goal_min_distance: float = 2.0
    #: No waypoint_tolerance of path progress for this long (s) = stuck: re-plan, then new goal *(ours)*.
    human_stuck_time: float = 3.0
    #: Time constant (s) of the heading's exponential smoothing towards the walking direction *(ours)*.
    human_yaw_time_constant: float = 0.3
    #: Below this speed (m/s) a human keeps its heading instead of following its velocity *(ours)*.
    human_heading_min_speed: float = 0.1

    # --- communication state S (spec 5) ---------------------------------------------------------
    path_length: int = 100  # x_p: the speaker's last 100 positions
    sight_range: float = 5.0  # *(ours)*
    sight_half_fov_deg: float = 90.0  # *(ours)*

    # --- talking and identifying (spec 6) --------------------------------------------------------
    query_range: float = 2.0
    query_cos: float = 0.5
    #: A bystander answers again only after the robot was farther than this *(ours)*.
    reencounter_range: float = 3.0

    # --- sensors (spec 7) ------------------------------------------------------------------------
    depth_width: int = 32
    depth_height: int = 24
    depth_hfov_deg: float = 90.0
    depth_max_range: float = 5.0  # *(ours)*
    privileged_history: int = 20  # every human's last 20 poses

    # --- reward (spec 8, Habitat 3.0 social-nav) --------------------------------------------------
    slack_reward: float = -0.1
    follow_band: tuple[float, float] = (1.0, 2.0)
    band_reward: float = 2.0
    facing_range: float = 3.0
    facing_coef: float = 3.0
    wall_collision_penalty: float = -0.01
    human_collision_penalty: float = -1.0
    success_reward: float = 10.0
    end_on_success: bool = False

    # --- metrics (spec 9) ------------------------------------------------------------------------
    found_cos: float = 0.5
    episode_success_steps: int = 400

    # --- free-form extras (recorded, unused by the core) -----------------------------------------
    extras: dict = field(default_factory=dict)

    @property
    def physics_substeps(self) -> int:
        n = round(self.control_timestep / self.physics_timestep)
        if abs(n * self.physics_timestep - self.control_timestep) > 1e-9:
            raise ValueError(
                f"control_timestep {self.control_timestep} is not a multiple of physics_timestep "
                f"{self.physics_timestep}: choose values that divide evenly"
            )
        return n

    @property
    def walking_speed(self) -> float:
        return self.human_speed * self.human_speed_scale

    @property
    def robot_top_speed(self) -> float:
        """Robot top speed in m/s."""
        return self.max_linear_per_step / self.control_timestep

    @classmethod
    def from_overrides(cls, **overrides) -> TaskConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown task config key(s) {unknown}: valid keys are {sorted(names)}")
        cfg = cls(**overrides)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.num_humans < 1:
            raise ValueError(f"num_humans must be >= 1 (got {self.num_humans}): one human is the target")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 (got {self.max_episode_steps})")
        _ = self.physics_substeps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
