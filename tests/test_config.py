"""TaskConfig validation (tasks/config.py): every field is checked, each error is one line naming the
field, the rule and the fix; the env and the composer task refuse a bad config before any work."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import pytest

from commnav.tasks.config import TaskConfig

FIELDS = [f.name for f in dataclasses.fields(TaskConfig)]

#: One nonsense value per field (the first class of error each field can have).
BAD_VALUE = {
    "control_timestep": 0.0,
    "physics_timestep": -0.01,
    "max_episode_steps": 0,
    "max_linear_per_step": -0.05,
    "max_angular_per_step": 0.0,
    "robot_radius": 0.4,
    "camera_height": 0.5,
    "num_humans": 0,
    "human_radius": 0.2,
    "human_speed": 0.0,
    "human_speed_scale": 100.0,
    "ignore_robot_prob": 1.5,
    "orca_neighbor_dist": -1.0,
    "orca_max_neighbors": 0,
    "orca_time_horizon": 0.0,
    "orca_time_horizon_obst": -0.5,
    "human_robot_clearance": -0.1,
    "waypoint_tolerance": 0.0,
    "human_goal_min_distance": -2.0,
    "human_stuck_time": 0.0,
    "human_yaw_time_constant": -0.3,
    "human_heading_min_speed": -0.1,
    "path_length": 0,
    "sight_range": -5.0,
    "sight_half_fov_deg": 200.0,
    "query_range": 0.0,
    "query_cos": 1.5,
    "reencounter_range": 1.0,
    "depth_width": 0,
    "depth_height": -24,
    "depth_hfov_deg": 180.0,
    "depth_max_range": 0.0,
    "privileged_history": 0,
    "slack_reward": math.nan,
    "follow_band": (2.0, 1.0),
    "band_reward": math.inf,
    "facing_range": -3.0,
    "facing_coef": "3",
    "wall_collision_penalty": 0.01,
    "human_collision_penalty": 1.0,
    "success_reward": None,
    "end_on_success": 1,
    "found_cos": 1.0,
    "episode_success_steps": 2000,
    "extras": [],
}


def test_every_field_has_a_nonsense_value_here():
    assert sorted(BAD_VALUE) == sorted(FIELDS)


def test_defaults_and_a_json_round_trip_are_valid():
    TaskConfig().validate()
    back = TaskConfig.from_overrides(**json.loads(json.dumps(TaskConfig().to_dict())))
    assert back == TaskConfig() and back.follow_band == (1.0, 2.0)


def _error(**overrides) -> str:
    with pytest.raises(ValueError) as info:
        TaskConfig.from_overrides(**overrides)
    text = str(info.value)
    assert "\n" not in text and ": " in text  # one line: the problem, then the fix
    return text


@pytest.mark.parametrize("name", FIELDS)
def test_every_field_is_validated(name):
    assert _error(**{name: BAD_VALUE[name]}).startswith(f"{name} must be ")


# One parametrised test per class of error.
@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"num_humans": 2.0}, "num_humans must be a whole number"),
        ({"path_length": True}, "path_length must be a whole number"),
        ({"sight_range": "5"}, "sight_range must be a finite number"),
        ({"query_range": math.inf}, "query_range must be a finite number"),
        ({"end_on_success": "yes"}, "end_on_success must be true or false"),
        ({"follow_band": (1.0,)}, "follow_band must be two finite numbers"),
        ({"extras": None}, "extras must be a dict"),
    ],
)
def test_wrong_types(overrides, match):
    assert match in _error(**overrides)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"sight_range": -5.0}, r"sight_range must be > 0 m \(got -5.0\)"),
        ({"depth_width": 0}, "depth_width must be >= 1 pixel"),
        ({"depth_height": 0}, "depth_height must be >= 1 pixel"),
        ({"max_linear_per_step": -0.05}, r"max_linear_per_step must be in \(0, 0.2\] m"),
        ({"control_timestep": -0.1}, "control_timestep must be > 0 s"),
        ({"max_episode_steps": -3}, "max_episode_steps must be >= 1"),
    ],
)
def test_non_positive_values(overrides, match):
    assert re.search(match, _error(**overrides))


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"ignore_robot_prob": 1.5}, r"ignore_robot_prob must be a probability in \[0, 1\]"),
        ({"ignore_robot_prob": -0.1}, r"ignore_robot_prob must be a probability"),
        ({"query_cos": 1.0}, r"query_cos must be in \[-1, 1\)"),
        ({"found_cos": -2.0}, r"found_cos must be in \[-1, 1\)"),
        ({"sight_half_fov_deg": 0.0}, r"sight_half_fov_deg must be in \(0, 180\]"),
        ({"depth_hfov_deg": 180.0}, r"depth_hfov_deg must be in \(0, 180\) degrees"),
    ],
)
def test_probabilities_cosines_and_angles(overrides, match):
    assert re.search(match, _error(**overrides))


@pytest.mark.parametrize(
    "overrides, match",
    [
        # What the actuators can deliver: ctrlrange 2 m/s (rad/s) x 0.1 s.
        ({"max_linear_per_step": 0.5}, r"max_linear_per_step must be in \(0, 0.2\] m .*actuator clips it"),
        ({"max_angular_per_step": 0.3}, r"max_angular_per_step must be in \(0, 0.2\] rad"),
        # A human may move at most its radius (0.3 m) per 0.1 s step: 3 m/s, x3.6 the default walk.
        ({"human_speed_scale": 100.0}, r"human_speed_scale must be in \(0, 3.6\] \(at most 3 m/s"),
        ({"human_speed_scale": 0.0}, r"human_speed_scale must be in \(0, 3.6\]"),
        ({"human_speed": 4.0}, r"human_speed_scale must be in \(0, 0.75\]"),
        ({"robot_radius": 0.3}, "robot_radius must be 0.25 .*scene geometry"),
        ({"human_radius": 0.25}, "human_radius must be 0.3 .*scene geometry"),
        ({"camera_height": 1.0}, "camera_height must be 1.2 .*scene geometry"),
    ],
)
def test_beyond_the_physics_and_the_scene(overrides, match):
    assert re.search(match, _error(**overrides))


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"reencounter_range": 1.5}, r"reencounter_range must be >= query_range \(2 m\).*answers every step"),
        ({"query_range": 3.5}, r"reencounter_range must be >= query_range \(3.5 m\)"),
        (
            {"episode_success_steps": 1501},
            r"episode_success_steps must be in \[1, max_episode_steps = 1500\]",
        ),
        ({"max_episode_steps": 300}, r"episode_success_steps must be in \[1, max_episode_steps = 300\]"),
        ({"follow_band": (2.0, 1.0)}, "follow_band must be .* 0 <= lo < hi"),
        ({"follow_band": (1.0, 1.0)}, "follow_band must be"),
        ({"follow_band": (0.0, 0.5)}, r"hi > robot_radius \+ human_radius = 0.55 m"),
        ({"physics_timestep": 0.2}, r"physics_timestep must be in \(0, control_timestep\]"),
        ({"physics_timestep": 0.03}, "not a multiple of physics_timestep"),
        ({"human_robot_clearance": 1.5}, r"human_robot_clearance must be in \[0, .*out of query range"),
        (
            {"query_range": 0.5, "reencounter_range": 3.0},
            r"query_range must be > robot_radius \+ human_radius",
        ),
        ({"wall_collision_penalty": 0.01}, "wall_collision_penalty must be <= 0"),
    ],
)
def test_inconsistent_fields(overrides, match):
    assert re.search(match, _error(**overrides))


def test_short_horizon_with_a_matching_success_length_is_fine():
    cfg = TaskConfig.from_overrides(max_episode_steps=30, episode_success_steps=30)
    assert cfg.max_episode_steps == 30


def test_env_and_task_constructors_refuse_a_bad_config(tmp_path):
    from commnav.tasks.composer_task import CommNavTask
    from commnav.tasks.env import CommNavEnv

    with pytest.raises(ValueError, match="sight_range must be > 0"):
        CommNavEnv(scenes_root=tmp_path, task_overrides={"sight_range": -5.0})
    with pytest.raises(ValueError, match="ignore_robot_prob must be a probability"):
        CommNavEnv(scenes_root=tmp_path, ignore_robot_prob=1.5)
    with pytest.raises(ValueError, match="reencounter_range must be >= query_range"):
        CommNavTask(None, TaskConfig(reencounter_range=1.0))  # validated before the scene is read


def test_a_config_object_is_validated_when_built():
    """Review finding R7: `TaskConfig(...)` itself (not only from_overrides and the entry points) rejects
    nonsense, so a library user holding a config can never run with it."""
    with pytest.raises(ValueError, match="sight_range"):
        TaskConfig(sight_range=-5)
    with pytest.raises(ValueError, match="follow_band"):
        dataclasses.replace(TaskConfig(), follow_band=(2.0, 1.0))
