"""The CommNav task through both front ends: gymnasium (ManiSkill-style) and dm_env (composer)."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import unittest

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import commnav.tasks  # noqa: E402,F401
from commnav.tasks.config import TaskConfig  # noqa: E402
from commnav.tasks.env import CommNavEnv  # noqa: E402
from commnav.tasks.metrics import EPISODE_LOG_KEYS  # noqa: E402
from commnav.tasks.world import Episode  # noqa: E402


@pytest.fixture(scope="module")
def scenes_root(built_scenes_root):
    return built_scenes_root


def make(scenes_root, **kw):
    kw.setdefault("split", "all")
    return gym.make("CommNav-v0", scenes_root=str(scenes_root), **kw)


def rollout(env, steps, seed=0, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    trace = []
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
        w = env.unwrapped.world
        trace.append(np.concatenate([w.robot_pose, w.crowd.positions.ravel(), [reward]]))
        if term or trunc:
            obs, _ = env.reset()
    return np.array(trace)


def test_gymnasium_env_checker_passes(scenes_root):
    from gymnasium.utils.env_checker import check_env

    for obs_mode in ("depth", "state"):
        env = make(scenes_root, obs_mode=obs_mode)
        check_env(env.unwrapped, skip_render_check=True)
        env.close()


def test_social_nav_variant_has_one_human_and_no_comm(scenes_root):
    env = gym.make("SocialNav-v0", scenes_root=str(scenes_root), split="all", obs_mode="state")
    obs, _ = env.reset(seed=0)
    assert env.unwrapped.world.num_humans == 1
    assert "comm" not in obs and obs["humans"].shape == (1, 5)


def test_dm_env_conformance(scenes_root):
    """dm_env's own conformance mixin, run on composer.Environment(CommNavTask)."""
    from dm_control import composer
    from dm_env import test_utils

    env = make(scenes_root, obs_mode="state").unwrapped
    task = env.task

    class Conformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
        def make_object_under_test(self):
            return composer.Environment(
                task, time_limit=5.0, recompile_mjcf_every_episode=False, strip_singleton_obs_buffer_dim=True
            )

        def make_action_sequence(self):
            rng = np.random.default_rng(0)
            for _ in range(60):
                yield rng.uniform(-1, 1, 2)

    suite = unittest.defaultTestLoader.loadTestsFromTestCase(Conformance)
    result = unittest.TextTestRunner(stream=io.StringIO()).run(suite)
    assert result.wasSuccessful(), [str(e[1])[-1500:] for e in result.failures + result.errors]
    assert result.testsRun >= 4
    case = Conformance("test_reset")
    case.setUp()
    dm = case.object_under_test
    timestep = dm.reset()
    assert set(timestep.observation) >= {"gps_compass", "humans", "comm"}
    timestep = dm.step(np.zeros(2))
    assert timestep.reward is not None and np.isfinite(timestep.reward)


def test_same_seed_same_trajectory(scenes_root):
    a = rollout(make(scenes_root, obs_mode="state"), 200, seed=3)
    b = rollout(make(scenes_root, obs_mode="state"), 200, seed=3)
    c = rollout(make(scenes_root, obs_mode="state"), 200, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_fixed_episode_is_reproduced_exactly(scenes_root):
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    episode = env.world.episode.to_dict()
    first = rollout_fixed(env, episode)
    env.reset(seed=99)  # a different random episode in between
    second = rollout_fixed(env, episode)
    np.testing.assert_array_equal(first, second)


def rollout_fixed(env, episode, steps=120):
    env.reset(seed=5, options={"episode": episode})
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 2))
        out.append(np.concatenate([env.world.robot_pose, env.world.crowd.positions.ravel()]))
    return np.array(out)


def test_final_info_has_every_metric(scenes_root):
    for env in (
        make(
            scenes_root,
            obs_mode="state",
            task_overrides={"max_episode_steps": 30, "episode_success_steps": 30},
        ),
        make(
            scenes_root, obs_mode="state", max_episode_steps=30, task_overrides={"episode_success_steps": 30}
        ),
    ):  # gym.make(max_episode_steps=30) sets the task horizon
        env.reset(seed=0)
        for _ in range(30):
            _, _, term, trunc, info = env.step(np.zeros(2))
            if term or trunc:
                break
        assert term or trunc
    metrics = info["episode_metrics"]
    for key in (
        "S",
        "S_steps",
        "SPS",
        "F",
        "CR",
        "CR_T",
        "ES",
        "oracle_min_steps",
        "messages",
        "any_message",
        "identified",
        "comm_error_mean",
        "steps",
    ):
        assert key in metrics


