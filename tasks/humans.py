"""Scripted humans (TASK_SPEC 4): global shortest paths to random goals + ORCA local avoidance.

Each human walks along ``planner.path(position, goal)`` to a uniformly random free point of the
navigation grid, then draws the next goal, for the whole episode. Local motion is ORCA (RVO2 via
``pyrvo``) among the humans, with the house's walls and furniture boxes as static polygon obstacles
and the robot as one more agent.

Ignoring the robot: RVO2 has no per-agent neighbour filter, so the crowd keeps up to two simulators
over the same static obstacles: ``sim_robot`` holds every human plus a robot agent, ``sim_blind``
holds every human only. Before each step both get the same human positions, velocities and preferred
velocities (the state is owned here in float64, not by RVO2's float32 copy); a human that ignores
the robot takes its new velocity from ``sim_blind``, the others from ``sim_robot``. Human-human
avoidance is therefore reciprocal in both, and only the robot's presence differs. A simulator no
human uses this episode is not stepped.

Hard safety layer after ORCA (each cut only shortens a human's step along itself, so walls stay safe):
- the robot does not run ORCA, while ORCA leaves each side of a pair half of the avoidance, so a
  non-ignoring human would close in on a robot that does not yield: its step is cut where it would
  enter the robot's disc (the robot may still drive into a human: that is the robot's collision);
- when walls make ORCA's program infeasible (people meeting in a doorway) RVO2 relaxes the human-human
  constraints and discs overlap by a few cm: pairs that would end overlapping are cut to contact.

Waypoints: the target waypoint advances when within ``cfg.waypoint_tolerance`` or when the one after
it is directly reachable: RVO2's visibility query against the boxes as a cheap pre-filter (it rejects
segments that cross a box; its radius test is partial), then the nav grid's segment test.
Stuck (no ``waypoint_tolerance`` of path progress for ``cfg.human_stuck_time``): re-plan to the same
goal once, then draw a new goal.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import pyrvo
from scipy import ndimage

from scenes.config import SLICE_HEIGHTS
from scenes.navgrid import NavGrid
from tasks.config import TaskConfig

#: Goal candidates drawn at once (the first >= human_goal_min_distance away wins, else the farthest),
#: and goals tried when the planner finds no path before the human stands for human_stuck_time:
#: implementation limits, not behaviour.
_GOAL_CANDIDATES = 64
_PLAN_TRIES = 8
#: Squared-distance slack (m^2) so a move cut exactly to contact is not cut again by rounding.
_ROUNDING = 1e-9
#: The robot agent starts far away until the first step() places it.
_FAR = 1.0e6


class Planner(Protocol):
    """What HumanCrowd needs of scenes.geodesic.GeodesicService."""

    #: (K, 2) waypoints, first = a, last = b, straight segments free; ValueError when b is unreachable.
    def path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray: ...

    def distance(self, a: np.ndarray, b: np.ndarray) -> float: ...


def sample_ignore_flags(rng: np.random.Generator, n: int, cfg: TaskConfig) -> np.ndarray:
    """Per-human "ignores the robot for the whole episode" flags, each True with cfg.ignore_robot_prob."""
    if not 0.0 <= cfg.ignore_robot_prob <= 1.0:
        raise ValueError(f"ignore_robot_prob must lie in [0, 1] (got {cfg.ignore_robot_prob})")
    return rng.random(int(n)) < cfg.ignore_robot_prob


def box_obstacles(boxes: list[dict]) -> list[list[tuple[float, float]]]:
    """Counter-clockwise footprint rectangles of the boxes a walking human meets.

    A box counts unless it hangs entirely above the highest footprint slice height, where the occupancy
    grid (and so the planner) does not see it either: a lintel above a doorway blocks neither. (The
    builder's boxes all stand on the floor; their tops are not compared with the slices, since a top
    rounded to just below a slice height must still count.)
    """
    polys = []
    for k, box in enumerate(boxes):
        try:
            x, y, z = (float(v) for v in box["pos"])
            hx, hy, hz = (float(v) for v in box["size"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"box {k} is malformed ({box!r}): each box needs 'pos' [x,y,z] and 'size' [hx,hy,hz] "
                "(half sizes), as in meta.json"
            ) from exc
        if hx <= 0.0 or hy <= 0.0:
            continue
        if z - hz >= max(SLICE_HEIGHTS):
            continue
        polys.append([(x - hx, y - hy), (x + hx, y - hy), (x + hx, y + hy), (x - hx, y + hy)])
    return polys


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HumanCrowd:
    """N kinematic humans; see the module docstring for the model.

    State after reset()/step(): ``positions (N,2)``, ``velocities (N,2)``, ``yaws (N,)``,
    ``goals (N,2)``, ``ignore_robot (N,)``, ``goals_reached (N,)`` (goals reached so far this episode),
    ``paths`` (per human, the waypoints still ahead, for visualisation). Arrays are read-only and
    replaced every step, so a reference kept by the caller stays a snapshot.
    """

    def __init__(self, navgrid: NavGrid, planner: Planner, boxes: list[dict], cfg: TaskConfig):
        if cfg.walking_speed <= 0.0:
            raise ValueError(f"human walking speed must be > 0 (got {cfg.walking_speed}): check human_speed")
        self.navgrid = navgrid
        self.planner = planner
        self.cfg = cfg
        self._dt = float(cfg.control_timestep)
        self._speed = float(cfg.walking_speed)
        self._r = float(cfg.human_radius)
        self._robot_r = float(cfg.robot_radius + cfg.human_robot_clearance)
        self._tol = float(cfg.waypoint_tolerance)
        self._stuck_steps = max(1, round(cfg.human_stuck_time / self._dt))
        # After the grid vetoes a shortcut, ask again only once the human has walked ~one tolerance.
        self._recheck_steps = max(1, math.ceil(self._tol / (self._speed * self._dt)))
        self._pair_limit_sq = (2.0 * self._r) ** 2 - _ROUNDING
        self._yaw_alpha = 1.0 - math.exp(-self._dt / max(cfg.human_yaw_time_constant, 1e-9))
        self._heading_speed = float(cfg.human_heading_min_speed)
        self._polys = box_obstacles(boxes)
        # Nearest free cell of every cell: a start that ORCA pushed just off the free grid is snapped
        # onto it for planning (the real position is kept as the path's first point).
        _, idx = ndimage.distance_transform_edt(~navgrid.free, return_indices=True)
        self._nearest_free = np.stack(idx, axis=-1)
        # Clearance (m) of each free cell centre to the nearest blocked one (the border counts as
        # blocked): lets _grid_segment_free skip whole stretches instead of sampling every half cell.
        padded = np.pad(navgrid.free, 1, constant_values=False)
        self._clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * navgrid.resolution
        # NavGrid.sample_free's draw on cached free cells (it re-lists them per call: ~0.2 ms a goal).
        self._free_cells = np.argwhere(navgrid.free)
        if len(self._free_cells) == 0:
            raise ValueError("navigation grid has no free cell: humans need somewhere to walk")
        self._sims: dict[bool, pyrvo.RVOSimulator] = {}
        self._n = 0
        self._rng: np.random.Generator | None = None

    # --- simulators ----------------------------------------------------------------------------
    def _sim(self, with_robot: bool) -> pyrvo.RVOSimulator:
        sim = self._sims.get(with_robot)
        if sim is None:
            c = self.cfg
            sim = pyrvo.RVOSimulator(
                self._dt,
                c.orca_neighbor_dist,
                c.orca_max_neighbors,
                c.orca_time_horizon,
                c.orca_time_horizon_obst,
                self._r,
                self._speed,
            )
            for poly in self._polys:
                sim.add_obstacle(poly)
            sim.process_obstacles()
            self._sims[with_robot] = sim
        return sim

    # --- episode ---------------------------------------------------------------------------------
    def reset(
        self,
        positions: np.ndarray,
        yaws: np.ndarray,
        rng: np.random.Generator,
        ignore_robot: np.ndarray,
    ) -> None:
        """Start an episode: place the humans, fix who ignores the robot, draw first goals from rng."""
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) < 1:
            raise ValueError(f"positions must have shape (N, 2) with N >= 1 (got {pos.shape})")
        n = len(pos)
        yaw = np.asarray(yaws, dtype=np.float64).reshape(-1)
        ign = np.asarray(ignore_robot, dtype=bool).reshape(-1)
        if len(yaw) != n or len(ign) != n:
            raise ValueError(
                f"yaws ({len(yaw)}) and ignore_robot ({len(ign)}) must have one entry per human ({n})"
            )
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator (got {type(rng).__name__})")
        self._n, self._rng, self._t = n, rng, 0
        self._px, self._py = pos[:, 0].tolist(), pos[:, 1].tolist()
        self._vx, self._vy = [0.0] * n, [0.0] * n
        self._yaw = [_wrap(a) for a in yaw.tolist()]
        self._ign = ign.tolist()
        self._ignore_arr = self._frozen(ign.copy())
        self._reached = [0] * n
        self._goal = [(0.0, 0.0)] * n
        self._path: list[list[tuple[float, float]]] = [[] for _ in range(n)]
        self._suffix: list[list[float]] = [[] for _ in range(n)]
        self._k = [0] * n
        self._best = [math.inf] * n
        self._t_best = [0] * n
        self._replanned = [False] * n
        self._idle = [False] * n  # no path found to any goal: standing until the next try
        self._veto = [(-1, 0)] * n  # (waypoint index, step) of the last grid veto of a shortcut

        # Fresh simulators every episode: RVO2's agent kd-tree keeps pointers to the agents it was built
        # with and only grows, so clearing and re-adding agents to a reused simulator reads freed memory
        # (seen as run-to-run differences from the second episode in a house on).
        self._sims.clear()
        # Only the simulators some human needs this episode are built/stepped.
        self._active = []
        for with_robot in (True, False):
            if any((not f) if with_robot else f for f in self._ign):
                sim = self._sim(with_robot)
                for i in range(n):
                    sim.add_agent((self._px[i], self._py[i]))
                if with_robot:
                    # The robot agent never runs ORCA usefully: no neighbours, no speed.
                    self._robot_id = sim.add_agent(
                        (_FAR, _FAR),
                        0.0,
                        0,
                        self.cfg.orca_time_horizon,
                        self.cfg.orca_time_horizon_obst,
                        self._robot_r,
                        0.0,
                    )
                self._active.append((with_robot, sim))
        self._sim_of = [self._sims[not f] for f in self._ign]
        self._pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        for i in range(n):
            self._new_goal(i)
        self._publish()

    def set_goal(self, i: int, goal: np.ndarray) -> None:
        """Send human i to `goal` now (scripted scenarios, tests); it draws random goals afterwards."""
        if not 0 <= i < self._n:
            raise IndexError(
                f"human index {i} out of range: the crowd has {self._n} humans (call reset first)"
            )
        g = np.asarray(goal, dtype=np.float64).reshape(2)
        if not bool(self.navgrid.is_free(g)):
            raise ValueError(
                f"goal {g.tolist()} is not a free navigation-grid point: pick one from sample_free"
            )
        if not self._plan(i, (float(g[0]), float(g[1]))):
            raise ValueError(
                f"no path from human {i} at {self._px[i]:.2f},{self._py[i]:.2f} to goal {g.tolist()}"
            )
        self._replanned[i] = self._idle[i] = False
        self._publish()

    # --- planning ------------------------------------------------------------------------------
    def _snap(self, p: tuple[float, float]) -> np.ndarray:
        a = np.array(p, dtype=np.float64)
        g = self.navgrid
        rc = g.world_to_cell(a)
        if bool(g.in_bounds(rc)) and g.free[rc[0], rc[1]]:
            return a
        h, w = g.free.shape
        rc = np.clip(rc, 0, [h - 1, w - 1])
        return g.cell_to_world(self._nearest_free[rc[0], rc[1]])

    def _plan(self, i: int, goal: tuple[float, float]) -> bool:
        """Path from the human's position to goal; False when the planner finds none."""
        start = (self._px[i], self._py[i])
        s = self._snap(start)
        try:
            path = np.asarray(self.planner.path(s, np.array(goal)), dtype=np.float64)
        except ValueError:  # GeodesicService's "unreachable" (another 4-connected region of the grid)
            return False
        if path.ndim != 2 or path.shape[1:] != (2,) or len(path) == 0 or not np.isfinite(path).all():
            return False
        pts = [start] + [(float(x), float(y)) for x, y in path[1:]]
        if len(pts) == 1:  # start == goal
            pts.append((float(goal[0]), float(goal[1])))
        # suffix[k] = path length from waypoint k to the goal, for the stuck test.
        seg = [math.hypot(pts[j + 1][0] - pts[j][0], pts[j + 1][1] - pts[j][1]) for j in range(len(pts) - 1)]
        suffix = [0.0] * len(pts)
        for j in range(len(pts) - 2, -1, -1):
            suffix[j] = suffix[j + 1] + seg[j]
        self._goal[i] = (float(goal[0]), float(goal[1]))
        self._path[i], self._suffix[i], self._k[i] = pts, suffix, 1
        self._best[i], self._t_best[i] = math.inf, self._t
        return True

    def _new_goal(self, i: int) -> None:
        p = np.array([self._px[i], self._py[i]])
        for _ in range(_PLAN_TRIES):
            pick = self._free_cells[self._rng.integers(0, len(self._free_cells), size=_GOAL_CANDIDATES)]
            jitter = self._rng.uniform(-0.5, 0.5, size=(_GOAL_CANDIDATES, 2)) * self.navgrid.resolution
            cand = self.navgrid.cell_to_world(pick) + jitter
            d = np.linalg.norm(cand - p, axis=1)
            ok = np.flatnonzero(d >= self.cfg.human_goal_min_distance)
            g = cand[ok[0]] if len(ok) else cand[int(np.argmax(d))]  # tiny house: the farthest candidate
            if self._plan(i, (float(g[0]), float(g[1]))):
                self._replanned[i] = self._idle[i] = False
                return
        # Nowhere reachable (e.g. pushed into a pocket): stand still and try again after human_stuck_time.
        start = (self._px[i], self._py[i])
        self._goal[i] = start
        self._path[i], self._suffix[i], self._k[i] = [start, start], [0.0, 0.0], 1
        self._best[i], self._t_best[i], self._idle[i] = math.inf, self._t, True

    def _shortcut(self, i: int, k: int, px: float, py: float) -> bool:
        """True when waypoint k+1 is directly reachable from (px, py), so waypoint k can be skipped."""
        nxt = self._path[i][k + 1]
        if not self._sim_of[i].query_visibility((px, py), nxt, self._r):
            return False
        vk, vt = self._veto[i]
        if vk == k and self._t - vt < self._recheck_steps:
            return False
        if self._grid_segment_free(px, py, nxt[0], nxt[1]):
            return True
        self._veto[i] = (k, self._t)
        return False

    def _grid_segment_free(self, ax: float, ay: float, bx: float, by: float) -> bool:
        """NavGrid.segment_free (every cell the segment crosses is free, sampled at <= res/2), fast.

        From a sample in a cell whose centre is `c` from the nearest blocked centre, every point closer
        than c - (cell diagonal) lies in a free cell, so the walk jumps that far; near walls it falls back
        to half-cell steps like segment_free. Pure-Python scalars: a few lookups in open rooms.
        """
        g = self.navgrid
        res, ox, oy = g.resolution, g.origin[0], g.origin[1]
        h, w = g.free.shape
        clear = self._clearance
        margin, half = res * math.sqrt(2.0), 0.5 * res
        dx, dy = bx - ax, by - ay
        length = math.hypot(dx, dy)
        ux, uy = (dx / length, dy / length) if length > 0.0 else (0.0, 0.0)
        s = 0.0
        while True:
            x, y = ax + ux * s, ay + uy * s
            col, row = math.floor((x - ox) / res), math.floor((y - oy) / res)
            if not (0 <= row < h and 0 <= col < w):
                return False
            c = clear[row, col]
            if c <= 0.0:
                return False
            if s >= length:
                return True
            s = min(length, s + max(c - margin, half))

    # --- stepping --------------------------------------------------------------------------------
    def _preferred(self, i: int) -> tuple[float, float]:
        """Preferred velocity of human i; advances waypoints, draws goals and handles being stuck."""
        if self._idle[i]:
            if self._t - self._t_best[i] < self._stuck_steps:
                return 0.0, 0.0
            self._new_goal(i)
            if self._idle[i]:
                return 0.0, 0.0
        px, py = self._px[i], self._py[i]
        tol = self._tol
        for _ in range(4):  # at most a few goal changes in one step
            path, k = self._path[i], self._k[i]
            last = len(path) - 1
            while True:
                wx, wy = path[k]
                d = math.hypot(wx - px, wy - py)
                if k < last and (d <= tol or self._shortcut(i, k, px, py)):
                    k += 1
                    continue
                break
            self._k[i] = k
            if k == last and d <= tol:
                self._reached[i] += 1
                self._new_goal(i)
                continue
            break
        # Stuck test on the remaining path length.
        rem = d + self._suffix[i][k]
        if rem < self._best[i] - tol:
            self._best[i], self._t_best[i] = rem, self._t
        elif self._t - self._t_best[i] >= self._stuck_steps:
            if not self._replanned[i] and self._plan(i, self._goal[i]):
                self._replanned[i] = True
            else:
                self._new_goal(i)
            return self._preferred_direct(i)
        if d < 1e-9:
            return 0.0, 0.0
        speed = self._speed if k < len(self._path[i]) - 1 else min(self._speed, d / self._dt)
        return (wx - px) / d * speed, (wy - py) / d * speed

    def _preferred_direct(self, i: int) -> tuple[float, float]:
        wx, wy = self._path[i][self._k[i]]
        dx, dy = wx - self._px[i], wy - self._py[i]
        d = math.hypot(dx, dy)
        if d < 1e-9:
            return 0.0, 0.0
        s = min(self._speed, d / self._dt)
        return dx / d * s, dy / d * s

    def step(self, robot_xy: np.ndarray, robot_velocity_xy: np.ndarray) -> None:
        """Advance every human by one control step; the robot is at robot_xy moving at robot_velocity_xy."""
        if self._n == 0:
            raise RuntimeError(
                "HumanCrowd.step() before reset(): call reset(positions, yaws, rng, ignore_robot)"
            )
        n, dt = self._n, self._dt
        px, py, vx, vy = self._px, self._py, self._vx, self._vy
        prefs = [self._preferred(i) for i in range(n)]
        rx, ry = float(robot_xy[0]), float(robot_xy[1])
        for with_robot, sim in self._active:
            set_p, set_v, set_pref = (
                sim.set_agent_position,
                sim.set_agent_velocity,
                sim.set_agent_pref_velocity,
            )
            for i in range(n):
                set_p(i, (px[i], py[i]))
                set_v(i, (vx[i], vy[i]))
                set_pref(i, prefs[i])
            if with_robot:
                rv = (float(robot_velocity_xy[0]), float(robot_velocity_xy[1]))
                sim.set_agent_position(self._robot_id, (rx, ry))
                sim.set_agent_velocity(self._robot_id, rv)
                sim.set_agent_pref_velocity(self._robot_id, rv)
            sim.do_step()
        # Each human's move this step, then the fraction of it actually taken (hard safety layer).
        vel = [sim.get_agent_velocity(i) for i, sim in enumerate(self._sim_of)]
        mx = [v.x * dt for v in vel]
        my = [v.y * dt for v in vel]
        clear = self._r + self._robot_r
        frac = [
            1.0 if ign else _contact_fraction(px[i] - rx, py[i] - ry, mx[i], my[i], clear)
            for i, ign in enumerate(self._ign)
        ]
        # Most steps nobody ends within 2 r of anybody: one squared-distance test per pair, no call.
        ex = [px[i] + mx[i] * frac[i] for i in range(n)]
        ey = [py[i] + my[i] * frac[i] for i in range(n)]
        limit = self._pair_limit_sq
        if any((ex[i] - ex[j]) ** 2 + (ey[i] - ey[j]) ** 2 < limit for i, j in self._pairs):
            _separate(px, py, mx, my, frac, 2.0 * self._r, self._pairs)
        alpha, hmin = self._yaw_alpha, self._heading_speed
        for i in range(n):
            ux, uy = mx[i] * frac[i], my[i] * frac[i]
            px[i] += ux
            py[i] += uy
            vx[i], vy[i] = ux / dt, uy / dt
            if math.hypot(vx[i], vy[i]) > hmin:
                yaw = self._yaw[i]
                self._yaw[i] = _wrap(yaw + alpha * _wrap(math.atan2(vy[i], vx[i]) - yaw))
        self._t += 1
        self._publish()

    # --- state -----------------------------------------------------------------------------------
    @staticmethod
    def _frozen(a: np.ndarray) -> np.ndarray:
        a.flags.writeable = False
        return a

    def _publish(self) -> None:
        self._cache: dict[str, np.ndarray] = {}  # arrays are built on first access after a change

    def _array(self, name: str, build) -> np.ndarray:
        a = self._cache.get(name)
        if a is None:
            a = self._cache[name] = self._frozen(np.asarray(build(), dtype=np.float64))
        return a

    @property
    def num_humans(self) -> int:
        return self._n

    @property
    def positions(self) -> np.ndarray:
        return self._array("p", lambda: np.column_stack((self._px, self._py)))

    @property
    def velocities(self) -> np.ndarray:
        return self._array("v", lambda: np.column_stack((self._vx, self._vy)))

    @property
    def yaws(self) -> np.ndarray:
        return self._array("yaw", lambda: self._yaw)

    @property
    def goals(self) -> np.ndarray:
        return self._array("goal", lambda: np.reshape(self._goal, (self._n, 2)))

    @property
    def ignore_robot(self) -> np.ndarray:
        return self._ignore_arr

    @property
    def goals_reached(self) -> np.ndarray:
        return np.array(self._reached, dtype=np.int64)

    @property
    def paths(self) -> list[np.ndarray]:
        """Per human, the waypoints still ahead (current target first, goal last), shape (K_i, 2)."""
        return [
            np.array(p[k:], dtype=np.float64).reshape(-1, 2) for p, k in zip(self._path, self._k, strict=True)
        ]


