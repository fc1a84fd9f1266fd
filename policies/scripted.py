"""Scripted baselines: a ceiling (oracle), a map-based searcher with and without talking.

- `oracle`: privileged target pose + map; drives the geodesic path to the target and follows it in
  the middle of the task's follow band (1-2 m by default), facing it. An upper bound.
- `explorer`: no communication; privileged map (the house's navigation grid: a real robot would build
  it first). Sweeps the house frontier by frontier (nearest unseen free space), walks up to every
  person it sees to identify them, then follows the target.
- `explorer-comm`: the same, and it also uses the bystanders' answers: after a message it heads for
  the target estimate derived geometrically from S (last-seen location carried forward along the
  seen direction for x_t steps at walking speed), re-planning on every new message.
All use obs_mode "state": the `humans` rows are what a perfect person detector + tracker reports. Each
declares its env and privileged grants in `env_spec` (policies/base.py): the oracle "target_pose" and
"map", the explorers "map".
"""

from __future__ import annotations

import math

import numpy as np

from commnav.policies.base import MapView, Policy, drive_towards, face_and_hold
from commnav.scenes.config import CORNER_INSET_CELLS, SNAP_DISTANCE_CELLS
from commnav.tasks import comm as comm_lib
from commnav.tasks.config import TaskConfig
from commnav.tasks.env_spec import (
    COMM,
    GPS_COMPASS,
    HUMANS,
    HUMANS_HISTORY,
    TARGET_IDENTIFIED,
    TARGET_POSE,
    EnvSpec,
)
from commnav.tasks.frames import rotate_from_frame, to_world_xy, wrap_angle

#: The follow controller's dead zone (m) around the middle of the band: at most this, at most a quarter
#: of the band's width (a narrow band would otherwise be left inside the dead zone).
FOLLOW_TOLERANCE = 0.25
#: Within the band's far edge + this margin (m) of the target the oracle holds the band instead of
#: path-following.
ORACLE_HOLD_MARGIN = 0.5
#: Keep-out distance from bystanders while driving (centre to centre) *(ours)*.
BYSTANDER_CLEARANCE = 1.0
#: Replan a path after this many steps even if the goal did not change.
REPLAN_EVERY = 10
#: Coarse cell (m) of the explorers' seen-map.
SEEN_CELL = 0.5
#: A waypoint is passed within this distance.
WAYPOINT_REACHED = 0.3
#: Step (m) of the dead-reckoning march along a bystander's seen direction.
CARRY_STEP = 0.1
#: A search anchored on a bystander's estimate looks at unseen space within this radius (m) first.
ANCHOR_RADIUS = 5.0
#: Cells this close (m) to a bystander's path count as searched when it has not seen the target.
PATH_CLEAR_RADIUS = 1.5
#: Humans closer than this (m) with the facing condition count as checked (trigger range is 2 m).
CHECK_DISTANCE = 1.6
#: Unseen cells ranked by straight-line distance, of which the geodesically nearest is the next frontier.
FRONTIER_CANDIDATES = 8
#: How far (cells) the geodesic service may move one end of a query onto free space (scenes/geodesic.py
#: `_snap`: the snap reach, then the corner inset on each axis): a geodesic is never shorter than the
#: straight line minus twice this.
SNAP_REACH_CELLS = SNAP_DISTANCE_CELLS + 2 * CORNER_INSET_CELLS


def carry_along(navgrid, start, heading, length: float, step: float = CARRY_STEP, dtype=None) -> np.ndarray:
    """The dead reckoning of docs/TASK.md §6 (last seen + direction x time x speed): `start` moved `length`
    metres along `heading`, stopped before the first non-free cell (people turn at walls: the free point
    before the wall is the better guess). The march direction is `heading` / |heading| in `dtype` (default:
    heading's own); `start` is returned as given when it does not move. The explorer-comm marches in
    float32, the asker in float64: their committed results depend on it."""
    norm = float(np.hypot(*heading))
    if norm == 0 or length <= 0:
        return start
    steps = np.arange(1, int(length / step) + 1) * step
    if len(steps) == 0:
        return start
    points = start + steps[:, None] * (np.asarray(heading, dtype=dtype) / norm)
    blocked = np.flatnonzero(~navgrid.is_free(points))
    last = len(points) if len(blocked) == 0 else blocked[0]
    return start if last == 0 else points[last - 1]