def test_collision_with_a_human_ends_the_episode_with_penalty(scenes_root):
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    w = env.world
    ep = w.episode.to_dict()
    # Start a bystander-free episode with the target standing right in front of the robot.
    x, y, yaw = ep["robot_start"]
    target = ep["target_index"]
    ep["human_starts"][target] = [x + 0.62 * np.cos(yaw), y + 0.62 * np.sin(yaw), 0.0]
    env.reset(options={"episode": Episode.from_dict(ep)})
    for _ in range(20):
        _, reward, term, _, info = env.step(np.array([1.0, 0.0]))
        if term:
            break
    assert term and info["fail"] and info["collided_target"]
    assert reward <= TaskConfig().human_collision_penalty + 3.0 + 2.0  # penalty dominates the step
    assert info["episode_metrics"]["CR"] and info["episode_metrics"]["CR_T"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"obs_mode": "rgbd"}, "unknown obs_mode"),
        ({"reward_mode": "shaped"}, "unknown reward_mode"),
        ({"comm_mode": "telepathy"}, "unknown comm_mode"),
        ({"depth_backend": "lidar"}, "unknown depth_backend"),
        ({"num_humans": 0}, "num_humans must be >= 1"),
        ({"mask": "x_q"}, "x_q"),
    ],
)
def test_bad_configuration_is_a_clear_error(scenes_root, kwargs, message):
    with pytest.raises(ValueError, match=message):
        CommNavEnv(scenes_root=scenes_root, split="all", **kwargs)


def test_missing_scene_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="commnav scenes build"):
        CommNavEnv(scenes_root=tmp_path / "nowhere")


def test_language_mode_delivers_an_utterance(scenes_root):
    env = make(scenes_root, obs_mode="state", comm_mode="language").unwrapped
    env.reset(seed=0)
    assert isinstance(env.observation_space["comm"], gym.spaces.Text)
    w = env.world
    bystander = next(k for k in range(w.num_humans) if k != w.episode.target_index)
    w.last_message = w.comm.message(bystander)
    w.last_message_step = w.step_count
    w.last_message_robot_pose = w.robot_pose
    obs = env.task.obs_builder.build()
    assert isinstance(obs["comm"], str) and len(obs["comm"]) > 10
    assert obs["comm_meta"][0] == 1.0
    assert env.observation_space["comm"].contains(obs["comm"])


def test_depth_backends_agree_on_a_house(scenes_root):
    ray = make(scenes_root, obs_mode="depth", depth_backend="raycast").unwrapped
    try:
        gl = make(scenes_root, obs_mode="depth", depth_backend="gl").unwrapped
    except RuntimeError as e:  # no GL context on this machine
        pytest.skip(f"no GL context: {e}")
    for seed in (0, 1):
        a, _ = ray.reset(seed=seed)
        b, _ = gl.reset(seed=seed)
        assert np.abs(a["depth"] - b["depth"]).mean() < 0.02
        human_a, human_b = a["detector"] > 0, b["detector"] > 0
        union = (human_a | human_b).sum()
        if union:
            assert (human_a & human_b).sum() / union > 0.8


def test_ignore_robot_probability_over_many_episodes(scenes_root):
    from commnav.scenes.catalog import load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.episodes import sample_episode

    name = sorted(p.name for p in scenes_root.iterdir() if (p / "meta.json").exists())[0]
    scene = load_scene(scenes_root / name)
    geo = GeodesicService(scene.navgrid)
    rng = np.random.default_rng(0)
    cfg = TaskConfig(num_humans=3)
    flags = [f for i in range(300) for f in sample_episode(scene, geo, 3, rng, cfg, str(i)).ignore_robot]
    p = np.mean(flags)
    assert abs(p - 0.25) < 3 * np.sqrt(0.25 * 0.75 / len(flags))


