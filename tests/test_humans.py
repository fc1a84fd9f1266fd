"""HumanCrowd (tasks/humans.py) on synthetic house-like grids built from boxes in the test."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from commnav.scenes.config import GRID_RESOLUTION, WALL_HEIGHT, WALL_THICKNESS
from commnav.scenes.geodesic import GeodesicService
from commnav.scenes.navgrid import NavGrid
from commnav.tasks.config import TaskConfig
from commnav.tasks.humans import HumanCrowd, box_obstacles, sample_ignore_flags

CFG = TaskConfig()
EPS = 1e-3  # metres: float32 inside RVO2 and one-step discretisation


def _wall(x0, y0, x1, y1, t=WALL_THICKNESS, h=WALL_HEIGHT):
    """Axis-aligned wall box from (x0, y0) to (x1, y1) (one of the two extents is 0)."""
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    hx = max(0.5 * abs(x1 - x0), 0.5 * t)
    hy = max(0.5 * abs(y1 - y0), 0.5 * t)
    return {"pos": [cx, cy, 0.5 * h], "size": [hx, hy, 0.5 * h], "kind": "wall"}


def _furniture(cx, cy, hx, hy, hz=0.4):
    return {"pos": [cx, cy, hz], "size": [hx, hy, hz], "kind": "furniture"}


def _grid(boxes, x_size, y_size, res=GRID_RESOLUTION):
    """Rasterise the boxes (a cell is occupied when it overlaps a box) and inflate by the human radius."""
    w, h = round(x_size / res), round(y_size / res)
    xs = (np.arange(w) + 0.5) * res
    ys = (np.arange(h) + 0.5) * res
    occ = np.zeros((h, w), dtype=bool)
    for b in boxes:
        (x, y, _), (hx, hy, _) = b["pos"], b["size"]
        cols = np.abs(xs - x) < hx + 0.5 * res
        rows = np.abs(ys - y) < hy + 0.5 * res
        occ[np.ix_(rows, cols)] = True
    raw = NavGrid(~occ, (0.0, 0.0), res, 0.0)
    nav, _ = raw.inflated(CFG.human_radius).largest_component()
    return nav


def house():
    """10 x 8 m: two rooms below and three above a 1.5 m corridor, 1 m doorways, some furniture."""
    X, Y = 10.0, 8.0
    boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
    # corridor walls y = 3.5 and y = 5.0; doorways [1.5, 2.5], [7, 8] below and [1, 2], [5, 6], [8, 9] above
    boxes += [_wall(0, 3.5, 1.5, 3.5), _wall(2.5, 3.5, 7, 3.5), _wall(8, 3.5, X, 3.5)]
    boxes += [_wall(0, 5, 1, 5), _wall(2, 5, 5, 5), _wall(6, 5, 8, 5), _wall(9, 5, X, 5)]
    boxes += [_wall(5, 0, 5, 3.5), _wall(4, 5, 4, Y), _wall(7, 5, 7, Y)]
    boxes += [_furniture(2.5, 1.5, 0.6, 0.4), _furniture(8.5, 1.2, 0.5, 0.5), _furniture(5.5, 6.8, 0.8, 0.4)]
    boxes += [{"pos": [1.5, 3.5, 2.25], "size": [0.6, 0.1, 0.25], "kind": "wall"}]  # lintel: no obstacle
    return boxes, _grid(boxes, X, Y)


def corridor():
    """A 10 m x 1.5 m corridor (walls at y = 0 and y = 1.5)."""
    X, Y = 10.0, 1.5
    boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
    return boxes, _grid(boxes, X, Y)


def _planner(nav):
    return GeodesicService(nav)


def _box_distance(p, boxes):
    """(N,) distance from each point to the nearest obstacle footprint (0 inside)."""
    polys = np.array(box_obstacles(boxes))  # (B, 4, 2)
    lo, hi = polys.min(axis=1), polys.max(axis=1)
    d = np.maximum(np.maximum(lo[None] - p[:, None], p[:, None] - hi[None]), 0.0)
    return np.linalg.norm(d, axis=2).min(axis=1)


def _starts(nav, rng, n, boxes, sep=1.0):
    """Episode-like starts: free, >= 1 m apart, and clear of the boxes (the test grid's rasterisation
    lets a free cell centre lie a few mm inside the human radius of a box)."""
    while True:
        p = nav.sample_free(rng, n)
        if _box_distance(p, boxes).min() < CFG.human_radius:
            continue
        if all(np.linalg.norm(p[i] - p[j]) >= sep for i, j in itertools.combinations(range(n), 2)):
            return p


def _run(crowd, steps, robot=(-100.0, -100.0)):
    traj = []
    for _ in range(steps):
        crowd.step(np.array(robot), np.zeros(2))
        traj.append(crowd.positions.copy())
    return np.array(traj)


@pytest.fixture(scope="module")
def scene():
    boxes, nav = house()
    return boxes, nav, _planner(nav)


def test_box_obstacles_ccw_and_lintel_skipped():
    boxes, _ = house()
    polys = box_obstacles(boxes)
    assert len(polys) == len(boxes) - 1  # the lintel above the doorway is above every footprint slice
    for poly in polys:
        x, y = np.array(poly).T
        assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise
    with pytest.raises(ValueError, match="malformed"):
        box_obstacles([{"pos": [0, 0], "size": [1, 1, 1]}])


def test_long_run_no_overlap_and_goals_keep_coming(scene):
    boxes, nav, planner = scene
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    rng = np.random.default_rng(3)
    starts = _starts(nav, rng, 3, boxes)
    crowd.reset(starts, np.zeros(3), rng, np.array([False, True, False]))  # both simulators in use
    first = crowd.goals.copy()
    traj = []
    for t in range(1500):  # the robot paces the corridor (it is no obstacle to the ignoring human)
        x = 5.0 + 4.0 * math.sin(t * CFG.robot_top_speed * CFG.control_timestep / 4.0)
        vx = CFG.robot_top_speed * math.cos(t * CFG.robot_top_speed * CFG.control_timestep / 4.0)
        crowd.step(np.array([x, 4.25]), np.array([vx, 0.0]))
        traj.append(crowd.positions.copy())
    traj = np.array(traj)
    r = CFG.human_radius
    for i, j in itertools.combinations(range(3), 2):
        assert np.linalg.norm(traj[:, i] - traj[:, j], axis=1).min() >= 2 * r - EPS
    assert _box_distance(traj.reshape(-1, 2), boxes).min() >= r - EPS
    assert (crowd.goals_reached >= 3).all(), crowd.goals_reached
    assert not np.allclose(crowd.goals, first)
    # they actually walk: mean speed is a good fraction of the preferred one
    speed = np.linalg.norm(np.diff(traj, axis=0), axis=2).mean() / CFG.control_timestep
    assert speed > 0.5 * CFG.walking_speed


def test_first_goal_reached_in_time(scene):
    boxes, nav, planner = scene
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        start = _starts(nav, rng, 1, boxes)
        crowd.reset(start, np.zeros(1), rng, np.zeros(1, dtype=bool))
        goal = crowd.goals[0].copy()
        assert np.linalg.norm(goal - start[0]) >= CFG.human_goal_min_distance
        assert nav.is_free(goal)
        length = planner.distance(start[0], goal)
        budget = int(2 * length / CFG.walking_speed / CFG.control_timestep) + 20
        for _ in range(budget):
            crowd.step(np.array([-100.0, -100.0]), np.zeros(2))
            if crowd.goals_reached[0] >= 1:
                break
        assert crowd.goals_reached[0] == 1, f"seed {seed}: goal not reached in {budget} steps"
        assert np.linalg.norm(crowd.positions[0] - goal) <= CFG.waypoint_tolerance + CFG.walking_speed * 0.1


def test_doorway_crowd_never_overlaps():
    """Six people swapping rooms through one 1 m doorway: ORCA alone overlaps them by ~1 cm here."""
    X, Y = 8.0, 4.0
    boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
    boxes += [_wall(4, 0, 4, 1.5), _wall(4, 2.5, 4, Y)]
    nav = _grid(boxes, X, Y)
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    rng = np.random.default_rng(1)
    starts = np.array([[2.5, 1.2], [2.5, 2.8], [1.2, 2.0], [5.5, 1.2], [5.5, 2.8], [6.8, 2.0]])
    starts += rng.uniform(-0.3, 0.3, size=(6, 2)) * [1.0, 0.5]
    goals = np.array([[6, 2.8], [6, 1.2], [6.5, 2], [2, 2.8], [2, 1.2], [1.5, 2]])
    crowd.reset(starts, np.zeros(6), rng, np.zeros(6, dtype=bool))
    for i, g in enumerate(goals):
        crowd.set_goal(i, g)
    traj = _run(crowd, 400)
    r = CFG.human_radius
    for i, j in itertools.combinations(range(6), 2):
        assert np.linalg.norm(traj[:, i] - traj[:, j], axis=1).min() >= 2 * r - EPS, (i, j)
    assert _box_distance(traj.reshape(-1, 2), boxes).min() >= r - EPS
    assert (crowd.goals_reached >= 1).sum() >= 5, crowd.goals_reached


def test_fast_grid_segment_check_matches_navgrid(scene):
    boxes, nav, planner = scene
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    rng = np.random.default_rng(0)
    a = nav.sample_free(rng, 3000)
    b = a + rng.normal(size=a.shape) * rng.choice([0.3, 3.0], size=(len(a), 1))
    b[:1000] = nav.sample_free(rng, 1000)
    ref = np.array([nav.segment_free(x, y) for x, y in zip(a, b, strict=True)])
    fast = np.array([crowd._grid_segment_free(*x, *y) for x, y in zip(a.tolist(), b.tolist(), strict=True)])
    assert 0.2 < ref.mean() < 0.8  # a real mix of free and blocked segments
    # both sample at <= half a cell, so they may differ only where a segment grazes a cell corner
    assert (ref != fast).mean() < 0.005


def _corridor_walk(ignore, steps=250):
    boxes, nav = corridor()
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    rng = np.random.default_rng(0)
    crowd.reset(np.array([[1.0, 0.75]]), np.zeros(1), rng, np.array([ignore]))
    crowd.set_goal(0, np.array([9.0, 0.75]))
    robot = np.array([5.0, 0.75])
    traj = _run(crowd, steps, robot=robot)
    return np.linalg.norm(traj[:, 0] - robot, axis=1), crowd


def test_robot_aware_human_keeps_clear_of_standing_robot():
    d, crowd = _corridor_walk(ignore=False)
    clear = CFG.human_radius + CFG.robot_radius
    assert d.min() < clear + 0.3  # it did come up to the robot ...
    assert d.min() >= clear - EPS  # ... without entering its disc
    # blocked for good: the stuck test gave up on the goal behind the robot
    assert not np.allclose(crowd.goals[0], [9.0, 0.75])


def test_ignoring_human_walks_into_robot():
    d, crowd = _corridor_walk(ignore=True)
    assert d.min() < CFG.human_radius + CFG.robot_radius
    assert crowd.goals_reached[0] >= 1  # it walked through to its goal behind the robot


def test_robot_aware_human_never_steps_into_a_moving_robot(scene):
    """A robot chasing humans: a non-ignoring human may be caught (the robot's move), but its own step
    never ends inside the robot disc closer than it started (ORCA alone does, by up to ~7 cm here)."""
    boxes, nav, planner = scene
    clear = CFG.human_radius + CFG.robot_radius
    worst = np.inf
    for seed in range(4, 8):
        crowd = HumanCrowd(nav, planner, boxes, CFG)
        rng = np.random.default_rng(seed)
        starts = _starts(nav, rng, 4, boxes)
        crowd.reset(starts[:3], np.zeros(3), rng, np.zeros(3, dtype=bool))
        robot = starts[3].copy()
        for _ in range(500):
            off = crowd.positions[0] - robot
            dist = np.linalg.norm(off)
            vel = off / dist * CFG.robot_top_speed if dist > clear + 0.05 else np.zeros(2)
            robot = robot + vel * CFG.control_timestep
            before = np.linalg.norm(crowd.positions - robot, axis=1)
            crowd.step(robot, vel)
            after = np.linalg.norm(crowd.positions - robot, axis=1)
            worst = min(worst, (after - np.minimum(before, clear)).min())
    assert worst >= -1e-6


def test_ignore_frequency():
    rng = np.random.default_rng(7)
    n_ep, n_h = 2000, 3
    flags = np.stack([sample_ignore_flags(rng, n_h, CFG) for _ in range(n_ep)])
    assert flags.shape == (n_ep, n_h) and flags.dtype == bool
    p, n = CFG.ignore_robot_prob, flags.size
    assert abs(flags.mean() - p) < 4 * math.sqrt(p * (1 - p) / n)
    # per episode, humans are drawn independently
    assert abs(flags[:, 0].mean() - p) < 4 * math.sqrt(p * (1 - p) / n_ep)
    assert not sample_ignore_flags(rng, 50, dataclasses.replace(CFG, ignore_robot_prob=0.0)).any()
    assert sample_ignore_flags(rng, 50, dataclasses.replace(CFG, ignore_robot_prob=1.0)).all()


def test_deterministic(scene):
    boxes, nav, planner = scene
    runs = []
    for _ in range(2):
        crowd = HumanCrowd(nav, planner, boxes, CFG)
        rng = np.random.default_rng(11)
        starts = _starts(nav, rng, 3, boxes)
        crowd.reset(starts, np.zeros(3), rng, np.array([False, True, False]))
        robot = []
        for t in range(300):
            xy = np.array([5.0 + math.cos(0.02 * t), 4.25])
            crowd.step(xy, np.array([-0.02 * math.sin(0.02 * t) / CFG.control_timestep, 0.0]))
            robot.append(crowd.positions.copy())
        runs.append((np.array(robot), crowd.yaws.copy(), crowd.goals.copy()))
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)
    # a different seed gives different goals
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    rng = np.random.default_rng(12)
    crowd.reset(_starts(nav, rng, 3, boxes), np.zeros(3), rng, np.zeros(3, dtype=bool))
    assert not np.allclose(crowd.goals, runs[0][2])


def test_speed_scale_halves_step_length(scene):
    boxes, nav, planner = scene
    medians = {}
    for scale in (1.0, 0.5):
        cfg = dataclasses.replace(CFG, human_speed_scale=scale)
        crowd = HumanCrowd(nav, planner, boxes, cfg)
        rng = np.random.default_rng(5)
        crowd.reset(_starts(nav, rng, 1, boxes), np.zeros(1), rng, np.zeros(1, dtype=bool))
        step = np.linalg.norm(np.diff(_run(crowd, 400), axis=0), axis=2).ravel()
        medians[scale] = np.median(step)
        assert abs(medians[scale] - cfg.walking_speed * cfg.control_timestep) < 0.05 * medians[scale]
    assert 0.45 < medians[0.5] / medians[1.0] < 0.55


def test_heading_follows_velocity_and_is_kept_when_standing():
    boxes, nav = corridor()
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    rng = np.random.default_rng(0)
    crowd.reset(np.array([[1.0, 0.75]]), np.array([math.pi / 2]), rng, np.array([False]))
    crowd.set_goal(0, np.array([9.0, 0.75]))
    _run(crowd, 30)
    assert abs(crowd.yaws[0]) < 0.05  # walking +x: the heading turned from +y to ~0
    # A robot parked in front: the human slows to a stand, is stuck, then turns to a new goal.
    robot = np.array([crowd.positions[0, 0] + 1.0, 0.75])
    standing = turning = 0
    for _ in range(200):
        yaw0 = crowd.yaws[0]
        crowd.step(robot, np.zeros(2))
        v, yaw = crowd.velocities[0], crowd.yaws[0]
        if np.linalg.norm(v) <= CFG.human_heading_min_speed:
            standing += 1
            assert yaw == yaw0
        else:
            heading = math.atan2(v[1], v[0])
            err0 = abs((yaw0 - heading + math.pi) % (2 * math.pi) - math.pi)
            err1 = abs((yaw - heading + math.pi) % (2 * math.pi) - math.pi)
            assert err1 <= err0 + 1e-12
            turning += err0 > 0.5
    assert standing > 5 and turning >= 1


def test_no_path_means_standing_then_retrying(scene):
    boxes, nav, planner = scene

    class Failing:  # finds nothing for its first `fail` queries (e.g. a disconnected imported grid)
        def __init__(self, fail):
            self.fail = fail

        def path(self, a, b):
            self.fail -= 1
            if self.fail >= 0:
                raise ValueError("unreachable")
            return planner.path(a, b)

        def distance(self, a, b):
            return planner.distance(a, b)

    crowd = HumanCrowd(nav, Failing(8), boxes, CFG)
    rng = np.random.default_rng(2)
    start = _starts(nav, rng, 1, boxes)
    crowd.reset(start, np.zeros(1), rng, np.zeros(1, dtype=bool))
    stuck_steps = round(CFG.human_stuck_time / CFG.control_timestep)
    traj = _run(crowd, stuck_steps + 20)
    assert np.array_equal(traj[: stuck_steps - 1, 0], np.repeat(start, stuck_steps - 1, axis=0))
    assert crowd.goals_reached[0] == 0  # standing is not "reaching a goal"
    assert np.linalg.norm(traj[-1, 0] - start[0]) > 0.5  # then a retry found a path and it walks


def test_state_is_read_only_snapshot_and_errors(scene):
    boxes, nav, planner = scene
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    with pytest.raises(RuntimeError, match="before reset"):
        crowd.step(np.zeros(2), np.zeros(2))
    rng = np.random.default_rng(1)
    starts = _starts(nav, rng, 2, boxes)
    crowd.reset(starts, np.zeros(2), rng, np.zeros(2, dtype=bool))
    snap = crowd.positions
    with pytest.raises(ValueError):
        snap[0, 0] = 1.0
    crowd.step(np.array([-100.0, -100.0]), np.zeros(2))
    assert np.array_equal(snap, starts)
    assert len(crowd.paths) == 2 and np.allclose(crowd.paths[0][-1], crowd.goals[0])
    with pytest.raises(ValueError, match="one entry per human"):
        crowd.reset(starts, np.zeros(3), rng, np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match="not a free"):
        crowd.set_goal(0, np.array([0.0, 0.0]))


def test_a_reused_crowd_behaves_like_a_fresh_one(scene):
    """An episode must not depend on the episodes before it (RVO2 simulators are rebuilt per reset)."""
    boxes, nav, _ = scene
    rng = np.random.default_rng(3)
    # A larger crowd first: a simulator reused with fewer agents kept stale agents in its kd-tree.
    first, second = _starts(nav, rng, 3, boxes), _starts(nav, rng, 2, boxes)
    reused = HumanCrowd(nav, _planner(nav), boxes, TaskConfig())
    reused.reset(first, np.zeros(3), np.random.default_rng(0), np.array([False, True, False]))
    _run(reused, 80, robot=(first[0][0] + 1.0, first[0][1]))
    flags = np.array([False, False])
    reused.reset(second, np.zeros(2), np.random.default_rng(1), flags)
    fresh = HumanCrowd(nav, _planner(nav), boxes, TaskConfig())
    fresh.reset(second, np.zeros(2), np.random.default_rng(1), flags)
    for _ in range(200):
        reused.step(np.array([second[0][0] + 1.0, second[0][1]]), np.zeros(2))
        fresh.step(np.array([second[0][0] + 1.0, second[0][1]]), np.zeros(2))
        np.testing.assert_array_equal(reused.positions, fresh.positions)


_REUSE_SCRIPT = """
import hashlib, numpy as np
import tests.test_humans as t
from commnav.tasks.config import TaskConfig
boxes, nav = t.house()
rng = np.random.default_rng(3)
crowd = t.HumanCrowd(nav, t._planner(nav), boxes, TaskConfig())
h = hashlib.md5()
for ep in range(3):
    starts = t._starts(nav, rng, 3 - ep % 2, boxes)
    crowd.reset(starts, np.zeros(len(starts)), np.random.default_rng(ep), np.zeros(len(starts), bool))
    for _ in range(100):
        crowd.step(np.array([starts[0][0] + 1.0, starts[0][1]]), np.zeros(2))
        h.update(crowd.positions.tobytes())
print(h.hexdigest())
"""


def test_episodes_do_not_read_freed_memory():
    """Same episodes, different garbage in freed memory (glibc MALLOC_PERTURB_) -> same trajectories.

    Reusing an RVO2 simulator across episodes left freed agents in its kd-tree; the results then
    changed from run to run. In one process the freed memory usually still holds the old values, so only
    a perturbed allocator shows it."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    hashes = set()
    for perturb in ("1", "77"):
        env = {**os.environ, "MALLOC_PERTURB_": perturb, "PYTHONPATH": str(root)}
        out = subprocess.run(
            [sys.executable, "-c", _REUSE_SCRIPT],
            env=env,
            cwd=root,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr[-800:]
        hashes.add(out.stdout.strip())
    assert len(hashes) == 1


# --- crowd golden digest: the compiled step must reproduce the reference behaviour bit for bit -----------
#: sha256 of `_crowd_digest` per case, recorded with the pure-Python crowd step. A change that alters the
#: crowd's behaviour on purpose must say so and update these (`python -m tests.test_humans`). Last
#: updated when a human blocked by the robot started keeping its goals on its own side (docs/TASK.md §4).
CROWD_GOLDEN = {
    "2 humans": "af660e74d77a7de99312289d21ab322e6bd40d13bad55cfdce4a58ec333a15fa",
    "3 humans": "fe0bbdd5b28b73e6ccdbcbee408e48f6dd697b8febb1ca12756eb2b144c20c58",
    "6 in a doorway": "43ce1274934186b466121f7f934c54f399bb20bbdeffe9050cf6a7a7ffcfe161",
}
#: (humans, episodes, steps): a robot that paces, chases and parks by the humans; mixed ignore flags.
CROWD_CASES = {"2 humans": (2, 6, 400), "3 humans": (3, 6, 400), "6 in a doorway": (6, 2, 300)}


class _GridPlanner:
    """A planner that does not depend on scenes/geodesic.py, so the crowd digest guards humans.py alone:
    8-connected Dijkstra over the free cells (no corner cutting), pulled taut with NavGrid.segment_free."""

    def __init__(self, nav):
        from scipy.sparse import csr_matrix

        self.nav = nav
        free = nav.free
        h, w = free.shape
        self.cells = np.argwhere(free)
        self.index = np.full(free.shape, -1)
        self.index[free] = np.arange(len(self.cells))
        rows, cols, weights = [], [], []
        r0, c0 = self.cells[:, 0], self.cells[:, 1]
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            r1, c1 = r0 + dr, c0 + dc
            ok = (r1 >= 0) & (r1 < h) & (c1 >= 0) & (c1 < w)
            ok[ok] &= free[r1[ok], c1[ok]]
            if dr and dc:
                ok[ok] &= free[r0[ok] + dr, c0[ok]] & free[r0[ok], c0[ok] + dc]
            rows.append(self.index[r0[ok], c0[ok]])
            cols.append(self.index[r1[ok], c1[ok]])
            weights.append(np.full(int(ok.sum()), math.hypot(dr, dc)))
        n = len(self.cells)
        self.graph = csr_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), (n, n)
        )

    def path(self, a, b):
        from scipy.sparse.csgraph import dijkstra

        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        (ra, ca), (rb, cb) = self.nav.world_to_cell(a), self.nav.world_to_cell(b)
        ia, ib = self.index[ra, ca], self.index[rb, cb]
        if ia < 0 or ib < 0:
            raise ValueError("off the free space")
        dist, pred = dijkstra(self.graph, directed=False, indices=ia, return_predecessors=True)
        if not np.isfinite(dist[ib]):
            raise ValueError("unreachable")
        chain = [ib]
        while chain[-1] != ia:
            chain.append(pred[chain[-1]])
        pts = [a, *self.nav.cell_to_world(self.cells[chain[::-1][1:-1]]), b]
        out, j = [a], 0
        while j < len(pts) - 1:
            k = j + 1
            while k + 1 < len(pts) and self.nav.segment_free(pts[j], pts[k + 1]):
                k += 1
            out.append(pts[k])
            j = k
        return np.array(out)

    def distance(self, a, b):
        raise NotImplementedError  # HumanCrowd only plans paths