def _contact_fraction(ox: float, oy: float, mx: float, my: float, clear: float) -> float:
    """Fraction in [0, 1] of the move (mx, my) from offset (ox, oy) before the distance first reaches `clear`.

    1 when the move ends outside `clear` or does not close in; 0 when it starts inside and closes in.
    """
    ex, ey = ox + mx, oy + my
    if ex * ex + ey * ey >= clear * clear - _ROUNDING:
        return 1.0
    a = mx * mx + my * my
    b = ox * mx + oy * my
    if a < 1e-18 or b >= 0.0:  # not approaching: ORCA's own push-out, or sliding away
        return 1.0
    c = ox * ox + oy * oy - clear * clear
    if c <= 0.0:
        return 0.0
    return max(0.0, (-b - math.sqrt(max(b * b - a * c, 0.0))) / a)


def _separate(px: list, py: list, mx: list, my: list, frac: list, clear: float, pairs: list) -> None:
    """Shrink the move fractions in place until no pair of humans ends closer than `clear` while approaching.

    ORCA gives up human-human constraints when walls make its program infeasible (three people in a
    doorway), which lets discs overlap by centimetres; this layer forbids that. Shrinking only pulls a
    human back along its own step towards its last position, so it terminates: after 2N scaling sweeps
    both humans of a pair still in conflict stand still for this step (each such sweep stops at least
    one more human, and a pair that both stand cannot conflict).
    """
    n = len(px)
    sweep = 0
    while True:
        conflict = False
        for i, j in pairs:
            rx = mx[i] * frac[i] - mx[j] * frac[j]
            ry = my[i] * frac[i] - my[j] * frac[j]
            t = _contact_fraction(px[i] - px[j], py[i] - py[j], rx, ry, clear)
            if t < 1.0:
                conflict = True
                if sweep < 2 * n:
                    frac[i] *= t
                    frac[j] *= t
                else:
                    frac[i] = frac[j] = 0.0
        if not conflict:
            return
        sweep += 1