# --- golden trajectory: guards bit-exact behaviour (and determinism) across performance work ----------
#: sha256 of `golden_digest` on the conftest houses. A change that alters behaviour on purpose must say so
#: and update these (print them with `python -c "from tests.test_env import print_golden; print_golden()"`).
#: Last updated when a human blocked by the robot started keeping its goals on its side (docs/TASK.md §4).
GOLDEN = {
    "depth+state": "b1c816fd64b9e4fe08a7c5e7f3379aab73240b145e4b191dc803f5177a8446e2",
    "language": "e19166bd2fb292d440b2a200f035d9ce46fc653d406dc266a1a22be13aecc060",
}
GOLDEN_KWARGS = {
    "depth+state": {"obs_mode": "depth+state", "privileged": True},
    "language": {"obs_mode": "state", "comm_mode": "language"},
}


def golden_digest(scenes_root, episodes=3, steps=150, **kwargs) -> str:
    """sha256 over a fixed rollout: poses, rewards, every observation, the per-step info, final metrics.

    Actions: seeded noise for 10 steps out of 50, else walking up to a bystander (first 100 steps of an
    episode) and then to the target along the geodesic path, so queries, messages, identification,
    "found" and wall contacts all happen.
    """
    env = make(scenes_root, **kwargs).unwrapped
    h = hashlib.sha256()
    rng = np.random.default_rng(123)
    for ep in range(episodes):
        env.reset(seed=1000 + ep)
        for t in range(steps):
            w = env.world
            action = noise = rng.uniform(-1, 1, 2)
            if t % 50 >= 10:
                target = w.episode.target_index
                k = target if t >= 100 else next(i for i in range(w.num_humans) if i != target)
                x, y, yaw = w.robot_pose
                path = w.geodesic.path(np.array([x, y]), w.crowd.positions[k])
                wx, wy = path[1] if len(path) > 1 else path[0]
                err = (math.atan2(wy - y, wx - x) - yaw + math.pi) % (2 * math.pi) - math.pi
                action = np.clip([float(abs(err) < 0.5), 3.0 * err] + 0.2 * noise, -1, 1)
            oracle_open = not env.task.episode_metrics.oracle.reached
            obs, reward, term, trunc, info = env.step(action)
            for a in (w.robot_pose, w.crowd.positions, w.crowd.yaws, reward):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
            for k in sorted(obs):
                v = obs[k]
                h.update(
                    k.encode() + (v.encode() if isinstance(v, str) else np.ascontiguousarray(v).tobytes())
                )
            keys = [
                "geodesic",
                "facing_cos",
                "found",
                "collided_human",
                "wall_collision",
                "message_received",
                "target_identified",
                "success",
                "fail",
                "found_steps",
                "comm_error",
            ]
            if oracle_open:  # only needed, hence only computed, until the oracle minimum is known
                keys.append("oracle_distance")
            h.update(repr([info[k] for k in keys]).encode())
            if term or trunc:
                # The metrics GOLDEN was recorded with: the episode log (docs/TASK.md §9) came later
                # and is tested in tests/test_metrics.py.
                metrics = {k: v for k, v in info["episode_metrics"].items() if k not in EPISODE_LOG_KEYS}
                h.update(json.dumps(metrics, sort_keys=True).encode())
                break
    env.close()
    return h.hexdigest()


def print_golden():
    import tempfile
    from pathlib import Path

    from commnav.scenes.catalog import build_scenes

    with tempfile.TemporaryDirectory() as root:
        build_scenes(root, split="all", count=1, seed=0, workers=1, progress=False)
        for name, kwargs in GOLDEN_KWARGS.items():
            print(name, golden_digest(Path(root), **kwargs))


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_trajectory_is_unchanged(scenes_root, name):
    assert golden_digest(scenes_root, **GOLDEN_KWARGS[name]) == GOLDEN[name], (
        "the fixed rollout changed: an intended behaviour change must say so and update GOLDEN "
        "(print_golden()); otherwise an optimisation changed results"
    )


