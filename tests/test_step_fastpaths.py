"""The step's fast paths (tasks/world.py) give exactly what their plain references give.

The golden trajectory (tests/test_env.py) guards the whole step; these pin each shortcut on its own, in
states chosen to exercise it: the robot pressed against walls and driven into humans.
"""

from __future__ import annotations

import json
import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import commnav.tasks  # noqa: F401
from commnav.scenes import config as scene_cfg
from commnav.tasks import world as world_lib
from commnav.tasks.sensors import line_of_sight, visible_humans
from commnav.tasks.world import Episode


@pytest.fixture(scope="module")
def scenes_root(built_scenes_root):
    return built_scenes_root


def make(scenes_root, **kw):
    """One house only, so `env.world` stays the same object across resets."""
    kw = {"obs_mode": "state", "scene_names": ["train_000"], **kw}
    return gym.make("CommNav-v0", scenes_root=str(scenes_root), **kw).unwrapped


def reference_scan(world, collided_human: int, wall: bool) -> tuple[int, bool]:
    """The former numpy contact scan: (first human touched, wall touched) after this state's contacts."""
    d = world.data
    if d.ncon == 0:
        return collided_human, wall
    geoms = d.contact.geom[: d.ncon]
    robot_side = world.geom_is_robot[geoms]
    involves = robot_side.any(axis=1)
    if not involves.any():
        return collided_human, wall
    other = np.where(robot_side[:, 0], geoms[:, 1], geoms[:, 0])[involves]
    humans = world.geom_human[other]
    if (humans >= 0).any() and collided_human < 0:
        collided_human = int(humans[humans >= 0][0])
    return collided_human, wall or bool(world.geom_is_structure[other].any())


def episodes_into_humans(env, count: int):
    """Episodes whose target (ignoring the robot) stands right ahead of the robot, at several gaps."""
    env.reset(seed=0)
    base = env.world.episode.to_dict()
    x, y, yaw = base["robot_start"]
    target = base["target_index"]
    for gap in np.linspace(0.58, 0.9, count):
        ep = json.loads(json.dumps(base))
        ep["human_starts"][target] = [x + gap * math.cos(yaw), y + gap * math.sin(yaw), yaw]
        ep["ignore_robot"] = [True] * len(ep["ignore_robot"])
        yield Episode.from_dict(ep)


