"""Task constants (docs/TASK.md §1, 3-9): one place for each, as one dataclass.

Every field is a documented configuration value; `TaskConfig.from_overrides` takes CLI/config-file
overrides and every results file records `asdict(cfg)`. Scene geometry (radii, heights, timesteps)
comes from `scenes.config` so the scene builder and the task can never disagree.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from commnav.scenes import config as scene_cfg


@dataclass(frozen=True)
class TaskConfig:
    # --- time (docs/TASK.md §1) -----------------------------------------------------------------
    control_timestep: float = scene_cfg.CONTROL_TIMESTEP
    physics_timestep: float = scene_cfg.PHYSICS_TIMESTEP
    max_episode_steps: int = 1500  # Habitat 3.0

    # --- robot (docs/TASK.md §3) -----------------------------------------------------------------
    #: A full command moves 1/12 m and 1/12 rad per step (Habitat 3.0: speed 10 at 120 Hz).
    max_linear_per_step: float = scene_cfg.ROBOT_STEP_LENGTH
    max_angular_per_step: float = 1.0 / 12.0
    robot_radius: float = scene_cfg.ROBOT_RADIUS
    camera_height: float = scene_cfg.ROBOT_CAMERA_HEIGHT

    # --- humans (docs/TASK.md §4) ----------------------------------------------------------------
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

    # --- communication state S (docs/TASK.md §5) ------------------------------------------------
    path_length: int = 100  # x_p: the speaker's last 100 positions
    sight_range: float = 5.0  # *(ours)*
    sight_half_fov_deg: float = 90.0  # *(ours)*

    # --- talking and identifying (docs/TASK.md §6) -----------------------------------------------
    query_range: float = 2.0
    query_cos: float = 0.5
    #: A bystander answers again only after the robot was farther than this *(ours)*.
    reencounter_range: float = 3.0

    # --- sensors (docs/TASK.md §7) ---------------------------------------------------------------
    depth_width: int = 32
    depth_height: int = 24
    depth_hfov_deg: float = 90.0
    depth_max_range: float = 5.0  # *(ours)*
    privileged_history: int = 20  # every human's last 20 poses

    # --- reward (docs/TASK.md §8, Habitat 3.0 social-nav) -----------------------------------------
    slack_reward: float = -0.1
    follow_band: tuple[float, float] = (1.0, 2.0)
    band_reward: float = 2.0
    facing_range: float = 3.0
    facing_coef: float = 3.0
    wall_collision_penalty: float = -0.01
    human_collision_penalty: float = -1.0
    success_reward: float = 10.0
    end_on_success: bool = False

    # --- metrics (docs/TASK.md §9) ---------------------------------------------------------------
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

    def __post_init__(self) -> None:
        # JSON (results files, config files) has no tuples: accept a two-item list for the band.
        if isinstance(self.follow_band, list):
            object.__setattr__(self, "follow_band", tuple(self.follow_band))
        # A config object is valid wherever it exists, not only where an entry point checks it.
        self.validate()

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
        """Check every field; raise ValueError with a one-line message naming the field and the fix."""
        for f in dataclasses.fields(self):
            _check_type(f.name, getattr(self, f.name), f.type)
        for name, ok, rule, fix in _rules(self):
            if not ok:
                raise ValueError(f"{name} must be {rule} (got {getattr(self, name)!r}): {fix}")
        _ = self.physics_substeps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- validation ----------------------------------------------------------------------------------------
def _is_int(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_real(v) -> bool:
    return (_is_int(v) or isinstance(v, float | np.floating)) and math.isfinite(float(v))


def _check_type(name: str, value, annotation: str) -> None:
    if annotation == "int" and not _is_int(value):
        raise ValueError(f"{name} must be a whole number (got {value!r}): pass an int")
    if annotation == "float" and not _is_real(value):
        raise ValueError(f"{name} must be a finite number (got {value!r}): pass a float")
    if annotation == "bool" and not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be true or false (got {value!r}): pass a bool")
    if annotation == "dict" and not isinstance(value, dict):
        raise ValueError(f"{name} must be a dict (got {value!r}): pass a mapping")
    if annotation.startswith("tuple") and not (
        isinstance(value, tuple) and len(value) == 2 and all(_is_real(v) for v in value)
    ):
        raise ValueError(f"{name} must be two finite numbers (lo, hi) (got {value!r}): pass e.g. (1.0, 2.0)")


#: A human moves at most its own radius per step: a longer step lets ORCA's discrete update jump past
#: the robot or a wall corner between two contact checks (0.3 m per 0.1 s = 3 m/s, a run; x3.6 of the
#: default walk). The default and the paper's "half speed" study (x0.5) are far inside.
MAX_HUMAN_STEP_IN_RADII = 1.0


def _rules(c: TaskConfig):
    """(field, holds, rule, fix) for every field beyond its type, in field order. The rewards
    (slack_reward, band_reward, facing_coef, success_reward) need only be finite numbers."""
    dt = c.control_timestep
    reach = c.robot_radius + c.human_radius  # centre distance of a robot and a human in contact
    limit = scene_cfg.ROBOT_CTRL_LIMIT
    max_walk = MAX_HUMAN_STEP_IN_RADII * c.human_radius / dt if dt > 0 else math.inf
    lo, hi = c.follow_band
    scene = (
        "it is scene geometry (scenes/config.py, baked into the MJCF and nav grid): change it there, rebuild"
    )
    return [
        ("control_timestep", dt > 0, "> 0 s", "use e.g. 0.1"),
        ("physics_timestep", 0 < c.physics_timestep <= dt, "in (0, control_timestep]", "use e.g. 0.02"),
        ("max_episode_steps", c.max_episode_steps >= 1, ">= 1", "use e.g. 1500"),
        (
            "max_linear_per_step",
            0 < c.max_linear_per_step <= limit * dt + 1e-12,
            f"in (0, {limit * dt:g}] m (the velocity actuator's {limit:g} m/s x control_timestep)",
            "it is the full forward command; above the limit the actuator clips it and the robot moves less",
        ),
        (
            "max_angular_per_step",
            0 < c.max_angular_per_step <= limit * dt + 1e-12,
            f"in (0, {limit * dt:g}] rad (the yaw actuator's {limit:g} rad/s x control_timestep)",
            "it is the full turn command; above the limit the actuator clips it and the robot turns less",
        ),
        ("robot_radius", c.robot_radius == scene_cfg.ROBOT_RADIUS, f"{scene_cfg.ROBOT_RADIUS}", scene),
        (
            "camera_height",
            c.camera_height == scene_cfg.ROBOT_CAMERA_HEIGHT,
            f"{scene_cfg.ROBOT_CAMERA_HEIGHT}",
            scene,
        ),
        ("num_humans", c.num_humans >= 1, ">= 1", "one human is the target"),
        ("human_radius", c.human_radius == scene_cfg.HUMAN_RADIUS, f"{scene_cfg.HUMAN_RADIUS}", scene),
        ("human_speed", c.human_speed > 0, "> 0 m/s", "use human_speed_scale for slower humans"),
        (
            "human_speed_scale",
            0 < c.human_speed_scale and c.walking_speed <= max_walk + 1e-12,
            f"in (0, {max_walk / c.human_speed if c.human_speed > 0 else math.inf:.3g}] (at most "
            f"{max_walk:.3g} m/s: a human may move at most its radius per step)",
            "faster humans jump past the robot and wall corners between contact checks",
        ),
        ("ignore_robot_prob", 0 <= c.ignore_robot_prob <= 1, "a probability in [0, 1]", "use e.g. 0.25"),
        ("orca_neighbor_dist", c.orca_neighbor_dist > 0, "> 0 m", "use e.g. 3.0"),
        ("orca_max_neighbors", c.orca_max_neighbors >= 1, ">= 1", "with 0 humans ignore each other"),
        ("orca_time_horizon", c.orca_time_horizon > 0, "> 0 s", "use e.g. 2.0"),
        ("orca_time_horizon_obst", c.orca_time_horizon_obst > 0, "> 0 s", "use e.g. 0.5"),
        ("waypoint_tolerance", c.waypoint_tolerance > 0, "> 0 m", "use e.g. 0.2"),
        ("human_goal_min_distance", c.human_goal_min_distance >= 0, ">= 0 m", "use e.g. 2.0"),
        ("human_stuck_time", c.human_stuck_time > 0, "> 0 s", "use e.g. 3.0"),
        ("human_yaw_time_constant", c.human_yaw_time_constant >= 0, ">= 0 s", "0 turns instantly"),
        ("human_heading_min_speed", c.human_heading_min_speed >= 0, ">= 0 m/s", "use e.g. 0.1"),
        ("path_length", c.path_length >= 1, ">= 1", "x_p holds the speaker's last path_length positions"),
        ("sight_range", c.sight_range > 0, "> 0 m", "use e.g. 5.0"),
        ("sight_half_fov_deg", 0 < c.sight_half_fov_deg <= 180, "in (0, 180] degrees", "use e.g. 90"),
        (
            "query_range",
            c.query_range > reach,
            f"> robot_radius + human_radius = {reach:g} m",
            "use e.g. 2.0",
        ),
        ("query_cos", -1 <= c.query_cos < 1, "in [-1, 1)", "cos > 1 can never hold; use e.g. 0.5"),
        (
            "reencounter_range",
            c.reencounter_range >= c.query_range,
            f">= query_range ({c.query_range:g} m)",
            "below it a bystander re-arms inside query range and answers every step",
        ),
        (  # after query_range, which it depends on
            "human_robot_clearance",
            0 <= c.human_robot_clearance < c.query_range - reach,
            f"in [0, query_range - robot_radius - human_radius = {c.query_range - reach:g}) m",
            "a larger gap keeps every human that avoids the robot out of query range",
        ),
        ("depth_width", c.depth_width >= 1, ">= 1 pixel", "use e.g. 32"),
        ("depth_height", c.depth_height >= 1, ">= 1 pixel", "use e.g. 24"),
        (
            "depth_hfov_deg",
            0 < c.depth_hfov_deg < 180,
            "in (0, 180) degrees",
            "a pinhole camera; use e.g. 90",
        ),
        ("depth_max_range", c.depth_max_range > 0, "> 0 m", "use e.g. 5.0"),
        ("privileged_history", c.privileged_history >= 1, ">= 1", "use e.g. 20"),
        (
            "follow_band",
            0 <= lo < hi and hi > reach,
            f"(lo, hi) with 0 <= lo < hi and hi > robot_radius + human_radius = {reach:g} m",
            "e.g. (1.0, 2.0); a reversed or empty band is never reached",
        ),
        ("facing_range", c.facing_range >= 0, ">= 0 m", "use e.g. 3.0"),
        (
            "wall_collision_penalty",
            c.wall_collision_penalty <= 0,
            "<= 0",
            "a penalty is negative, e.g. -0.01",
        ),
        (
            "human_collision_penalty",
            c.human_collision_penalty <= 0,
            "<= 0",
            "a penalty is negative, e.g. -1.0",
        ),
        ("found_cos", -1 <= c.found_cos < 1, "in [-1, 1)", "cos > 1 can never hold; use e.g. 0.5"),
        (
            "episode_success_steps",
            1 <= c.episode_success_steps <= c.max_episode_steps,
            f"in [1, max_episode_steps = {c.max_episode_steps}]",
            "ES could never be reached: lower it with the horizon",
        ),
    ]