def test_privileged_history_holds_the_last_poses_oldest_first(scenes_root):
    env = make(scenes_root, obs_mode="state", privileged=True).unwrapped
    env.reset(seed=2)
    w = env.world
    poses = []
    for _ in range(25):
        env.step(np.array([0.3, 0.2]))
        poses.append(np.concatenate([w.crowd.positions, w.crowd.yaws[:, None]], axis=1))
    history = w.human_history
    n = env.cfg.privileged_history
    np.testing.assert_array_equal(history, np.stack(poses[-n:], axis=1))
    obs = env.task.obs_builder.build()
    from commnav.tasks.observations import relative_pose

    np.testing.assert_array_equal(
        obs["humans_history"], relative_pose(history, w.robot_pose).astype(np.float32)
    )


def test_oracle_distance_is_computed_until_the_oracle_minimum_is_known(scenes_root):
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    field = env.world.start_field
    for _ in range(400):
        reached_before = env.task.episode_metrics.oracle.reached
        _, _, term, trunc, info = env.step(np.array([1.0, 0.1]))
        if reached_before:
            assert math.isnan(info["oracle_distance"])
        else:
            assert info["oracle_distance"] == field(env.world.target_xy)
        if term or trunc:
            break
    assert env.task.episode_metrics.oracle.reached or term


# --- one horizon: the task's max_episode_steps ends episodes in gym.make, the composer task and metrics --
def still_episode(env, seed: int) -> dict:
    """A random episode of `env` in which no human walks into the robot (all of them avoid it)."""
    env.reset(seed=seed)
    ep = env.unwrapped.world.episode.to_dict()
    ep["ignore_robot"] = [False] * len(ep["ignore_robot"])
    return ep


def run_still(env, episode: dict, limit: int):
    env.reset(options={"episode": episode})
    for t in range(1, limit + 1):
        _, _, term, trunc, info = env.step(np.zeros(2))
        if term or trunc:
            return t, term, trunc, info
    return limit, False, False, info


def test_task_horizon_override_moves_the_time_limit_and_the_metrics(scenes_root):
    horizon = 1540  # beyond the default 1500, where the registered TimeLimit used to cut
    env = make(scenes_root, obs_mode="state", task_overrides={"max_episode_steps": horizon})
    assert env.spec.max_episode_steps == horizon
    t, term, trunc, info = run_still(env, still_episode(env, 0), horizon + 5)
    assert (t, term, trunc) == (horizon, False, True)
    metrics = info["episode_metrics"]
    assert metrics["steps"] == horizon
    m = metrics["oracle_min_steps"]
    assert metrics["F"] == pytest.approx(metrics["found_steps"] / (horizon - m))
    assert metrics["S"] or metrics["S_steps"] == horizon


def test_gym_make_max_episode_steps_sets_the_task_horizon(scenes_root):
    short = {"episode_success_steps": 20}  # ES must stay reachable within the horizon
    env = make(scenes_root, obs_mode="state", max_episode_steps=25, task_overrides=short)
    assert env.unwrapped.cfg.max_episode_steps == 25 and env.spec.max_episode_steps == 25
    t, term, trunc, info = run_still(env, still_episode(env, 1), 40)
    assert (t, term, trunc) == (25, False, True)
    assert info["episode_metrics"]["steps"] == 25
    assert info["episode_metrics"]["S"] or info["episode_metrics"]["S_steps"] == 25  # not 1500
    # -1: gymnasium's "no TimeLimit"; the task keeps its own horizon.
    assert make(scenes_root, obs_mode="state", max_episode_steps=-1).unwrapped.cfg.max_episode_steps == 1500
    # The same number twice is fine; two different numbers are a clear error.
    both = {"max_episode_steps": 30, **short}
    same = make(scenes_root, obs_mode="state", max_episode_steps=30, task_overrides=both)
    assert same.unwrapped.cfg.max_episode_steps == 30
    with pytest.raises(ValueError, match="contradicts the task's max_episode_steps 30"):
        make(scenes_root, obs_mode="state", max_episode_steps=25, task_overrides=both)
    # A horizon the rest of the config cannot live with is the config's own one-line error.
    with pytest.raises(ValueError, match=r"gym.make\(max_episode_steps=25\).*episode_success_steps"):
        make(scenes_root, obs_mode="state", max_episode_steps=25)


# --- robot motion (docs/TASK.md §3): exact per control step, walls stop it and it slides along them -----
STEP = TaskConfig().max_linear_per_step


