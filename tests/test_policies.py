"""Scripted baselines on real houses, and the evaluation glue that runs them (eval.api)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from commnav.eval.api import env_map_view, evaluate, make_eval_env, make_eval_policy, reset_policy
from commnav.policies import SCRIPTED, make_policy
from commnav.policies.base import MapView, drive_towards, face_and_hold
from commnav.tasks.config import TaskConfig
from commnav.tasks.episodes import EpisodeSetError, build_episode_set_file, load_episode_set


@pytest.fixture(scope="module")
def episode_set(built_scenes_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("episodes") / "test_h2.json"
    build_episode_set_file(
        split="test", count=4, num_humans=2, seed=0, scenes_root=built_scenes_root, out=path
    )
    return path


def run_policy(name, scenes_root, episode, steps=None):
    config = {"task": TaskConfig().to_dict(), "comm_mode": make_policy(name).comm_mode, "mask": []}
    env = make_eval_env(config, str(scenes_root), name)
    agent = make_eval_policy(name, env)
    obs, info = env.reset(seed=0, options={"episode": episode})
    reset_policy(agent, env, 0)
    for _ in range(steps or env.cfg.max_episode_steps):
        obs, _, term, trunc, info = env.step(agent.act(obs, info))
        if term or trunc:
            break
    return env, info


def test_controllers_point_the_robot_at_the_goal():
    ahead = drive_towards(np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0]))
    assert ahead[0] == pytest.approx(1.0) and ahead[1] == pytest.approx(0.0)
    left = drive_towards(np.array([0.0, 0.0, 0.0]), np.array([0.0, 3.0]))
    assert left[0] == pytest.approx(0.0, abs=1e-6) and left[1] == pytest.approx(1.0)  # turn first
    assert face_and_hold(np.array([1.5, 0.0]), 1.5)[0] == 0.0  # in the band: hold
    assert face_and_hold(np.array([3.0, 0.0]), 1.5)[0] == pytest.approx(1.0)  # behind: catch up
    assert face_and_hold(np.array([0.6, 0.0]), 1.5)[0] < 0  # too close: back off


def test_map_view_recovers_the_world_pose_from_gps_compass():
    view = MapView(None, None, np.array([2.0, 1.0, math.pi / 2]))
    pose = view.robot_world_pose(np.array([1.0, 0.0, 0.1]))  # 1 m forward of a start facing +y
    np.testing.assert_allclose(pose, [2.0, 2.0, math.pi / 2 + 0.1], atol=1e-12)


def test_unknown_policy_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        make_policy("nope")


def test_every_policy_declares_its_inputs():
    for name in SCRIPTED:
        policy = make_policy(name)
        assert policy.obs_mode in ("state", "depth", "depth+state")
        assert set(policy.requires) <= {"map", "target_pose"}
    assert "target_pose" in make_policy("oracle").requires
    assert "target_pose" not in make_policy("explorer").requires
    assert (
        make_policy("explorer").comm_mode == "none" and make_policy("explorer-comm").comm_mode == "structured"
    )


def test_each_policy_declares_its_env_spec_and_grants():
    """The privileged grants are asked for by name: the oracle target_pose + map, the explorers map,
    the floors nothing; comm modes as the policies read them."""
    grants = {name: make_policy(name).env_spec.privileged for name in SCRIPTED}
    assert grants == {
        "oracle": {"target_pose", "map"},
        "explorer": {"map"},
        "explorer-comm": {"map"},
        "asker": {"map"},
        "asker-masked": {"map"},
        "random": set(),
        "still": set(),
    }
    assert all(make_policy(name).env_spec.obs_mode == "state" for name in SCRIPTED)
    assert make_policy("explorer-comm").env_spec.comm_mode == "structured"


def test_oracle_finds_and_follows_the_target(built_scenes_root, episode_set):
    episodes = load_episode_set(episode_set)["episodes"]
    found = 0
    for episode in episodes[:3]:
        _, info = run_policy("oracle", built_scenes_root, episode, steps=400)
        found += info["found_steps"] > 0
    assert found >= 2


def test_explorer_comm_heads_for_the_bystanders_estimate(built_scenes_root, episode_set):
    """Feed a message by hand: the policy's goal must become the dead-reckoned target estimate."""
    episode = load_episode_set(episode_set)["episodes"][0]
    config = {"task": TaskConfig().to_dict(), "comm_mode": "structured", "mask": []}
    env = make_eval_env(config, str(built_scenes_root), "explorer-comm")
    agent = make_eval_policy("explorer-comm", env)
    obs, info = env.reset(seed=0, options={"episode": episode})
    reset_policy(agent, env, 0)
    world = env.world
    bystander = next(k for k in range(world.num_humans) if k != world.episode.target_index)
    world.comm._seen[bystander] = True  # the bystander saw the target where it stands now, just now
    target_xyz = np.array([*world.crowd.positions[world.episode.target_index], 0.0])
    world.comm._loc[bystander] = target_xyz
    world.comm._dir[bystander] = np.array([1.0, 0.0, 0.0])
    world.comm._x_t[bystander] = 0
    world.last_message = world.comm.message(bystander)
    world.last_message_step = world.step_count
    world.last_message_robot_pose = world.robot_pose
    obs = env.task.obs_builder.build()
    agent.act(obs, info)
    estimate = agent.estimate
    assert estimate is not None
    assert np.hypot(*(estimate - target_xyz[:2])) < 0.3  # x_t = 0: the estimate is the sighting itself