def follow_setpoint(cfg: TaskConfig) -> tuple[float, float]:
    """(distance, tolerance) the follow controller holds: the middle of the task's `follow_band` (docs/
    TASK.md §9), so `--set follow_band=...` moves the scripted policies with the success test."""
    lo, hi = cfg.follow_band
    return (lo + hi) / 2, min(FOLLOW_TOLERANCE, (hi - lo) / 4)


def nearest_free_point(navgrid, robot: np.ndarray) -> np.ndarray:
    """World centre of the free navigation-grid cell nearest to the robot."""
    cells = navgrid.cell_to_world(np.argwhere(navgrid.free))
    return cells[int(np.argmin(np.hypot(*(cells - robot[:2]).T)))]


class PathFollower:
    """Follows geodesic paths to a goal, re-planning when the goal moves or every few steps."""

    def __init__(self, map_view: MapView):
        self.map = map_view
        self.goal: np.ndarray | None = None
        self.path: np.ndarray | None = None
        self.age = 0

    def set_goal(self, goal: np.ndarray, robot: np.ndarray, tolerance: float = 0.3) -> None:
        if self.goal is None or np.hypot(*(goal - self.goal)) > tolerance or self.age >= REPLAN_EVERY:
            self.goal = np.asarray(goal, dtype=np.float64)
            try:
                path = self.map.geodesic.path(robot[:2], self.goal)
            except ValueError:  # an end off the free space (pressed into a wall): steer straight at it
                path = None
            self.path = None if path is None or len(path) == 0 else np.asarray(path)
            self.age = 0

    def action(self, robot: np.ndarray) -> np.ndarray:
        self.age += 1
        if self.path is None:
            return drive_towards(robot, self.goal)
        while len(self.path) > 1 and np.hypot(*(self.path[0] - robot[:2])) < WAYPOINT_REACHED:
            self.path = self.path[1:]
        return drive_towards(robot, self.path[0] if len(self.path) > 1 else self.path[-1])

    def reached(self, robot: np.ndarray, radius: float = 0.5) -> bool:
        return self.goal is not None and np.hypot(*(self.goal - robot[:2])) < radius


def avoid_bystanders(action: np.ndarray, rel_positions: list[np.ndarray]) -> np.ndarray:
    """Stop forward motion (and back off) when a non-target person is close ahead."""
    for rel in rel_positions:
        dist = math.hypot(rel[0], rel[1])
        if dist < BYSTANDER_CLEARANCE and rel[0] > 0 and abs(math.atan2(rel[1], rel[0])) < math.pi / 2.5:
            action = action.copy()
            action[0] = -0.5 if dist < 0.8 * BYSTANDER_CLEARANCE else min(action[0], 0.0)
    return action


class OraclePolicy(Policy):
    env_spec = EnvSpec.parse("state", "none", privileged=("target_pose", "map"))

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg or TaskConfig()
        self.follow_distance, self.follow_tolerance = follow_setpoint(self.cfg)
        self.hold_range = self.cfg.follow_band[1] + ORACLE_HOLD_MARGIN

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        super().reset(seed, map_view)
        self.follower = PathFollower(map_view)

    def act(self, obs: dict, info: dict) -> np.ndarray:
        robot = self.map_view.robot_world_pose(obs[GPS_COMPASS])
        rel = obs[TARGET_POSE][:2]
        target = to_world_xy(*rel, robot)
        dist = math.hypot(rel[0], rel[1])
        others = [h[-1, :2] for k, h in enumerate(obs[HUMANS_HISTORY]) if np.hypot(*(h[-1, :2] - rel)) > 1e-6]
        # Close by, hold the band facing the target whatever the grid says: the inflated grid calls a
        # clear view blocked near walls, and path-following would then drive into the target itself.
        if dist < self.hold_range:
            return avoid_bystanders(face_and_hold(rel, self.follow_distance, self.follow_tolerance), others)
        self.follower.set_goal(target, robot)
        return avoid_bystanders(self.follower.action(robot), others)