def drive(env, steps: int, seed: int, straight: bool = False):
    """Forward-biased random actions (the robot presses into walls), or full speed straight ahead (into
    the human an `episodes_into_humans` episode puts there)."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        yield np.array([1.0, 0.0]) if straight else np.clip(rng.normal([0.8, 0.0], [0.3, 0.7]), -1, 1)


def test_contact_scan_matches_the_numpy_reference_at_every_substep(scenes_root):
    env = make(scenes_root)
    w = env.world
    seen = {"human": 0, "wall": 0, "skipped": 0}
    original = w.scan_contacts

    def checked_scan():
        expect = reference_scan(w, w.collided_human, w.step_wall_contact)
        skip = w.data.ncon and w.step_wall_contact and (w.collided_human >= 0 or w._no_human_in_reach())
        seen["skipped"] += bool(skip)
        original()
        assert (w.collided_human, w.step_wall_contact) == expect
        seen["human"] += w.collided_human >= 0
        seen["wall"] += w.step_wall_contact

    w.scan_contacts = checked_scan
    runs = [(ep, 12) for ep in episodes_into_humans(env, 6)] + [(None, 300), (None, 300)]
    for k, (ep, steps) in enumerate(runs):
        env.reset(seed=k, options={"episode": ep} if ep else None)
        for a in drive(env, steps, k, straight=ep is not None):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    assert seen["human"] > 0 and seen["wall"] > 0 and seen["skipped"] > 0, seen


def test_contact_reach_bounds_every_robot_human_contact(scenes_root):
    """`_contact_reach` minus its motion slack is never exceeded by a robot-human contact, so a scan
    skipped because every human is farther away cannot miss one."""
    env = make(scenes_root, num_humans=3)
    w = env.world
    assert math.isfinite(w._reach)
    bound = w._reach - world_lib._REACH_SLACK
    closest = math.inf
    for ep in episodes_into_humans(env, 8):
        env.reset(options={"episode": ep})
        for a in drive(env, 15, 0, straight=True):
            w.begin_step(a)
            for _ in range(w.cfg.physics_substeps):
                w.set_base_velocity()
                mujoco.mj_step(w.model, w.data)
                w.after_substep()
                rx, ry = w.data.xpos[w.robot_body, :2]
                for g0, g1 in w.data.contact.geom.tolist():
                    other = g1 if w.geom_is_robot[g0] else g0 if w.geom_is_robot[g1] else None
                    if other is not None and w.geom_human[other] >= 0:
                        hx, hy = w.crowd.positions[w.geom_human[other]]
                        dist = math.hypot(hx - rx, hy - ry)
                        closest = min(closest, dist)
                        assert dist <= bound, (dist, bound)
            w.end_step()
            info = env.evaluate()
            if info["fail"]:
                break
    assert closest < math.inf  # contacts happened


def test_skipping_scans_changes_no_step(scenes_root):
    """The same rollouts with the reach shortcut off (every scan runs) give the same infos and poses."""

    def rollout(disable: bool):
        env = make(scenes_root)
        if disable:
            env.world._no_human_in_reach = lambda: False
        out = []
        runs = [(ep, 12) for ep in episodes_into_humans(env, 4)] + [(None, 250)]
        for k, (ep, steps) in enumerate(runs):
            env.reset(seed=k, options={"episode": ep} if ep else None)
            for a in drive(env, steps, k, straight=ep is not None):
                _, r, term, trunc, info = env.step(a)
                keys = ("collided_human", "wall_collision", "fail", "geodesic")
                out.append((env.world.robot_pose.tolist(), r, *(info[k] for k in keys)))
                if term or trunc:
                    break
        return out

    fast, plain = rollout(False), rollout(True)
    assert fast == plain
    assert any(row[2] >= 0 for row in fast) and any(row[3] for row in fast)


def test_float_line_of_sight_matches_sensors_line_of_sight(scenes_root):
    env = make(scenes_root)
    env.reset(seed=3)
    w = env.world
    rng = np.random.default_rng(0)
    lo, hi = (
        w.scene.navgrid.origin,
        w.scene.navgrid.origin + np.array(w.scene.navgrid.free.shape[::-1]) * 0.05,
    )
    answers = set()
    for _ in range(400):
        a = np.append(rng.uniform(lo, hi), rng.uniform(0.2, 1.8))
        b = a.copy() if rng.random() < 0.05 else np.append(rng.uniform(lo, hi), rng.uniform(0.2, 1.8))
        expect = line_of_sight(w.model, w.data, a, b)
        assert w._line_of_sight(*a.tolist(), *b.tolist()) == expect
        answers.add(expect)
    assert answers == {True, False}


def reference_target_in_view(w, x: float, y: float, yaw: float) -> bool:
    """The former `target_in_view`: `sensors.visible_humans` on the target alone."""
    tx, ty = w.target_xy.tolist()
    k = w.episode.target_index
    seen = visible_humans(
        w.model,
        w.data,
        np.array([x, y, w.cfg.camera_height]),
        yaw,
        np.array([[tx, ty, scene_cfg.HUMAN_TORSO_HEIGHT]]),
        w.cfg.depth_hfov_deg,
        w.cfg.depth_max_range,
        w.robot_body,
        [w.human_body_ids[k]],
    )
    return bool(seen[0])


def test_float_target_in_view_matches_visible_humans(scenes_root):
    """The world's own target-in-view test (every step, in `measure`) against `visible_humans`, from the
    robot's pose along an episode and from poses around the target (in and out of range and view,
    occluded by walls and by the other humans)."""
    env = make(scenes_root, num_humans=3)
    rng = np.random.default_rng(1)
    answers = set()
    for seed in range(3):
        env.reset(seed=seed)
        w = env.world
        for _ in range(120):
            env.step(rng.uniform(-1, 1, 2))
            x, y, yaw = w.robot_pose_tuple()
            assert w.target_in_view() == reference_target_in_view(w, x, y, yaw)
            tx, ty = w.target_xy.tolist()
            for _ in range(4):
                r, bearing = rng.uniform(0.0, 1.3 * w.cfg.depth_max_range), rng.uniform(-math.pi, math.pi)
                px, py = tx + r * math.cos(bearing), ty + r * math.sin(bearing)
                pyaw = bearing + math.pi + rng.normal(0.0, 0.6)  # mostly facing the target
                expect = reference_target_in_view(w, px, py, pyaw)
                assert w._target_in_view(px, py, pyaw, tx, ty) == expect
                answers.add(expect)
    assert answers == {True, False}
    env.close()


# --- commnav bench env: CPU-time figures -------------------------------------------------------------------
def test_bench_reports_cpu_time_beside_wall_time(scenes_root):
    """The phase profile is CPU time with the timers' cost taken out (its phases add up to the window's
    CPU time per step, less that cost), and the vector-env timing reads its workers' CPU from /proc."""
    import sys

    from commnav.tasks import bench

    env = make(scenes_root, obs_mode="depth")
    prof = bench.profile_phases(env, 40, 5, episodes=1)
    total = sum(prof["us_per_step"].values())
    window = 1e6 / prof["cpu_steps_per_s"]
    assert 0.5 * window < total <= window + 1e-6, (total, window)
    wall, cpu = bench.time_one_env(env, 10, 2, episodes=1)
    assert wall > 0 and cpu > 0
    env.close()
    if sys.platform.startswith("linux"):
        assert bench._tree_cpu_s() > 0
    rate, cpu = bench.time_vector(
        "threads", 2, 20, "column", scenes_root, warmup=1, scene_names=["train_000"], with_cpu=True
    )
    assert rate > 0 and (cpu is None or cpu > 0)