def quiet_episode(env, robot_start, seed=0) -> Episode:
    """An episode of the current house with the robot at `robot_start` and every human at least 3 m away,
    avoiding the robot (none walks into it)."""
    env.reset(seed=seed)
    w = env.world
    ep = w.episode.to_dict()
    ep["robot_start"] = list(robot_start)
    rng = np.random.default_rng(seed)
    starts = []
    while len(starts) < w.num_humans:
        p = w.scene.navgrid.sample_free(rng, 1)[0]
        far = np.hypot(*(p - np.asarray(robot_start[:2]))) > 3.0
        if far and all(np.hypot(*(p - np.asarray(q[:2]))) > 1.0 for q in starts):
            starts.append([float(p[0]), float(p[1]), 0.0])
    ep["human_starts"] = starts
    ep["ignore_robot"] = [False] * w.num_humans
    return Episode.from_dict(ep)


def test_a_full_command_moves_exactly_one_twelfth_per_step(scenes_root):
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    env.reset(options={"episode": quiet_episode(env, env.world.episode.robot_start)})
    w = env.world

    def move(action):
        before = w.robot_pose
        env.step(np.array(action))
        after = w.robot_pose
        heading = np.array([math.cos(before[2]), math.sin(before[2])])
        d = after[:2] - before[:2]
        return float(d @ heading), float(d @ [-heading[1], heading[0]]), float(after[2] - before[2])

    # From rest: the first step already moves the full 1/12 m (the old servo moved 0.048 m).
    ahead, side, turn = move([1.0, 0.0])
    assert ahead == pytest.approx(STEP, abs=1e-6) and abs(side) < 1e-9 and abs(turn) < 1e-9
    ahead, _, _ = move([1.0, 0.0])
    assert ahead == pytest.approx(STEP, abs=1e-6)
    # Reversing at once moves the full 1/12 m back (the servo gave -0.013 m).
    ahead, side, _ = move([-1.0, 0.0])
    assert ahead == pytest.approx(-STEP, abs=1e-6) and abs(side) < 1e-9
    # A full turn turns 1/12 rad, in place (up to the few-micrometre centre-of-mass wobble).
    ahead, side, turn = move([0.0, 1.0])
    assert turn == pytest.approx(TaskConfig().max_angular_per_step, abs=1e-9)
    assert math.hypot(ahead, side) < 1e-5
    ahead, _, turn = move([0.5, -0.5])
    assert turn == pytest.approx(-0.5 * TaskConfig().max_angular_per_step, abs=1e-9)
    assert ahead == pytest.approx(0.5 * STEP, rel=1e-3)  # a slight arc


def wall_run_up(scene):
    """A long wall and a free start 0.45 m from its face, midway, heading 45 degrees into it: (start pose,
    wall face coordinate, axis along the wall, sign of the wall normal pointing at the robot)."""
    for box in sorted(scene.boxes, key=lambda b: -max(b["size"][:2])):
        if box["kind"] != "wall" or max(box["size"][:2]) < 1.5:
            continue
        along = 0 if box["size"][0] > box["size"][1] else 1
        across = 1 - along
        for side in (1.0, -1.0):
            face = box["pos"][across] + side * box["size"][across]
            start = np.array(box["pos"][:2], dtype=float)
            start[along] -= 0.8
            start[across] = face + side * 0.45
            ahead = start.copy()
            ahead[along] += 1.6
            ahead[across] = face + side * 0.3
            if scene.navgrid.is_free(start[None])[0] and scene.navgrid.segment_free(start, ahead):
                direction = np.zeros(2)
                direction[along], direction[across] = 1.0, -side
                yaw = math.atan2(direction[1], direction[0])
                return (float(start[0]), float(start[1]), yaw), face, along, side
    raise AssertionError("no long free wall in the test house")


