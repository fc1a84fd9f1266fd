"""The `asker` scripted policy (policies/asker.py): its belief, its avoidance rules, its query trigger, an
episode, and its use as the DAgger teacher."""

from __future__ import annotations

import math

import numpy as np
import pytest

from commnav.policies import asker, make_policy
from commnav.policies.asker import (
    AskerPolicy,
    PersonTracker,
    TargetBelief,
    keep_clear,
    threat,
    yield_to,
)
from commnav.policies.base import MapView
from commnav.policies.scripted import carry_along
from commnav.scenes.navgrid import NavGrid
from commnav.tasks.comm import message_layout
from commnav.tasks.config import TaskConfig


def open_grid(wall_x: float = 10.0) -> NavGrid:
    """A 0.1 m grid free on x in [-10, wall_x), |y| < 10: open space with a wall at `wall_x`."""
    free = np.zeros((200, 200), dtype=bool)
    free[:, : int(round((wall_x + 10.0) / 0.1))] = True
    return NavGrid(free, origin=(-10.0, -10.0), resolution=0.1)


def test_belief_keeps_the_freshest_sighting():
    belief = TargetBelief()
    assert belief.offer(np.array([1.0, 0.0]), seen_step=10, from_message=False)
    # An answer about an older sighting does not replace the robot's own newer one...
    assert not belief.offer(np.array([5.0, 5.0]), seen_step=8, from_message=True)
    np.testing.assert_allclose(belief.point, [1.0, 0.0])
    # ... a newer one does, and the point is to be visited again.
    belief.reached = True
    assert belief.offer(np.array([5.0, 5.0]), seen_step=12, from_message=True)
    assert belief.from_message and not belief.reached and belief.seen_step == 12


def test_carry_along_walks_the_heading_and_stops_before_a_wall():
    grid = open_grid(wall_x=2.0)
    free_walk = carry_along(open_grid(), np.array([0.0, 0.0]), np.array([0.0, 2.0]), 1.5)
    np.testing.assert_allclose(free_walk, [0.0, 1.5], atol=1e-9)
    stopped = carry_along(grid, np.array([0.0, 0.0]), np.array([1.0, 0.0]), 5.0)
    assert 1.8 <= stopped[0] < 2.0 and stopped[1] == 0.0
    np.testing.assert_allclose(carry_along(grid, np.array([0.5, 0.0]), np.zeros(2), 3.0), [0.5, 0.0])


def test_a_message_becomes_a_wall_stopped_belief():
    """An answer 'seen x_t steps ago at x_l walking along x_d' is carried x_t x walking speed (capped),
    stopped at the wall, and taken only if that sighting is newer than what the robot holds."""
    cfg = TaskConfig()
    policy = AskerPolicy(cfg)
    policy.reset(0, MapView(open_grid(wall_x=3.5), None, np.zeros(3)))
    policy.step = 100
    layout = message_layout(cfg)
    msg = np.zeros(layout.dim, dtype=np.float32)
    msg[layout["valid"]] = 1
    msg[layout["x_h"]] = 1
    msg[layout["x_t"]] = 20  # 20 steps x 0.0833 m = 1.67 m along +x from x_l
    msg[layout["x_l"]] = [0.5, 0.0, 0.0]
    msg[layout["x_d"]] = [1.0, 0.0, 0.0]
    msg[layout["speaker_pose"]] = [1.0, 0.0, 0.0]  # the speaker stands 1 m ahead of the robot
    robot = np.array([0.0, 0.0, 0.0])
    policy._read_answer(msg, robot)
    np.testing.assert_allclose(policy.belief.point, [1.5 + 20 * cfg.walking_speed * 0.1, 0.0], atol=0.11)
    assert policy.belief.seen_step == 80 and policy.belief.from_message
    msg[layout["x_t"]] = 60  # carried (capped at 2.5 m) across the wall at x = 3.5: stops before it
    policy.belief = TargetBelief()
    policy._read_answer(msg, robot)
    assert 3.3 <= policy.belief.point[0] < 3.5
    msg[layout["age"]] = 1  # not new: ignored
    policy.belief = TargetBelief()
    policy._read_answer(msg, robot)
    assert policy.belief.point is None
    msg[layout["age"]] = 0
    msg[layout["x_t"]] = asker.MESSAGE_MAX_AGE + 1  # too old to say where the target is now
    policy._read_answer(msg, robot)
    assert policy.belief.point is None