def test_evaluate_runs_writes_results_and_is_deterministic(built_scenes_root, episode_set, tmp_path):
    a = evaluate(
        "explorer-comm",
        tmp_path / "a",
        episodes=2,
        scenes_root=built_scenes_root,
        episode_set=episode_set,
        workers=1,
        progress=False,
    )
    b = evaluate(
        "explorer-comm",
        tmp_path / "b",
        episodes=2,
        scenes_root=built_scenes_root,
        episode_set=episode_set,
        workers=1,
        progress=False,
    )
    rows_a = [{k: v for k, v in r.items() if k != "wall_s"} for r in a["episodes"]]
    rows_b = [{k: v for k, v in r.items() if k != "wall_s"} for r in b["episodes"]]
    assert rows_a == rows_b
    for name in ("results.json", "episodes.csv", "summary.md"):
        assert (tmp_path / "a" / name).exists()
    results = json.loads((tmp_path / "a" / "results.json").read_text())
    assert results["config"]["policy"] == "explorer-comm"


def test_evaluate_rejects_bad_input_before_any_work(built_scenes_root, episode_set, tmp_path):
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate(
            "teleport", tmp_path / "x", episodes=1, scenes_root=built_scenes_root, episode_set=episode_set
        )
    with pytest.raises(ValueError, match="x_q"):
        evaluate(
            "explorer",
            tmp_path / "x",
            episodes=1,
            mask="x_q",
            scenes_root=built_scenes_root,
            episode_set=episode_set,
        )
    with pytest.raises(ValueError, match="holds 4"):
        evaluate(
            "explorer", tmp_path / "x", episodes=400, scenes_root=built_scenes_root, episode_set=episode_set
        )
    # A scene set that does not match the episode set: one house changed its content hash.
    data = json.loads(episode_set.read_text())
    data["scenes"] = {name: "0" * 64 for name in data["scenes"]}
    other = tmp_path / "other.json"
    other.write_text(json.dumps(data))
    with pytest.raises(EpisodeSetError, match="differ"):
        evaluate("explorer", tmp_path / "x", episodes=1, scenes_root=built_scenes_root, episode_set=other)
    assert not (tmp_path / "x").exists()


