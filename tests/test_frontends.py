"""The two front ends are one task: gymnasium `CommNavEnv.step` and `composer.Environment(CommNavTask)`
step the same episode identically (rewards, ends, every observation, every step), and both end an
episode at the task's one horizon."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from dm_control import composer  # noqa: E402

import commnav.tasks  # noqa: E402,F401
from commnav.scenes.catalog import load_scene  # noqa: E402
from commnav.scenes.geodesic import GeodesicService  # noqa: E402
from commnav.tasks.composer_task import CommNavTask  # noqa: E402
from commnav.tasks.config import TaskConfig  # noqa: E402
from commnav.tasks.world import Episode  # noqa: E402

MODES = {"obs_mode": "depth+state", "comm_mode": "structured", "privileged": True}


def gym_env(scenes_root, **overrides):
    return gym.make("CommNav-v0", scenes_root=str(scenes_root), split="all", **MODES, **overrides)


def composer_env(scenes_root, episode: Episode, cfg: TaskConfig, **env_kwargs):
    """A composer environment whose every episode is `episode` (its own compiled house)."""
    scene = load_scene(scenes_root / episode.scene)
    task = CommNavTask(scene, cfg, episodes=[episode], geodesic=GeodesicService(scene.navgrid), **MODES)
    return composer.Environment(task, strip_singleton_obs_buffer_dim=True, **env_kwargs), task


def lockstep(scenes_root, episode: Episode, actions, **overrides) -> list[dict]:
    """Step both front ends through `episode` with `actions`; assert they agree at every step; return the
    gymnasium infos (one per step, up to the end of the episode)."""
    env = gym_env(scenes_root, **overrides)
    base = env.unwrapped
    dm, task = composer_env(scenes_root, episode, base.cfg)
    obs, _ = env.reset(options={"episode": episode})
    ts = dm.reset()
    assert task.world.episode.episode_id == episode.episode_id
    compare_obs(obs, ts.observation, step=0)
    infos = []
    for t, action in enumerate(actions, start=1):
        obs, reward, terminated, truncated, info = env.step(action)
        ts = dm.step(action)
        infos.append(info)
        np.testing.assert_array_equal(task.world.robot_pose, base.world.robot_pose, err_msg=f"step {t}")
        assert ts.reward == reward, (t, ts.reward, reward, info.get("reward_terms"))
        assert ts.last() == (terminated or truncated), t
        assert ts.discount == (0.0 if terminated else 1.0), t
        compare_obs(obs, ts.observation, step=t)
        dm_info = task.last_info
        for key in ("wall_collision", "collided_human", "fail", "found", "message_received", "success"):
            assert dm_info[key] == info[key], (t, key)
        if ts.last():
            assert dm_info["episode_metrics"] == info["episode_metrics"]
            break
    env.close()
    return infos


def compare_obs(gym_obs: dict, dm_obs: dict, step: int) -> None:
    assert set(gym_obs) == set(dm_obs)
    for key, value in gym_obs.items():
        np.testing.assert_array_equal(np.asarray(dm_obs[key]), value, err_msg=f"{key} at step {step}")


def an_episode(scenes_root, seed: int) -> dict:
    env = gym.make("CommNav-v0", scenes_root=str(scenes_root), split="all", obs_mode="state")
    env.reset(seed=seed)
    ep = env.unwrapped.world.episode.to_dict()
    env.close()
    return ep


def wall_actions(steps: int, seed: int):
    """Mostly full speed ahead with slow turns: the robot runs into walls and slides along them."""
    rng = np.random.default_rng(seed)
    turn = 0.0
    for t in range(steps):
        if t % 25 == 0:
            turn = rng.uniform(-0.4, 0.4)
        yield np.array([1.0, turn]) + rng.normal(0.0, 0.05, 2)


def test_front_ends_agree_along_walls(built_scenes_root):
    infos = []
    # Episodes where dm_control's legacy stepping flagged a wall contact a step early (or moved the
    # robot differently) before the front ends shared one step path.
    for seed in (4, 6, 13):
        episode = Episode.from_dict(an_episode(built_scenes_root, seed))
        infos += lockstep(built_scenes_root, episode, list(wall_actions(250, seed)))
    # The comparison covered what differed before: wall contacts (penalty steps) and sliding.
    assert sum(i["wall_collision"] for i in infos) >= 2


def test_front_ends_agree_on_a_human_collision(built_scenes_root):
    ep = an_episode(built_scenes_root, 0)
    x, y, yaw = ep["robot_start"]
    target = ep["target_index"]
    ep["human_starts"][target] = [x + 0.75 * math.cos(yaw), y + 0.75 * math.sin(yaw), yaw + math.pi]
    ep["ignore_robot"] = [True] * len(ep["ignore_robot"])
    infos = lockstep(built_scenes_root, Episode.from_dict(ep), [np.array([1.0, 0.0])] * 30)
    assert infos[-1]["fail"] and infos[-1]["collided_target"]


def test_front_ends_agree_up_to_the_horizon(built_scenes_root):
    ep = an_episode(built_scenes_root, 2)
    rng = np.random.default_rng(3)
    actions = [rng.uniform(-1, 1, 2) for _ in range(60)]
    infos = lockstep(
        built_scenes_root,
        Episode.from_dict(ep),
        actions,
        task_overrides={"max_episode_steps": 40, "episode_success_steps": 40},
    )
    assert len(infos) == 40 and infos[-1]["episode_metrics"]["steps"] == 40


def test_readme_composer_example_truncates_at_the_horizon(built_scenes_root):
    """README "Python API": composer.Environment(env.unwrapped.task) as written, no time_limit."""
    env = gym.make(
        "CommNav-v0",
        scenes_root=str(built_scenes_root),
        split="all",
        obs_mode="state",
        task_overrides={"max_episode_steps": 30, "episode_success_steps": 30},
    )
    env.reset(seed=0)
    dm = composer.Environment(env.unwrapped.task, random_state=0, strip_singleton_obs_buffer_dim=True)
    timestep = dm.reset()
    steps = 0
    while not timestep.last():
        timestep = dm.step(np.zeros(2))
        steps += 1
        assert steps <= 30, "the composer environment ran past the task's horizon"
    assert steps == 30 and timestep.discount == 1.0  # a truncation, not a termination
    metrics = env.unwrapped.task.last_info["episode_metrics"]
    assert metrics["steps"] == 30 and metrics["S_steps"] == 30
    timestep = dm.step(np.zeros(2))  # dm_env: the step after LAST starts a new episode
    assert timestep.first()


def test_composer_refuses_legacy_stepping(built_scenes_root):
    ep = Episode.from_dict(an_episode(built_scenes_root, 0))
    dm, _ = composer_env(built_scenes_root, ep, TaskConfig())
    dm.reset()
    dm.physics.legacy_step = True
    with pytest.raises(RuntimeError, match="legacy_step"):
        dm.step(np.zeros(2))