def test_the_masked_twin_reads_no_message():
    cfg = TaskConfig()
    policy, twin = make_policy("asker", cfg), make_policy("asker-masked", cfg)
    assert policy.env_spec == twin.env_spec  # the same env, queries and answers
    assert policy.env_spec.comm_mode == "structured" and policy.env_spec.privileged == {"map"}
    msg = np.ones(message_layout(cfg).dim, dtype=np.float32)
    assert not twin._message({"comm": msg}).any() and policy._message({"comm": msg}).all()


def test_threat_is_a_person_walking_into_the_robot():
    towards = np.array([-0.8, 0.0])
    assert threat(np.array([2.0, 0.0]), towards)  # head-on, 2.4 s away
    assert not threat(np.array([2.0, 0.0]), -towards)  # walking away
    assert not threat(np.array([2.0, 1.5]), towards)  # passes 1.5 m to the side
    assert not threat(np.array([5.0, 0.0]), towards)  # beyond the horizon (6 s)
    assert not threat(np.array([1.0, 0.0]), np.array([-0.1, 0.0]))  # standing (nearly) still


def test_yield_backs_away_from_a_person_ahead_and_drives_on_from_one_behind():
    grid = open_grid()
    facing_x = np.array([0.0, 0.0, 0.0])
    np.testing.assert_allclose(yield_to(facing_x, np.array([1.5, 0.2]), grid), [-1.0, 0.0])
    np.testing.assert_allclose(yield_to(facing_x, np.array([-1.5, 0.0]), grid), [1.0, 0.0])
    # A wall right behind: no backing into it (None: the caller keeps its own action).
    assert yield_to(np.array([0.0, 0.0, math.pi]), np.array([-1.5, 0.0]), open_grid(0.2)) is None


def test_keep_clear_never_closes_on_a_person():
    robot = np.array([0.0, 0.0, 0.0])
    ahead, behind, beside = [np.array([0.9, 0.0])], [np.array([-0.9, 0.0])], [np.array([0.0, 0.9])]
    assert keep_clear(np.array([1.0, 0.3]), robot, ahead)[0] == 0.0
    assert keep_clear(np.array([-1.0, 0.3]), robot, ahead)[0] == -1.0  # backing away is fine
    assert keep_clear(np.array([-1.0, 0.0]), robot, behind)[0] == 0.0
    assert keep_clear(np.array([1.0, 0.0]), robot, beside)[0] == 1.0
    assert keep_clear(np.array([1.0, 0.0]), robot, [np.array([3.0, 0.0])])[0] == 1.0


def test_tracker_estimates_velocity_and_predicts():
    tracker = PersonTracker(2, dt=0.1)
    robot = np.array([0.0, 0.0, 0.0])
    for step in range(1, 9):  # walking +x at 0.8 m/s, seen every step
        rows = np.array([[1, 2.0 + 0.08 * step, 0.0, 0.0, 0], [0, 0, 0, 0, 0]], dtype=np.float32)
        tracker.update(step, rows, robot)
    assert tracker.vel[0, 0] == pytest.approx(0.8, rel=0.02) and tracker.known(8) == [0]
    assert tracker.predicted(0, 10)[0] == pytest.approx(2.64 + 0.16, abs=0.01)  # 2 steps on
    assert tracker.known(8 + asker.TRACK_MEMORY + 1) == []