def test_recording_an_episode_writes_a_valid_rrd(built_scenes_root, episode_set, tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from commnav.tasks.record import record_episode

    task = TaskConfig(max_episode_steps=30, episode_success_steps=30).to_dict()
    env = make_eval_env(
        {"task": task, "comm_mode": "structured", "mask": []},
        str(built_scenes_root),
        "explorer-comm",
        with_images=True,
    )
    agent = make_eval_policy("explorer-comm", env)
    episode = load_episode_set(episode_set)["episodes"][0]
    metrics = record_episode(env, agent, tmp_path / "ep.rrd", episode=episode, map_view_factory=env_map_view)
    assert metrics["steps"] == 30
    assert (tmp_path / "ep.rrd").stat().st_size > 10_000
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temp file, renamed at the end
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    check = subprocess.run(
        [rerun, "rrd", "verify", str(tmp_path / "ep.rrd")], capture_output=True, timeout=120
    )
    assert check.returncode == 0, check.stderr.decode()[-500:]


def test_path_length_50_end_to_end(built_scenes_root, episode_set):
    """Regression: the message layout was frozen at path_length 100, so any other path_length crashed
    at the first message. The env must step through messages and explorer-comm must read them."""
    from commnav.tasks.comm import message_layout

    cfg = TaskConfig(path_length=50)
    layout = message_layout(cfg)
    config = {"task": cfg.to_dict(), "comm_mode": "structured", "mask": []}
    env = make_eval_env(config, str(built_scenes_root), "explorer-comm")
    assert env.observation_space["comm"].shape == (layout.dim,) == (13 + 3 * 50,)
    agent = make_eval_policy("explorer-comm", env)
    read = {"seen": 0, "unseen": 0}
    for episode in load_episode_set(episode_set)["episodes"]:
        obs, info = env.reset(seed=0, options={"episode": episode})
        reset_policy(agent, env, 0)
        for _ in range(200):
            obs, _, term, trunc, info = env.step(agent.act(obs, info))
            if info["message_received"] or term or trunc:
                break
        if not info["message_received"]:
            continue
        msg = env.world.last_message
        assert obs["comm"].shape == (layout.dim,) and obs["comm"] in env.observation_space["comm"]
        np.testing.assert_allclose(obs["comm"][layout["x_p"]].reshape(-1, 3), msg.x_p, atol=1e-5)
        agent.act(obs, info)  # the policy reads the message now
        if msg.x_h:
            assert agent.estimate is not None
            read["seen"] += 1
        else:
            read["unseen"] += 1
    assert read["seen"] >= 1, read
    # A policy built for another path_length says so instead of misreading the vector.
    wrong = make_policy("explorer-comm", TaskConfig())
    wrong.reset(0, agent.map_view)
    with pytest.raises(ValueError, match="encoded with path_length 50"):
        wrong.act(obs, info)


@pytest.mark.parametrize("name", ["explorer", "explorer-comm"])
def test_explorer_off_the_navigation_grid_heads_back_onto_it(built_scenes_root, name):
    """Regression: the grid is inflated by the human radius, so the robot can stand where every geodesic
    is infinite (a gap people cannot pass); the explorer crashed there (set_goal(None)) in an eval run."""
    from commnav.scenes.catalog import load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.comm import message_layout

    scene = load_scene(built_scenes_root / "test_000")
    grid = scene.navgrid
    wall = next(b for b in scene.boxes if b["kind"] == "wall" and min(b["size"][:2]) < 0.1)
    off = np.array([wall["pos"][0], wall["pos"][1], 0.0])  # a wall's centre line: 0.375 m from free space
    assert not grid.is_free(off[None, :2])[0]
    policy = make_policy(name)
    policy.reset(0, MapView(grid, GeodesicService(grid), off))
    cfg = TaskConfig()
    obs = {
        "gps_compass": np.zeros(3, dtype=np.float32),
        "humans": np.zeros((cfg.num_humans, 5), dtype=np.float32),
        "target_identified": np.zeros(1, dtype=np.float32),
        "comm": np.zeros(message_layout(cfg).dim, dtype=np.float32),
    }
    action = policy.act(obs, {})
    assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
    nearest = grid.cell_to_world(np.argwhere(grid.free))
    goal = nearest[np.argmin(np.hypot(*(nearest - off[:2]).T))]
    bearing = math.atan2(goal[1] - off[1], goal[0] - off[0])
    assert action[1] == pytest.approx(np.clip(bearing / (2.0 / 12.0), -1, 1), abs=1e-5)  # turning towards it


@pytest.mark.parametrize("name", ["oracle", "explorer", "explorer-comm"])
def test_scripted_policies_follow_in_the_middle_of_the_task_follow_band(built_scenes_root, name):
    """Regression: the follow distance was a fixed 1.5 m, so `--set follow_band=2.0,3.0` left the
    scripted policies holding the target outside the band. They hold the band's middle (2.5 m here):
    still there, back off when closer, catch up when farther."""
    from commnav.scenes.catalog import load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.comm import message_layout

    cfg = TaskConfig(follow_band=(2.0, 3.0))
    scene = load_scene(built_scenes_root / "test_000")
    start = np.array([*scene.navgrid.sample_free(np.random.default_rng(0), 1)[0], 0.0])
    policy = make_policy(name, cfg)
    policy.reset(0, MapView(scene.navgrid, GeodesicService(scene.navgrid), start))

    def linear(distance: float) -> float:
        """The forward command with the identified target straight ahead at `distance`."""
        rows = np.zeros((cfg.num_humans, 5), dtype=np.float32)
        rows[0] = (1.0, distance, 0.0, distance, 1.0)  # seen, dx, dy, distance, is the target
        history = np.zeros((cfg.num_humans, cfg.privileged_history, 3), dtype=np.float32)
        history[0, :, 0], history[1, :, 0] = distance, 50.0  # the other human far away
        obs = {
            "gps_compass": np.zeros(3, dtype=np.float32),
            "humans": rows,
            "target_identified": np.ones(1, dtype=np.float32),
            "comm": np.zeros(message_layout(cfg).dim, dtype=np.float32),
            "target_pose": np.array([distance, 0.0, 0.0], dtype=np.float32),
            "humans_history": history,
        }
        return float(policy.act(obs, {})[0])

    assert linear(2.5) == 0.0  # the middle of the band: hold
    assert linear(1.5) < 0.0  # inside the default band, too close for this one: back off
    assert linear(2.9) > 0.0


def _segments_free_numpy(grid, a, ends):
    """NavGrid.segments_free as numpy computed it before the compiled loop: the reference."""
    a = np.asarray(a, dtype=np.float64)[:2]
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
    if len(ends) == 0:
        return np.zeros(0, dtype=bool)
    longest = float(np.max(np.hypot(*(ends - a).T)))
    n = max(2, int(np.ceil(longest / (0.5 * grid.resolution))) + 1)
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    return grid.is_free(a + t * (ends[:, None, :] - a)).all(axis=1)


def test_compiled_segments_free_answers_as_the_navgrid_did(built_scenes_root):
    """NavGrid.segments_free's compiled loop (the explorer's seen-map line of sight) gives the numpy
    formulation's answers exactly, on a real house: from many points to many cells, ends on and off
    the grid, and points placed on cell boundaries (where a rounding difference would show)."""
    from commnav.scenes.catalog import load_scene

    grid = load_scene(built_scenes_root / "test_000").navgrid
    rng = np.random.default_rng(0)
    h, w = grid.free.shape
    origin = np.asarray(grid.origin, dtype=float)
    lo, hi = origin, origin + np.array([w, h]) * grid.resolution
    boundary = origin + rng.integers(0, max(h, w), size=(200, 2)) * grid.resolution  # on cell edges
    starts = np.concatenate([grid.sample_free(rng, 100), boundary[:50]])
    checked = 0
    for a in starts:
        ends = np.concatenate([rng.uniform(lo - 1.0, hi + 1.0, size=(60, 2)), boundary[50:110]])
        expected = _segments_free_numpy(grid, a, ends)
        np.testing.assert_array_equal(grid.segments_free(a, ends), expected)
        checked += int(expected.sum())
    assert checked > 100  # free segments were among them, not only blocked ones
    assert grid.segments_free(starts[0], np.zeros((0, 2))).shape == (0,)