def test_walls_stop_the_robot_and_it_slides_along_them(scenes_root):
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    start, face, along, side = wall_run_up(env.task.scene)
    env.reset(options={"episode": quiet_episode(env, start)})
    w = env.world
    across = 1 - along
    radius = TaskConfig().robot_radius
    contacts, slides = [], []
    for _ in range(14):
        before = w.robot_pose
        _, reward, term, _, info = env.step(np.array([1.0, 0.0]))
        after = w.robot_pose
        assert not term
        contacts.append(info["wall_collision"])
        gap = side * (after[across] - face) - radius
        assert gap > -0.03, f"the robot went {-gap:.3f} m into the wall"
        if w.step_wall_contact:
            slides.append(after[along] - before[along])
    # Contact is flagged (once: a new collision) and the robot keeps sliding along the wall at about
    # the along-wall part of its velocity, cos(45 deg) x 1/12 m per step.
    assert sum(contacts) == 1
    assert len(slides) >= 5
    assert np.all(np.array(slides[1:]) > 0.8 * STEP * math.cos(math.pi / 4))
    assert abs(math.remainder(w.robot_pose[2] - start[2], 2 * math.pi)) < 1e-9  # contacts do not turn it


def final_state_touches_a_human(world) -> bool:
    """Independently of the task: does the state a step ends in have a robot-human contact?"""
    import mujoco

    data = mujoco.MjData(world.model)
    data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = (
        world.data.qpos,
        world.data.mocap_pos,
        world.data.mocap_quat,
    )
    mujoco.mj_kinematics(world.model, data)
    mujoco.mj_collision(world.model, data)
    geoms = data.contact.geom[: data.ncon]
    robot = world.geom_is_robot[geoms]
    other = np.where(robot[:, 0], geoms[:, 1], geoms[:, 0])[robot.any(axis=1)]
    return bool((world.geom_human[other] >= 0).any())


def test_a_touch_counts_in_the_step_that_made_it(scenes_root):
    """A contact in the state a step ends in is that step's collision (not the next one's, after the
    humans moved): drive into a human from several distances, so the touch falls on every substep."""
    env = make(scenes_root, obs_mode="state").unwrapped
    env.reset(seed=0)
    base = env.world.episode.to_dict()
    x, y, yaw = base["robot_start"]
    target = base["target_index"]
    checked = 0
    for gap in np.linspace(0.60, 0.70, 11):
        ep = json.loads(json.dumps(base))
        ep["human_starts"][target] = [x + gap * math.cos(yaw), y + gap * math.sin(yaw), yaw]
        ep["ignore_robot"] = [True] * len(ep["ignore_robot"])
        env.reset(options={"episode": Episode.from_dict(ep)})
        for _ in range(10):
            _, _, term, _, info = env.step(np.array([1.0, 0.0]))
            if final_state_touches_a_human(env.world):
                assert info["fail"], f"gap {gap:.2f}: the step ended touching a human but no collision"
                checked += 1
            if term:
                break
    assert checked >= 5


# --- EnvSpec: one value for the env a policy needs, and its privileged grants ---------------------------
def test_env_spec_parses_once_and_names_the_keys_the_env_returns(scenes_root):
    """Every obs_mode string parses to parts (any order, canonical name back); the spec's keys are the
    keys the env returns, in order (its Dict space sorts them); parts and grants add to the rest."""
    from commnav.tasks.env import make_env
    from commnav.tasks.env_spec import OBS_MODES, EnvSpec

    assert EnvSpec.parse("state+depth").obs_mode == "depth+state"
    assert EnvSpec.parse("scan").with_parts("depth", "state").obs_mode == "depth+scan+state"
    spec = EnvSpec.parse("scan", "language", privileged=True, mask="x_h", verbaliser="precise")
    assert spec.privileged == {"target_pose"} and spec.mask == {"x_h"} and spec.voice == "precise"
    assert spec.with_privileged("comm_instance").privileged == {"target_pose", "comm_instance"}
    assert EnvSpec.parse(
        spec.obs_mode, **{k: spec.to_dict()[k] for k in ("comm_mode", "privileged")}
    ).privileged
    for mode, comm, privileged in [
        *((m, "structured", False) for m in OBS_MODES),
        ("state", "language", True),
    ]:
        spec = EnvSpec.parse(mode, comm, privileged)
        env = make_env(spec, scenes_root=scenes_root, scene_names=["train_000"])
        obs, _ = env.reset(seed=0)
        assert tuple(obs) == spec.observation_keys() and set(obs) == set(env.observation_space.spaces), mode
        assert env.env_spec == spec and env.obs_mode == spec.obs_mode
        env.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"obs_mode": "depth+rgb"}, "unknown obs_mode 'depth\\+rgb'"),
        ({"obs_mode": "state+state"}, "unknown obs_mode"),
        ({"comm_mode": "shout"}, "unknown comm_mode 'shout'"),
        ({"privileged": "x_ray"}, "unknown privileged grant"),
        ({"mask": "x_q"}, "unknown message mask"),
        ({"verbaliser": "precise"}, "verbalisers speak only in comm_mode='language'"),
    ],
)
def test_env_spec_refuses_bad_options_in_one_line(kwargs, message):
    from commnav.tasks.env_spec import EnvSpec, EnvSpecError

    with pytest.raises(EnvSpecError, match=message) as err:
        EnvSpec.parse(**kwargs)
    assert "\n" not in str(err.value)