def test_query_trigger_asks_a_known_bystander_once_the_target_is_lost():
    """Lost for ASK_AFTER_LOST steps, a tracked bystander not asked since the robot left it is the one to
    ask; standing close in front of it counts as asked until the robot is farther than reencounter_range."""
    policy = AskerPolicy(TaskConfig())
    policy.reset(0, MapView(open_grid(), None, np.zeros(3)))
    policy.tracker = PersonTracker(2, 0.1)
    policy.step = 50
    robot = np.array([0.0, 0.0, 0.0])
    rows = np.array([[1, 4.0, 0.0, 4.0, 0], [0, 0, 0, 0, 0]], dtype=np.float32)
    policy.tracker.update(50, rows, robot)
    policy.target_index = 1
    policy.lost_steps = asker.ASK_AFTER_LOST - 1
    assert policy._whom_to_ask() is None  # not lost long enough
    policy.lost_steps = asker.ASK_AFTER_LOST
    assert policy._whom_to_ask() == 0
    close = np.array([[1, 1.2, 0.0, 1.2, 0], [0, 0, 0, 0, 0]], dtype=np.float32)
    policy.tracker.update(51, close, robot)
    policy.step = 51
    policy._update_asked(close, robot)
    assert policy._whom_to_ask() is None  # asked: the env would not answer again
    policy.step = 52
    far_robot = np.array([-5.0, 0.0, 0.0])
    policy.tracker.update(52, np.zeros((2, 5), dtype=np.float32), far_robot)
    policy._update_asked(np.zeros((2, 5), dtype=np.float32), far_robot)
    assert policy._whom_to_ask() == 0  # left it: may ask again
    policy.belief.offer(np.array([3.0, 3.0]), seen_step=52, from_message=True)
    assert policy._whom_to_ask() is None  # an answer since the loss: look there first


def test_asker_runs_an_episode_and_asks(built_scenes_root):
    from commnav.eval.api import make_eval_env, make_eval_policy, reset_policy
    from commnav.tasks.episodes import build_episode_set_file, load_episode_set

    path = built_scenes_root / "asker_episodes.json"
    build_episode_set_file(
        split="test", count=1, num_humans=2, seed=0, scenes_root=built_scenes_root, out=path
    )
    episode = load_episode_set(path)["episodes"][0]
    config = {"task": TaskConfig().to_dict(), "comm_mode": "structured", "mask": []}
    env = make_eval_env(config, str(built_scenes_root), "asker")
    agent = make_eval_policy("asker", env)
    obs, info = env.reset(seed=0, options={"episode": episode})
    reset_policy(agent, env, 0)
    for _ in range(300):
        action = agent.act(obs, info)
        assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    assert agent.step == env.world.step_count and agent.tracker is not None
    env.close()


def test_asker_is_a_dagger_teacher(built_scenes_root):
    from commnav.policies.dagger import TeacherWrapper, TrainEnvSpec

    spec = TrainEnvSpec(
        obs_mode="scan",
        comm_mode="structured",
        privileged=False,
        teacher="asker",
        scenes_root=str(built_scenes_root),
    )
    env = spec()
    assert isinstance(env, TeacherWrapper) and env.needs_comm
    obs, info = env.reset(seed=1)
    for _ in range(40):
        label = info["teacher_action"]
        assert label.shape == (2,) and np.all(np.abs(label) <= 1.0)
        obs, _, te, tr, info = env.step(label)
        if te or tr:
            break
    env.close()


def test_one_dagger_iteration_with_the_asker_teacher(built_scenes_root, tmp_path):
    """The student (here `ddppo`, scan only) imitates the asker for one iteration: labels come back and a
    checkpoint is written. The teacher is named in the env factory (TrainEnvSpec.teacher)."""
    from commnav.policies.checkpoint import load_checkpoint
    from commnav.policies.dagger import DAggerArgs, TrainEnvSpec, run_dagger
    from commnav.policies.distributed import Dist
    from commnav.policies.nets import NetConfig, build_actor_critic, obs_keys

    spec = TrainEnvSpec(
        obs_mode="scan",
        comm_mode="structured",
        privileged=False,
        teacher="asker",
        scenes_root=str(built_scenes_root),
    )
    probe = TrainEnvSpec(
        obs_mode="scan", comm_mode="structured", privileged=False, scenes_root=str(built_scenes_root)
    )()
    small = NetConfig(hidden=32, embed=32)
    spaces = {k: probe.observation_space[k] for k in obs_keys("ddppo", small)}
    probe.close()
    model = build_actor_critic("ddppo", spaces, small)
    args = DAggerArgs(steps=2 * 8, rollout=8, replay=1, epochs=1, save_every=1)
    run_dagger(args, model, [spec] * 2, tmp_path, Dist(), None, workers=1, meta={"policy": "ddppo"})
    ck = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ck["train"]["done"] and ck["train"]["env_steps"] == 16