def _crowd_digest(case: str) -> str:
    """sha256 over every published array of the crowd, every step, on fixed episodes."""
    import hashlib

    n, episodes, steps = CROWD_CASES[case]
    doorway = case.startswith("6")
    if doorway:  # two rooms joined by one 1 m doorway: separation and stuck handling every episode
        X, Y = 8.0, 4.0
        boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
        boxes += [_wall(4, 0, 4, 1.5), _wall(4, 2.5, 4, Y)]
        nav = _grid(boxes, X, Y)
    else:
        boxes, nav = house()
    crowd = HumanCrowd(nav, _GridPlanner(nav), boxes, CFG)
    h = hashlib.sha256()
    rng = np.random.default_rng(7)
    for ep in range(episodes):
        starts = _starts(nav, rng, n, boxes, sep=0.7)
        flags = (np.arange(n) + ep) % 3 == 0  # some episodes use both simulators, some one
        crowd.reset(starts, rng.uniform(-math.pi, math.pi, n), np.random.default_rng(ep), flags)
        robot = nav.sample_free(rng, 1)[0]
        for t in range(steps):
            # pace towards a human (chase), then park next to where it was (parked robot)
            k = (t // 100) % n
            aim = crowd.positions[k] + (0.6, 0.0)
            vel = np.zeros(2)
            if t % 100 < 60:
                step = aim - robot
                dist = float(np.linalg.norm(step))
                vel = step / max(dist, 1e-9) * min(CFG.robot_top_speed, dist / CFG.control_timestep)
            robot = robot + vel * CFG.control_timestep
            crowd.step(robot, vel)
            for a in (crowd.positions, crowd.velocities, crowd.yaws, crowd.goals, crowd.goals_reached):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
            for p in crowd.paths:
                h.update(p.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("case", sorted(CROWD_CASES))
def test_crowd_golden_digest_is_unchanged(case):
    assert _crowd_digest(case) == CROWD_GOLDEN[case], (
        "the crowd's fixed rollout changed: an intended behaviour change must say so and update "
        "CROWD_GOLDEN (python -m tests.test_humans); otherwise an optimisation changed results"
    )


if __name__ == "__main__":
    for name in sorted(CROWD_CASES):
        print(f"    {name!r}: {_crowd_digest(name)!r},")


def test_compiled_hypot_is_the_interpreters_math_hypot():
    """The kernels' _py_hypot must equal math.hypot bit for bit (libm's hypot differs in ~0.2% of
    cases); a new interpreter whose math.hypot changed (CPython 3.12 rewrote vector_norm) fails here."""
    from commnav.tasks.humans import _nb_hypot_many

    rng = np.random.default_rng(0)
    a = np.concatenate([rng.normal(size=20000) * s for s in (1e-9, 0.05, 1.0, 30.0, 1e300)])
    b = a * rng.choice([0.0, 1e-3, 0.7, 1.0, 40.0], size=a.shape) * rng.choice([-1.0, 1.0], size=a.shape)
    a[:4], b[:4] = (math.inf, math.nan, 0.0, 5e-324), (1.0, 1.0, 0.0, 5e-324)
    ref = np.array([math.hypot(x, y) for x, y in zip(a.tolist(), b.tolist(), strict=True)])
    got = _nb_hypot_many(a, b)
    np.testing.assert_array_equal(got[1:2], ref[1:2])  # NaN
    assert got[np.arange(len(a)) != 1].tobytes() == ref[np.arange(len(a)) != 1].tobytes()
    assert (np.hypot(a, b) != ref).sum() > 10  # libm's hypot is not it: the port is needed


def test_pair_gate_within_rounding_is_decided_in_python():
    """Two humans whose ends are exactly at the pair threshold: the kernel hands the decision back
    (x*x and CPython's x**2 may differ in the last bit there) and then applies the one it is given."""
    import commnav.tasks.humans as h

    boxes, nav = corridor()
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    crowd.reset(
        np.array([[3.0, 0.75], [5.0, 0.75]]), np.zeros(2), np.random.default_rng(0), np.zeros(2, bool)
    )
    F, IS, WP = crowd._F.copy(), crowd._IS.copy(), crowd._WP
    F[:, [h._OVX, h._OVY]] = 0.0  # both stand: the ends are the positions
    F[1, h._PX] = F[0, h._PX] + math.sqrt(crowd._pair_limit_sq)
    F[1, h._PY] = F[0, h._PY]
    d2 = (F[1, h._PX] - F[0, h._PX]) ** 2
    assert abs(d2 - crowd._pair_limit_sq) <= h._GATE_SLACK
    before = F.copy()
    assert h._move(F, IS, WP, crowd._prm, 100.0, 100.0, -1, 1) == h._ASK_GATE
    np.testing.assert_array_equal(F[:, : h._UY + 1], before[:, : h._UY + 1])  # nothing moved yet
    assert h._move(F, IS, WP, crowd._prm, 100.0, 100.0, 0, 1) == h._MOVED
    F[1, h._PX] += 1.0  # far apart: decided in the kernel
    assert h._move(F, IS, WP, crowd._prm, 100.0, 100.0, -1, 1) == h._MOVED


def test_a_parked_robot_does_not_pin_a_human():
    """A robot parked in the doorway of a small room held the human in it pressed against the
    robot for most of the episode (ORCA stops it at contact; the stuck rule re-planned the same path,
    then drew goals that are nearly all behind the robot). Now it walks off and keeps drawing goals."""
    X, Y = 9.0, 4.0
    boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
    boxes += [_wall(2, 0, 2, 1.5), _wall(2, 2.5, 2, Y)]  # a 2 m room; its 1 m doorway at x = 2
    nav = _grid(boxes, X, Y)
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    robot = np.array([2.15, 2.0])  # parked in the doorway
    clear = CFG.human_radius + CFG.robot_radius + CFG.human_robot_clearance
    stuck_steps = round(CFG.human_stuck_time / CFG.control_timestep)
    for seed in range(3):
        crowd.reset(np.array([[1.0, 1.0]]), np.zeros(1), np.random.default_rng(seed), np.zeros(1, bool))
        crowd.set_goal(0, np.array([6.0, 2.0]))  # behind the robot
        run = longest = 0
        for _ in range(600):
            crowd.step(robot, np.zeros(2))
            pinned = (
                np.linalg.norm(crowd.positions[0] - robot) <= clear + 0.05
                and np.linalg.norm(crowd.velocities[0]) < 0.1
            )
            run = run + 1 if pinned else 0
            longest = max(longest, run)
        # today: held for at most one stuck time (it walks off when it gives up); before: 200+ steps
        assert longest <= 2 * stuck_steps, (seed, longest)
        assert crowd.goals_reached[0] >= 3, (seed, crowd.goals_reached)


def test_a_path_longer_than_the_waypoint_slots_is_followed():
    """Waypoints live in fixed per-human slots (64 at reset) that grow when a longer path comes."""
    boxes, nav = corridor()

    class Dense:  # once asked, 150 collinear waypoints along the corridor (straight segments, all free)
        count = 3

        def path(self, a, b):
            return np.linspace(a, b, self.count)

        def distance(self, a, b):
            return float(np.linalg.norm(np.subtract(b, a)))

    planner = Dense()
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    crowd.reset(np.array([[1.0, 0.75], [9.0, 0.4]]), np.zeros(2), np.random.default_rng(0), np.zeros(2, bool))
    other = crowd.paths[1].copy()
    planner.count = 150
    crowd.set_goal(0, np.array([8.5, 0.75]))
    np.testing.assert_array_equal(crowd.paths[0], np.linspace([1.0, 0.75], [8.5, 0.75], 150)[1:])
    np.testing.assert_array_equal(crowd.paths[1], other)  # the other human's path survived the growth
    for _ in range(200):
        crowd.step(np.array([-100.0, -100.0]), np.zeros(2))
        if crowd.goals_reached[0]:
            break
    assert crowd.goals_reached[0] == 1


def test_walking_off_with_no_way_out_stands_and_retries(scene):
    """Pressed on all four sides (every straight leg closes in on one disc): the human stands, as with no
    reachable goal, and draws a goal again after human_stuck_time."""
    import commnav.tasks.humans as h

    boxes, nav, planner = scene
    crowd = HumanCrowd(nav, planner, boxes, CFG)
    rng = np.random.default_rng(5)
    start = _starts(nav, rng, 1, boxes)
    crowd.reset(start, np.zeros(1), rng, np.zeros(1, bool))
    x, y = start[0]
    ring = [(x + dx, y + dy, 0.6) for dx, dy in ((0.6, 0.0), (-0.6, 0.0), (0.0, 0.6), (0.0, -0.6))]
    crowd._walk_off(0, ring)
    assert crowd._IS[0, h._IDLE] == 1
    np.testing.assert_array_equal(crowd.goals[0], start[0])
    stuck_steps = round(CFG.human_stuck_time / CFG.control_timestep)
    for _ in range(stuck_steps - 1):
        crowd.step(np.array([-100.0, -100.0]), np.zeros(2))
        np.testing.assert_array_equal(crowd.positions[0], start[0])  # stands
    for _ in range(3):
        crowd.step(np.array([-100.0, -100.0]), np.zeros(2))
    assert crowd._IS[0, h._IDLE] == 0 and np.linalg.norm(crowd.goals[0] - start[0]) > 1.0  # retried


def _pressed_against(crowd, robot, steps: int) -> tuple[int, int]:
    """(steps, returns) human 0 spends pressed against a robot parked at `robot`: its centre within 5 cm
    of the robot's enlarged disc; a return is a new bout after at least human_stuck_time apart (the
    measure of docs/results/humans/contact.py)."""
    clear = CFG.human_radius + CFG.robot_radius + CFG.human_robot_clearance
    apart = round(CFG.human_stuck_time / CFG.control_timestep)
    pressed, returns, last = 0, 0, -(10**9)
    for t in range(steps):
        crowd.step(robot, np.zeros(2))
        if np.linalg.norm(crowd.positions[0] - robot) <= clear + 0.05:
            pressed += 1
            returns += t - last > apart
            last = t
    return pressed, returns


def test_a_human_blocked_by_a_parked_robot_stops_coming_back():
    """A robot parked in the doorway of the room a human is in: the planner does not see the robot, so
    before the human remembered where it stood, nearly every new goal (most of the house is behind the
    robot) sent it back to press against it for a stuck time (3 s), ~10 returns and a fifth of the
    episode. Now it keeps its goals on its own side while the robot stays (docs/TASK.md §4)."""
    X, Y = 10.0, 4.0
    boxes = [_wall(0, 0, X, 0), _wall(0, Y, X, Y), _wall(0, 0, 0, Y), _wall(X, 0, X, Y)]
    boxes += [_wall(3, 0, 3, 1.5), _wall(3, 2.5, 3, Y)]  # a 3 m room; its 1 m doorway at x = 3
    nav = _grid(boxes, X, Y)
    crowd = HumanCrowd(nav, _planner(nav), boxes, CFG)
    robot = np.array([3.15, 2.0])
    steps = CFG.max_episode_steps
    for seed in range(3):
        crowd.reset(np.array([[1.0, 1.0]]), np.zeros(1), np.random.default_rng(seed), np.zeros(1, bool))
        pressed, returns = _pressed_against(crowd, robot, steps)
        assert pressed <= 0.05 * steps and returns <= 2, (seed, pressed, returns)
        assert crowd.goals_reached[0] >= 10, (seed, crowd.goals_reached)  # it keeps walking its room
        # The robot moves away: the human forgets and walks the whole house again.
        east = 0.0
        for _ in range(600):
            crowd.step(np.array([8.0, 2.0]), np.zeros(2))
            east = max(east, crowd.positions[0, 0])
        assert east > 4.0, (seed, east)