def test_env_spec_and_option_strings_are_one_or_the_other(scenes_root):
    from commnav.tasks.env_spec import EnvSpec

    with pytest.raises(ValueError, match="env_spec given with obs_mode"):
        make(scenes_root, env_spec=EnvSpec.parse("state"), obs_mode="state")


def _wide_queries(scenes_root, **kw):
    """An env where messages come within a few random steps (a wide query range)."""
    task = {"num_humans": 4, "query_range": 4.0, "reencounter_range": 5.0}
    return CommNavEnv(scenes_root=scenes_root, scene_names=["train_000"], **task, **kw)


def _first_message(env, seed=0):
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(600):
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
        if info["message_received"]:
            return obs, info
        if term or trunc:
            env.reset()
    raise AssertionError("no message in 600 random steps")


def test_privileged_data_only_with_its_grant(scenes_root):
    """Regression: every env put the target's true position into info["comm_instance"] for any policy.
    Without the grant the env returns neither the instance nor the privileged observations; with it, the
    instance comes (the collector's case) and target_pose only with its own grant."""
    from commnav.tasks.env_spec import COMM_INSTANCE, PRIVILEGED_OBS_KEYS, EnvSpec

    plain = _wide_queries(scenes_root, obs_mode="state", comm_mode="structured")
    obs, info = _first_message(plain)
    assert COMM_INSTANCE not in info and not set(PRIVILEGED_OBS_KEYS) & set(obs)
    assert "comm" in obs  # the message itself is the robot's own observation
    plain.close()
    granted = _wide_queries(scenes_root, env_spec=EnvSpec.parse("state", privileged="comm_instance"))
    obs, info = _first_message(granted)
    assert COMM_INSTANCE in info and not set(PRIVILEGED_OBS_KEYS) & set(obs)
    granted.close()


def test_envs_sharing_houses_run_the_same_episodes_and_compile_fewer(built_scenes_root):
    """CommNavEnv.share_houses (eval's batched workers): envs taking turns with the houses of one pool run
    every episode exactly as an env of its own does, and compile a house only while another env holds it."""

    def rollout(env, scene, seed):
        obs, _ = env.reset(seed=seed, options={"scene": scene})
        h = hashlib.sha256()
        rng = np.random.default_rng(seed)
        for _ in range(40):
            obs, reward, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            h.update(np.float64(reward).tobytes())
            for k in sorted(obs):
                h.update(np.ascontiguousarray(obs[k]).tobytes())
        return h.hexdigest()

    def env():
        return CommNavEnv(obs_mode="scan", scenes_root=built_scenes_root, split="all")

    a, b = env(), env()
    b.share_houses(a)
    schedule = [(a, "test_000"), (b, "test_000"), (a, "train_000"), (b, "test_000"), (a, "test_000")]
    schedule += [(b, "train_000"), (b, "test_000"), (a, "train_000")]
    shared = [rollout(e, scene, 7 + i) for i, (e, scene) in enumerate(schedule)]
    solo = env()
    assert shared == [rollout(solo, scene, 7 + i) for i, (_, scene) in enumerate(schedule)]
    assert len(a._tasks) + len(b._tasks) == 3  # unshared: 4 (each env compiles both houses)
    with pytest.raises(ValueError, match="one config"):
        CommNavEnv(obs_mode="state", scenes_root=built_scenes_root, split="all").share_houses(a)
    for e in (a, b, solo):
        e.close()