class SeenMap:
    """Which coarse cells of the free space the robot has had in view (range, FOV, line of sight)."""

    def __init__(self, map_view: MapView, cfg: TaskConfig):
        grid = map_view.navgrid
        self.grid = grid
        self.cfg = cfg
        h, w = grid.free.shape
        step = max(1, int(round(SEEN_CELL / grid.resolution)))
        rows, cols = np.mgrid[step // 2 : h : step, step // 2 : w : step]
        free = grid.free[rows, cols]
        self.cells = grid.cell_to_world(np.stack([rows[free], cols[free]], axis=-1))
        self.seen = np.zeros(len(self.cells), dtype=bool)
        self.snap_slack = 2 * SNAP_REACH_CELLS * grid.resolution

    def update(self, robot: np.ndarray) -> None:
        # Only unseen cells can change (a seen cell stays seen), so only they are measured: the same
        # marks as over every cell, for a cost that falls as the house gets seen.
        unseen = np.flatnonzero(~self.seen)
        offset = self.cells[unseen] - robot[:2]
        dist = np.hypot(offset[:, 0], offset[:, 1])
        bearing = wrap_angle(np.arctan2(offset[:, 1], offset[:, 0]) - robot[2])
        half = math.radians(self.cfg.depth_hfov_deg) / 2
        candidates = unseen[(dist < self.cfg.depth_max_range) & (np.abs(bearing) < half)]
        near = unseen[dist < 1.0]
        if len(candidates):
            self.seen[candidates[self.grid.segments_free(robot[:2], self.cells[candidates])]] = True
        self.seen[near] = True

    def mark_near(self, points: np.ndarray, radius: float) -> None:
        """Mark cells within `radius` of any of `points` (world, (K, 2)) as seen."""
        d = np.hypot(self.cells[:, None, 0] - points[None, :, 0], self.cells[:, None, 1] - points[None, :, 1])
        self.seen |= (d < radius).any(axis=1)

    def frontier(self, robot: np.ndarray, geodesic, prefer: np.ndarray | None = None) -> np.ndarray | None:
        """The unseen cell to visit next: nearest by straight line (then geodesic), or nearest `prefer`."""
        unseen = np.flatnonzero(~self.seen)
        if len(unseen) == 0:
            return None
        anchor = robot[:2] if prefer is None else prefer
        straight = np.hypot(*(self.cells[unseen] - anchor).T)
        ranked = np.argsort(straight)[:FRONTIER_CANDIDATES]
        order = unseen[ranked]
        dists = []
        for i, line in zip(order.tolist(), straight[ranked].tolist(), strict=True):
            # Ranked by straight line, and a geodesic is at least the line minus the snap slack: once
            # that bound passes the best geodesic so far no later candidate can win, so the answer is
            # the one the full list gives, for fewer queries.
            if dists and line - self.snap_slack > min(dists):
                break
            dists.append(geodesic.distance(anchor, self.cells[i]))
        best = order[int(np.argmin(dists))]
        if not np.isfinite(min(dists)):
            self.seen[order] = True  # unreachable leftovers: stop chasing them
            return self.frontier(robot, geodesic, prefer)
        return self.cells[best]


class ExplorerPolicy(Policy):
    env_spec = EnvSpec.parse("state", "none", privileged=("map",))
    uses_messages = False

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg or TaskConfig()
        # The comm vector's layout follows the env's path_length: build the policy with the env's cfg.
        self.layout = comm_lib.message_layout(self.cfg)
        self.follow_distance, self.follow_tolerance = follow_setpoint(self.cfg)

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        super().reset(seed, map_view)
        self.follower = PathFollower(map_view)
        self.seen = SeenMap(map_view, self.cfg)
        self.checked: set[int] = set()
        self.target_index: int | None = None
        self.target_last_seen: np.ndarray | None = None
        self.estimate: np.ndarray | None = None
        self.anchor: np.ndarray | None = None

    # The explorer's decision list, in priority order.
    def act(self, obs: dict, info: dict) -> np.ndarray:
        robot = self.map_view.robot_world_pose(obs[GPS_COMPASS])
        self.seen.update(robot)
        rows = obs[HUMANS]
        visible = [k for k in range(len(rows)) if rows[k, 0] > 0]
        identified = obs[TARGET_IDENTIFIED][0] > 0
        if identified and self.target_index is None:
            marked = [k for k in visible if rows[k, 4] > 0]
            if marked:
                self.target_index = marked[0]
        self._mark_checked(rows, visible)
        if self.uses_messages:
            self._read_message(obs, robot)
        others = [rows[k, 1:3] for k in visible if k != self.target_index]

        if self.target_index is not None and self.target_index in visible:  # follow
            rel = rows[self.target_index, 1:3]
            self.target_last_seen = to_world_xy(*rel, robot)
            return avoid_bystanders(face_and_hold(rel, self.follow_distance, self.follow_tolerance), others)
        if self.target_index is not None and self.target_last_seen is not None:  # lost it: last seen spot
            if not self.follower.reached(robot, 0.7) or self.follower.goal is None:
                self.follower.set_goal(self.target_last_seen, robot)
                if not self.follower.reached(robot, 0.7):
                    return avoid_bystanders(self.follower.action(robot), others)
            self.target_last_seen = None
        unchecked = [k for k in visible if k not in self.checked and k != self.target_index]
        if unchecked and self.target_index is None:  # walk up to a person to ask / identify
            k = min(unchecked, key=lambda i: rows[i, 3])
            rel = rows[k, 1:3]
            if rows[k, 3] < 2.5:
                return face_and_hold(rel, 1.2)
            self.follower.set_goal(to_world_xy(*rel, robot), robot, tolerance=0.5)
            return self.follower.action(robot)
        if self.estimate is not None:  # a bystander's hint
            if self.follower.reached(robot, 1.0):
                self.estimate = None
            else:
                self.follower.set_goal(self.estimate, robot)
                return avoid_bystanders(self.follower.action(robot), others)
        goal = self.search_goal(robot)
        if goal is None:  # off the navigation grid: nothing is reachable, head back onto free space
            return avoid_bystanders(
                drive_towards(robot, nearest_free_point(self.map_view.navgrid, robot)), others
            )
        self.follower.set_goal(goal, robot, tolerance=0.6)
        return avoid_bystanders(self.follower.action(robot), others)

    def search_goal(self, robot: np.ndarray) -> np.ndarray | None:
        """The next unseen place to look at, or None when the robot is off the navigation grid.

        The grid is inflated by the human radius, so the (narrower) robot can drive into gaps people
        cannot pass (between furniture and a wall): from there every geodesic is infinite.
        """
        goal = self.seen.frontier(robot, self.map_view.geodesic, prefer=self.anchor)
        if goal is not None and self.anchor is not None and np.hypot(*(goal - self.anchor)) > ANCHOR_RADIUS:
            self.anchor = None  # the hinted area is searched: back to the nearest frontier
            goal = self.seen.frontier(robot, self.map_view.geodesic)
        if goal is None:  # everything seen: start the sweep again
            self.seen.seen[:] = False
            goal = self.seen.frontier(robot, self.map_view.geodesic)
        return goal

    def _mark_checked(self, rows: np.ndarray, visible: list[int]) -> None:
        for k in visible:
            rel = rows[k, 1:3]
            dist = rows[k, 3]
            if dist < CHECK_DISTANCE and rel[0] / max(dist, 1e-6) > 0.7:
                self.checked.add(k)

    def _read_message(self, obs: dict, robot: np.ndarray) -> None:
        msg = obs.get(COMM)
        if msg is None:
            return
        L = self.layout
        L.check(msg)
        if msg[L["valid"]][0] < 1:
            return
        age = int(msg[L["age"]][0])
        if age != 0:
            return  # not new
        sx, sy, syaw = msg[L["speaker_pose"]]
        speaker = np.array([*to_world_xy(sx, sy, robot), robot[2] + syaw])
        if msg[L["x_h"]][0] < 1:
            # "I haven't seen them" (over my last path_length steps): where the speaker walked is
            # unlikely to hold the target, so the sweep skips it. A masked (zero) path says nothing.
            path = msg[L["x_p"]].reshape(-1, 3)[:, :2]
            path = path[np.any(path != 0.0, axis=1)]
            if len(path):
                self.seen.mark_near(np.array([to_world_xy(*p, speaker) for p in path]), PATH_CLEAR_RADIUS)
            return
        x_t = float(msg[L["x_t"]][0])
        x_l = msg[L["x_l"]]
        x_d = msg[L["x_d"]]
        seen_at = self._snap(to_world_xy(*x_l[:2], speaker))
        heading = np.array(rotate_from_frame(x_d[0], x_d[1], speaker[2]))
        self.estimate = carry_along(
            self.map_view.navgrid, seen_at, heading, x_t * self.cfg.walking_speed * self.cfg.control_timestep
        )
        self.anchor = self.estimate

    def _snap(self, xy: np.ndarray) -> np.ndarray:
        """Nearest free point: a dead-reckoned estimate may fall inside a wall or outside the house."""
        grid = self.map_view.navgrid
        if grid.is_free(xy):
            return xy
        cells = np.argwhere(grid.free)
        world = grid.cell_to_world(cells)
        return world[int(np.argmin(np.hypot(*(world - xy).T)))]


class ExplorerCommPolicy(ExplorerPolicy):
    env_spec = ExplorerPolicy.env_spec.with_comm("structured")
    uses_messages = True
