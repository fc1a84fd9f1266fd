"""Scripted humans (docs/TASK.md §4): global shortest paths to random goals + ORCA local avoidance.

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
goal once, then draw a new goal. The planner does not see the robot or the other humans, so a human
stuck against one of them (a robot parked in a doorway, two people meeting in one) would be sent
straight back into it, and ORCA, a local method, holds it there: a parked robot pinned humans for whole
episodes (docs/TASK.md §3). So neither the re-plan nor the new goal may lead into a disc the stuck human is in
contact with; if both would, the human walks off to the farthest visible free point that leads away
from it. A human that gave up against the robot also remembers where the robot stood: while the robot
stays there, its goals come from its own side of the robot's disc (``_goal_cells``), else each new goal
behind a parked robot brought it back for another stuck time (docs/TASK.md §4).

Speed: the per-step rules run in two numba kernels over per-human state rows (``_prefer``: waypoints,
shortcuts, stuck test, preferred velocity; ``_move``: safety layer, integration, heading); Python only
talks to RVO2 and the planner. RVO2's visibility query (C++) is asked before the kernel for each
human's current next waypoint unless the grid vetoed that shortcut within the last steps (a pure query,
so asking when the answer is not needed changes nothing); the kernel hands a human back to Python only
for another query, a new goal or a re-plan. The kernels reproduce the former pure-Python step bit for
bit: CPython's ``math.hypot`` (its own correctly rounded algorithm, not libm's ``hypot``) is ported as
``_py_hypot``, and the one ``x ** 2`` (libm ``pow``, which differs from ``x * x`` in the last bit for
~0.1% of inputs) is re-evaluated in Python when the kernel's ``x * x`` lies within rounding of the
threshold.
"""

from __future__ import annotations

import math
from typing import Protocol

import numba
import numpy as np
import pyrvo
from scipy import ndimage

import commnav.jit  # noqa: F401  (prints the one-time compile notice; commnav/jit.py)
from commnav.scenes.config import SLICE_HEIGHTS
from commnav.scenes.navgrid import NavGrid
from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle

#: Goal candidates drawn at once (the first >= human_goal_min_distance away wins, else the farthest),
#: and goals tried when the planner finds no path before the human stands for human_stuck_time:
#: implementation limits, not behaviour.
_GOAL_CANDIDATES = 64
_PLAN_TRIES = 8
#: Goal changes one human may make in one step (a goal reached at once draws the next).
_GOAL_CHANGES = 4
#: Squared-distance slack (m^2) so a move cut exactly to contact is not cut again by rounding.
_ROUNDING = 1e-9
#: The robot agent starts far away until the first step() places it.
_FAR = 1.0e6
#: Waypoint slots per human at reset (grown when a longer path comes).
_PATH_CAPACITY = 64
#: |x*x - x**2| is at most a few ulps: a pair gate this close (m^2) to its threshold is decided in Python.
_GATE_SLACK = 1e-12
#: A stuck human counts the robot or another human as pressing against it within this much (m) of contact.
_CONTACT_SLACK = 0.05
#: A path that starts at contact and leaves must not count as pushing in because of rounding (m).
_APPROACH_SLACK = 1e-3
#: A human that gave up a goal because the robot blocked its way remembers where the robot stood, and
#: draws its goals on its own side of it until the robot has moved this far (m) from there.
_BLOCKED_MEMORY_RANGE = 0.3
#: Goals such a human plans to per draw of candidates, looking for a path that does not graze the robot.
_AVOID_TRIES = 4

# Per-human state rows (one array each for floats and ints, so a kernel call passes few arguments).
# Floats F[i]: position, velocity, yaw, best remaining path length (stuck test), goal, preferred
# velocity; the visibility query to ask before the next step (ask 0/1, from, to, its waypoint k); the
# ORCA velocity of this step; _move's scratch (the ORCA move, the fraction taken, the end point).
_PX, _PY, _VX, _VY, _YAW, _BEST, _GX, _GY, _UX, _UY = range(10)
_QASK, _QAX, _QAY, _QBX, _QBY, _QK = range(10, 16)
_OVX, _OVY = range(16, 18)
_SMX, _SMY, _SFRAC, _SEX, _SEY = range(18, 23)
_NF = 23
#: Columns of `HumanCrowd.state_rows` holding each human's position x, y and yaw (x and y adjacent).
POSE_COLUMNS = (_PX, _PY, _YAW)
# Ints IS[i]: target waypoint k, path length, step of the best progress, re-planned once, idle (no goal
# reachable), last grid veto of a shortcut (waypoint, step), goals reached, ignores the robot, kernel
# phase, goal changes this step, the waypoint whose shortcut RVO2 was asked about and its answer.
_K, _LEN, _TBEST, _REPLANNED, _IDLE, _VETO_K, _VETO_T, _REACHED, _IGNORE, _PHASE, _CHANGES, _VIS_K, _VIS = (
    range(13)
)
_NI = 13
# Kernel phases: where a human is in this step's rules; the last four are requests to Python.
_START, _ADVANCE, _DIRECT, _DONE, _NEED_VIS, _GOAL_REACHED, _STUCK, _IDLE_OVER = range(8)
# Scalar parameters, one float64 vector.
_P_TOL, _P_SPEED, _P_DT, _P_STUCK, _P_RECHECK, _P_RES, _P_OX, _P_OY, _P_MARGIN, _P_HALF = range(10)
_P_CLEAR, _P_PAIR_LIMIT, _P_PAIR_CLEAR, _P_ALPHA, _P_HMIN = range(10, 15)
_NP = 15
# _move's answer: done, or "decide the pair gate in Python" (F's scratch holds the end points).
_MOVED, _ASK_GATE = 0, 1
# Waypoint rows WP[i, j]: x, y, path length from waypoint j to the goal (stuck test).
_WX, _WY, _WSUF = range(3)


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


# --- compiled kernels ---------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def _py_hypot(a: float, b: float) -> float:
    """CPython 3.11's math.hypot(a, b) bit for bit (Modules/mathmodule.c vector_norm: power-of-two
    scaling, Veltkamp-Dekker squaring, compensated sum, one corrected square root). libm's hypot, which
    numba's math.hypot calls, differs in the last bit for ~0.2% of inputs."""
    x0, x1 = abs(a), abs(b)
    if math.isinf(x0) or math.isinf(x1):
        return math.inf
    if math.isnan(x0) or math.isnan(x1):
        return math.nan
    mx = x0 if x0 > x1 else x1
    if mx == 0.0:
        return mx
    max_e = math.frexp(mx)[1]
    csum, frac1, frac2, frac3 = 1.0, 0.0, 0.0, 0.0
    if max_e < -1023:  # subnormal: divide by max instead of scaling
        for v in (x0, x1):
            x = v / mx
            x = x * x
            old = csum
            csum += x
            frac1 += (old - csum) + x
        return mx * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -max_e)
    t27 = 134217729.0  # 2**27 + 1
    for v in (x0, x1):
        x = v * scale
        t = x * t27
        hi = t - (t - x)
        lo = x - hi
        x = hi * hi
        old = csum
        csum += x
        frac1 += (old - csum) + x
        x = 2.0 * hi * lo
        old = csum
        csum += x
        frac2 += (old - csum) + x
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    x = h
    t = x * t27
    hi = t - (t - x)
    lo = x - hi
    x = -hi * hi
    old = csum
    csum += x
    frac1 += (old - csum) + x
    x = -2.0 * hi * lo
    old = csum
    csum += x
    frac2 += (old - csum) + x
    x = -lo * lo
    old = csum
    csum += x
    frac3 += (old - csum) + x
    x = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + x / (2.0 * h)) / scale


@numba.njit(cache=True)
def _nb_hypot_many(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """_py_hypot over arrays (for the test that pins it to the interpreter's math.hypot)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = _py_hypot(a[i], b[i])
    return out


#: tasks.frames.wrap_angle compiled for the kernels (one definition of angle wrapping).
_nb_wrap = numba.njit(cache=True, inline="always")(wrap_angle)


@numba.njit(cache=True)
def _grid_free(clear: np.ndarray, prm: np.ndarray, ax: float, ay: float, bx: float, by: float) -> bool:
    """NavGrid.segment_free (every cell the segment crosses is free, sampled at <= res/2), fast.

    From a sample in a cell whose centre is `c` from the nearest blocked centre, every point closer
    than c - (cell diagonal) lies in a free cell, so the walk jumps that far; near walls it falls back
    to half-cell steps like segment_free. A few lookups in open rooms.
    """
    res, ox, oy = prm[_P_RES], prm[_P_OX], prm[_P_OY]
    margin, half = prm[_P_MARGIN], prm[_P_HALF]
    h, w = clear.shape
    dx, dy = bx - ax, by - ay
    length = _py_hypot(dx, dy)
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


@numba.njit(cache=True, inline="always")
def _contact(ox: float, oy: float, mx: float, my: float, clear: float) -> float:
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


@numba.njit(cache=True, inline="always")
def _set_direct(F: np.ndarray, IS: np.ndarray, WP: np.ndarray, i: int, speed: float, dt: float) -> None:
    """Preferred velocity straight at the current waypoint, slowing to land on it."""
    k = IS[i, _K]
    dx, dy = WP[i, k, 0] - F[i, _PX], WP[i, k, 1] - F[i, _PY]
    d = _py_hypot(dx, dy)
    if d < 1e-9:
        F[i, _UX], F[i, _UY] = 0.0, 0.0
        return
    s = min(speed, d / dt)
    F[i, _UX], F[i, _UY] = dx / d * s, dy / d * s


@numba.njit(cache=True)
def _prefer(F, IS, WP, clear, prm, t: int, fresh: bool) -> int:
    """Preferred velocities F[:, _UX:_UY] of the humans not done yet; returns how many wait for Python.

    Per human: waypoint advance (tolerance, or a shortcut RVO2 and the grid both allow), goal reached,
    stuck test. A human that needs an RVO2 query, a new goal or a re-plan stops with that request as its
    phase; Python serves it and calls again, and the human resumes where it stopped.
    """
    tol, speed, dt = prm[_P_TOL], prm[_P_SPEED], prm[_P_DT]
    stuck, recheck = prm[_P_STUCK], prm[_P_RECHECK]
    waiting = 0
    for i in range(F.shape[0]):
        if fresh:
            IS[i, _PHASE] = _START
        ph = IS[i, _PHASE]
        if ph == _DONE:
            continue
        if ph == _START:
            if IS[i, _IDLE]:
                if t - IS[i, _TBEST] < stuck:
                    F[i, _UX], F[i, _UY] = 0.0, 0.0
                    IS[i, _PHASE] = _DONE
                else:
                    IS[i, _PHASE] = _IDLE_OVER
                    waiting += 1
                continue
            IS[i, _CHANGES] = 0
            ph = _ADVANCE
        if ph == _DIRECT:
            _set_direct(F, IS, WP, i, speed, dt)
            IS[i, _PHASE] = _DONE
            continue
        # _ADVANCE (first time, or resumed after a query / a new goal)
        px, py = F[i, _PX], F[i, _PY]
        k, last = IS[i, _K], IS[i, _LEN] - 1
        wx, wy = WP[i, k, 0], WP[i, k, 1]
        d = _py_hypot(wx - px, wy - py)
        if IS[i, _CHANGES] < _GOAL_CHANGES:
            ask = False
            while k < last:
                if d > tol:  # not at the waypoint: skip it only if the next one is directly reachable
                    # (the grid's recent veto first: then RVO2's answer is not needed, so not asked)
                    if IS[i, _VETO_K] == k and t - IS[i, _VETO_T] < recheck:
                        break
                    if IS[i, _VIS_K] != k:
                        ask = True
                        break
                    if IS[i, _VIS] == 0:
                        break
                    if not _grid_free(clear, prm, px, py, WP[i, k + 1, 0], WP[i, k + 1, 1]):
                        IS[i, _VETO_K], IS[i, _VETO_T] = k, t
                        break
                k += 1
                wx, wy = WP[i, k, 0], WP[i, k, 1]
                d = _py_hypot(wx - px, wy - py)
            IS[i, _K] = k
            if ask:
                IS[i, _PHASE] = _NEED_VIS
                waiting += 1
                continue
            if k == last and d <= tol:
                IS[i, _CHANGES] += 1
                IS[i, _PHASE] = _GOAL_REACHED
                waiting += 1
                continue
        # Stuck test on the remaining path length.
        rem = d + WP[i, k, _WSUF]
        if rem < F[i, _BEST] - tol:
            F[i, _BEST], IS[i, _TBEST] = rem, t
        elif t - IS[i, _TBEST] >= stuck:
            IS[i, _PHASE] = _STUCK
            waiting += 1
            continue
        IS[i, _PHASE] = _DONE
        if d < 1e-9:
            F[i, _UX], F[i, _UY] = 0.0, 0.0
            continue
        s = speed if k < last else min(speed, d / dt)
        F[i, _UX], F[i, _UY] = (wx - px) / d * s, (wy - py) / d * s
    return waiting


@numba.njit(cache=True)
def _fill_queries(F, IS, WP, prm, t_next: int) -> None:
    """The RVO2 visibility query each human's step t_next will probably need (its next waypoint), unless
    the grid vetoed that shortcut recently (the kernel then does not read the answer)."""
    recheck = prm[_P_RECHECK]
    for i in range(F.shape[0]):
        k = IS[i, _K]
        ask = IS[i, _IDLE] == 0 and k < IS[i, _LEN] - 1
        if ask and IS[i, _VETO_K] == k and t_next - IS[i, _VETO_T] < recheck:
            ask = False
        F[i, _QASK] = 1.0 if ask else 0.0
        if ask:
            F[i, _QAX], F[i, _QAY] = F[i, _PX], F[i, _PY]
            F[i, _QBX], F[i, _QBY] = WP[i, k + 1, 0], WP[i, k + 1, 1]
            F[i, _QK] = k


@numba.njit(cache=True)
def _move(F, IS, WP, prm, rx: float, ry: float, gate: int, t_next: int) -> int:
    """ORCA velocities (F[:, _OVX:_OVY]) through the safety layer; integrate, turn, refresh the queries.

    gate: -1 = decide whether any pair ends within contact here, 0/1 = Python decided it; returns
    _ASK_GATE (nothing changed) when the decision lies within rounding of the threshold.
    """
    n = F.shape[0]
    dt, clear = prm[_P_DT], prm[_P_CLEAR]
    for i in range(n):
        mx, my = F[i, _OVX] * dt, F[i, _OVY] * dt
        f = 1.0 if IS[i, _IGNORE] else _contact(F[i, _PX] - rx, F[i, _PY] - ry, mx, my, clear)
        F[i, _SMX], F[i, _SMY], F[i, _SFRAC] = mx, my, f
        F[i, _SEX], F[i, _SEY] = F[i, _PX] + mx * f, F[i, _PY] + my * f
    # Most steps nobody ends within 2 r of anybody: one squared-distance test per pair.
    if gate < 0:
        limit = prm[_P_PAIR_LIMIT]
        gate = 0
        for i in range(n):
            for j in range(i + 1, n):
                dx, dy = F[i, _SEX] - F[j, _SEX], F[i, _SEY] - F[j, _SEY]
                g = dx * dx + dy * dy
                if abs(g - limit) <= _GATE_SLACK:
                    return _ASK_GATE
                if g < limit:
                    gate = 1
    if gate:
        _separate(F, prm[_P_PAIR_CLEAR])
    alpha, hmin = prm[_P_ALPHA], prm[_P_HMIN]
    for i in range(n):
        ux, uy = F[i, _SMX] * F[i, _SFRAC], F[i, _SMY] * F[i, _SFRAC]
        F[i, _PX] += ux
        F[i, _PY] += uy
        vx, vy = ux / dt, uy / dt
        F[i, _VX], F[i, _VY] = vx, vy
        if _py_hypot(vx, vy) > hmin:
            yaw = F[i, _YAW]
            F[i, _YAW] = _nb_wrap(yaw + alpha * _nb_wrap(math.atan2(vy, vx) - yaw))
    _fill_queries(F, IS, WP, prm, t_next)
    return _MOVED


@numba.njit(cache=True)
def _separate(F, clear: float) -> None:
    """Shrink the move fractions in place until no pair of humans ends closer than `clear` while approaching.

    ORCA gives up human-human constraints when walls make its program infeasible (three people in a
    doorway), which lets discs overlap by centimetres; this layer forbids that. Shrinking only pulls a
    human back along its own step towards its last position, so it terminates: after 2N scaling sweeps
    both humans of a pair still in conflict stand still for this step (each such sweep stops at least
    one more human, and a pair that both stand cannot conflict).
    """
    n = F.shape[0]
    sweep = 0
    while True:
        conflict = False
        for i in range(n):
            for j in range(i + 1, n):
                rx = F[i, _SMX] * F[i, _SFRAC] - F[j, _SMX] * F[j, _SFRAC]
                ry = F[i, _SMY] * F[i, _SFRAC] - F[j, _SMY] * F[j, _SFRAC]
                t = _contact(F[i, _PX] - F[j, _PX], F[i, _PY] - F[j, _PY], rx, ry, clear)
                if t < 1.0:
                    conflict = True
                    if sweep < 2 * n:
                        F[i, _SFRAC] *= t
                        F[j, _SFRAC] *= t
                    else:
                        F[i, _SFRAC] = 0.0
                        F[j, _SFRAC] = 0.0
        if not conflict:
            return
        sweep += 1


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
        tol = float(cfg.waypoint_tolerance)
        stuck_steps = max(1, round(cfg.human_stuck_time / self._dt))
        # After the grid vetoes a shortcut, ask again only once the human has walked ~one tolerance.
        recheck_steps = max(1, math.ceil(tol / (self._speed * self._dt)))
        self._pair_limit_sq = (2.0 * self._r) ** 2 - _ROUNDING
        res = float(navgrid.resolution)
        prm = np.zeros(_NP)
        prm[[_P_TOL, _P_SPEED, _P_DT, _P_STUCK, _P_RECHECK]] = (
            tol,
            self._speed,
            self._dt,
            stuck_steps,
            recheck_steps,
        )
        prm[[_P_RES, _P_OX, _P_OY, _P_MARGIN, _P_HALF]] = (
            res,
            float(navgrid.origin[0]),
            float(navgrid.origin[1]),
            res * math.sqrt(2.0),
            0.5 * res,
        )
        prm[[_P_CLEAR, _P_PAIR_LIMIT, _P_PAIR_CLEAR]] = (
            self._r + self._robot_r,
            self._pair_limit_sq,
            2.0 * self._r,
        )
        prm[_P_ALPHA] = 1.0 - math.exp(-self._dt / max(cfg.human_yaw_time_constant, 1e-9))
        prm[_P_HMIN] = float(cfg.human_heading_min_speed)
        self._prm = prm
        self._polys = box_obstacles(boxes)
        corners = np.array(self._polys, dtype=np.float64).reshape(-1, 4, 2)
        self._box_lo, self._box_hi = corners.min(axis=1), corners.max(axis=1)
        # Nearest free cell of every cell: a start that ORCA pushed just off the free grid is snapped
        # onto it for planning (the real position is kept as the path's first point).
        _, idx = ndimage.distance_transform_edt(~navgrid.free, return_indices=True)
        self._nearest_free = np.stack(idx, axis=-1)
        # Clearance (m) of each free cell centre to the nearest blocked one (the border counts as
        # blocked): lets the grid segment test skip whole stretches instead of sampling every half cell.
        padded = np.pad(navgrid.free, 1, constant_values=False)
        self._clearance = np.ascontiguousarray(
            ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * navgrid.resolution
        )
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
        self._robot_xy: tuple[float, float] | None = None  # known from the first step on
        # Per human: where the robot stood when it blocked that human's way (None: not blocked), and
        # the goal cells on the human's side of that robot (cached per robot position and region).
        self._blocked_at: list[tuple[float, float] | None] = [None] * n
        self._side_cells: dict = {}
        F = self._F = np.zeros((n, _NF))
        F[:, _PX], F[:, _PY] = pos[:, 0], pos[:, 1]
        F[:, _YAW] = [wrap_angle(a) for a in yaw.tolist()]
        F[:, _BEST] = math.inf
        IS = self._IS = np.zeros((n, _NI), dtype=np.int64)
        IS[:, _IGNORE] = ign
        IS[:, _VETO_K] = IS[:, _VIS_K] = -1
        self._WP = np.zeros((n, _PATH_CAPACITY, 3))
        self._ign = ign.tolist()
        self._ignore_arr = self._frozen(ign.copy())

        # Fresh simulators every episode: RVO2's agent kd-tree keeps pointers to the agents it was built
        # with and only grows, so clearing and re-adding agents to a reused simulator reads freed memory
        # (seen as run-to-run differences from the second episode in a house on).
        self._sims.clear()
        # Only the simulators some human needs this episode are built/stepped.
        self._active = []
        xy = pos.tolist()
        for with_robot in (True, False):
            if any((not f) if with_robot else f for f in self._ign):
                sim = self._sim(with_robot)
                for i in range(n):
                    sim.add_agent((xy[i][0], xy[i][1]))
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
        _fill_queries(F, IS, self._WP, self._prm, self._t)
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
                f"no path from human {i} at {self._F[i, _PX]:.2f},{self._F[i, _PY]:.2f} to goal {g.tolist()}"
            )
        self._IS[i, _REPLANNED] = self._IS[i, _IDLE] = 0
        _fill_queries(self._F, self._IS, self._WP, self._prm, self._t)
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

    def _set_path(self, i: int, pts: list[tuple[float, float]], suffix: list[float]) -> None:
        """Install waypoints (first = the human's position) and their remaining lengths; target = 1."""
        m = len(pts)
        if m > self._WP.shape[1]:  # a longer path than any so far: grow every human's slots
            cap = max(m, 2 * self._WP.shape[1])
            wp = np.zeros((self._n, cap, 3))
            wp[:, : self._WP.shape[1]] = self._WP
            self._WP = wp
        self._WP[i, :m, _WX : _WY + 1] = pts
        self._WP[i, :m, _WSUF] = suffix
        IS = self._IS
        IS[i, _LEN], IS[i, _K], IS[i, _TBEST] = m, 1, self._t
        IS[i, _VIS_K] = -1  # a new path: the RVO2 answer asked for the old one does not apply
        self._F[i, _BEST] = math.inf

    def _plan(self, i: int, goal: tuple[float, float]) -> bool:
        """Path from the human's position to goal; False when the planner finds none."""
        start = (float(self._F[i, _PX]), float(self._F[i, _PY]))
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
        self._F[i, _GX], self._F[i, _GY] = float(goal[0]), float(goal[1])
        self._set_path(i, pts, suffix)
        return True

    def _new_goal(self, i: int) -> None:
        p = self._F[i, _PX : _PY + 1].copy()
        cells = self._goal_cells(i)
        # While the robot blocks this human's way, a goal whose path grazes the robot's disc is passed
        # over (the first one planned is kept if every candidate's does): ORCA holds the human there.
        avoid = [(*self._robot_xy, self._r + self._robot_r)] if cells is not self._free_cells else []
        fallback = None
        for _ in range(_PLAN_TRIES):
            pick = cells[self._rng.integers(0, len(cells), size=_GOAL_CANDIDATES)]
            jitter = self._rng.uniform(-0.5, 0.5, size=(_GOAL_CANDIDATES, 2)) * self.navgrid.resolution
            cand = self.navgrid.cell_to_world(pick) + jitter
            d = np.linalg.norm(cand - p, axis=1)
            ok = np.flatnonzero(d >= self.cfg.human_goal_min_distance)
            goals = cand[ok[:_AVOID_TRIES] if avoid else ok[:1]] if len(ok) else cand[[int(np.argmax(d))]]
            for g in goals:  # (tiny house: the farthest candidate)
                if not self._plan(i, (float(g[0]), float(g[1]))):
                    continue
                if avoid and self._pushes_into(i, avoid):
                    fallback = fallback or (float(g[0]), float(g[1]))
                    continue
                self._IS[i, _REPLANNED] = self._IS[i, _IDLE] = 0
                return
        if fallback is not None and self._plan(i, fallback):
            self._IS[i, _REPLANNED] = self._IS[i, _IDLE] = 0
            return
        # Nowhere reachable (e.g. pushed into a pocket): stand still and try again after human_stuck_time.
        start = (float(p[0]), float(p[1]))
        self._F[i, _GX], self._F[i, _GY] = start
        self._set_path(i, [start, start], [0.0, 0.0])
        self._IS[i, _IDLE] = 1

    def _goal_cells(self, i: int) -> np.ndarray:
        """The free cells human i draws goals from: all of them, except while the robot still stands
        where it blocked this human's way: then those the human reaches without passing the robot's
        disc. (The planner does not see the robot, so a goal behind a robot parked in a doorway would
        send the human back to press against it, one stuck time per goal, for the whole episode.)"""
        spot = self._blocked_at[i]
        if spot is None:
            return self._free_cells
        rx, ry = self._robot_xy
        if math.hypot(rx - spot[0], ry - spot[1]) > _BLOCKED_MEMORY_RANGE:
            self._blocked_at[i] = None  # the robot moved: the way may be open again
            return self._free_cells
        g = self.navgrid
        labels, nearest = self._side_labels(spot)
        rc = np.clip(g.world_to_cell(self._F[i, _PX : _PY + 1]), 0, np.array(g.free.shape) - 1)
        side = int(labels[tuple(nearest[rc[0], rc[1]])])  # the human stands at contact, just outside
        key = (spot, side)
        if key not in self._side_cells:
            self._side_cells[key] = np.argwhere(labels == side)
        return self._side_cells[key]

    def _side_labels(self, spot: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Regions (4-connected, like the planner's) of the free grid with the robot's enlarged disc at
        `spot` taken out (a cell of slack: a gap the human's centre only just fits through is closed),
        and for every cell the nearest cell of a region."""
        key = ("labels", spot)
        if key not in self._side_cells:
            g = self.navgrid
            rows, cols = np.indices(g.free.shape)
            x, y = g.cell_to_world(np.stack([rows, cols], axis=-1)).transpose(2, 0, 1)
            reach = self._r + self._robot_r + g.resolution
            open_ = g.free & (np.hypot(x - spot[0], y - spot[1]) > reach)
            if not open_.any():  # the disc covers the whole house: no side to keep to
                open_ = g.free
            _, idx = ndimage.distance_transform_edt(~open_, return_indices=True)
            self._side_cells[key] = (ndimage.label(open_)[0], np.stack(idx, axis=-1))
        return self._side_cells[key]

    # --- being stuck ---------------------------------------------------------------------------------
    def _unstick(self, i: int) -> None:
        """Human i made no progress for human_stuck_time: re-plan once, then a new goal, then walk off."""
        IS = self._IS
        blockers = self._blockers(i)
        if self._robot_blocks(i):
            self._blocked_at[i] = self._robot_xy  # from now on its goals stay on its side (_goal_cells)
            live = set(self._blocked_at)  # drop the regions of spots no human remembers (memory)
            self._side_cells = {k: v for k, v in self._side_cells.items() if k[0] in live or k[1] in live}
        goal = (float(self._F[i, _GX]), float(self._F[i, _GY]))
        if not IS[i, _REPLANNED] and self._plan(i, goal) and not self._pushes_into(i, blockers):
            IS[i, _REPLANNED] = 1
            return
        self._new_goal(i)
        if blockers and not IS[i, _IDLE] and self._pushes_into(i, blockers):
            # ORCA also holds the human off the walls it touches: the way off must leave those too
            self._walk_off(i, blockers + self._wall_contacts(i))

    def _robot_blocks(self, i: int) -> bool:
        """Human i (not ignoring the robot) is pressed against the robot's enlarged disc."""
        if self._robot_xy is None or self._ign[i]:
            return False
        rx, ry = self._robot_xy
        px, py = float(self._F[i, _PX]), float(self._F[i, _PY])
        return math.hypot(px - rx, py - ry) <= self._r + self._robot_r + _CONTACT_SLACK

    def _blockers(self, i: int) -> list[tuple[float, float, float]]:
        """(x, y, contact distance) of the discs human i is pressed against: the robot (unless i ignores
        it) and other humans, within _CONTACT_SLACK of contact."""
        F = self._F
        px, py = float(F[i, _PX]), float(F[i, _PY])
        out = []
        if self._robot_blocks(i):
            out.append((*self._robot_xy, self._r + self._robot_r))
        for j, (qx, qy) in enumerate(F[:, _PX : _PY + 1].tolist()):
            if j != i and math.hypot(px - qx, py - qy) <= 2.0 * self._r + _CONTACT_SLACK:
                out.append((qx, qy, 2.0 * self._r))
        return out

    def _wall_contacts(self, i: int) -> list[tuple[float, float, float]]:
        """(x, y, human radius) of the nearest point of each box footprint human i touches."""
        p = self._F[i, _PX : _PY + 1]
        near = np.clip(p, self._box_lo, self._box_hi)
        touching = np.linalg.norm(near - p, axis=1) <= self._r + _CONTACT_SLACK
        return [(x, y, self._r) for x, y in near[touching].tolist()]

    def _pushes_into(self, i: int, blockers: list, pts: np.ndarray | None = None) -> bool:
        """True when the path (default: human i's current one) comes closer to a blocker than the human
        is now, inside the blocker's contact distance: walking it means pushing into that disc."""
        if not blockers:
            return False
        if pts is None:
            pts = self._WP[i, : self._IS[i, _LEN], _WX : _WY + 1]
        a, ab = pts[:-1], pts[1:] - pts[:-1]
        length2 = np.maximum((ab * ab).sum(axis=1), 1e-18)
        for cx, cy, clear in blockers:
            c = np.array([cx, cy])
            u = np.clip(((c - a) * ab).sum(axis=1) / length2, 0.0, 1.0)
            closest = float(np.linalg.norm(a + ab * u[:, None] - c, axis=1).min())
            if closest < min(float(np.linalg.norm(pts[0] - c)), clear) - _APPROACH_SLACK:
                return True
        return False

    def _walk_off(self, i: int, blockers: list) -> None:
        """Goal = the farthest of the drawn candidates that is visible in a straight free line and leads
        away from the blockers; none in _PLAN_TRIES draws: stand and try again after human_stuck_time."""
        F, IS = self._F, self._IS
        start = (float(F[i, _PX]), float(F[i, _PY]))
        sx, sy = (float(v) for v in self._snap(start))
        for _ in range(_PLAN_TRIES):
            pick = self._free_cells[self._rng.integers(0, len(self._free_cells), size=_GOAL_CANDIDATES)]
            jitter = self._rng.uniform(-0.5, 0.5, size=(_GOAL_CANDIDATES, 2)) * self.navgrid.resolution
            cand = self.navgrid.cell_to_world(pick) + jitter
            d = np.linalg.norm(cand - np.array(start), axis=1)
            for k in np.argsort(-d, kind="stable").tolist():
                if d[k] <= self._prm[_P_TOL]:
                    break
                gx, gy = float(cand[k, 0]), float(cand[k, 1])
                leg = np.array([start, (gx, gy)])
                if self._grid_segment_free(sx, sy, gx, gy) and not self._pushes_into(i, blockers, leg):
                    F[i, _GX], F[i, _GY] = gx, gy
                    self._set_path(i, [start, (gx, gy)], [math.hypot(gx - start[0], gy - start[1]), 0.0])
                    IS[i, _REPLANNED] = IS[i, _IDLE] = 0
                    return
        F[i, _GX], F[i, _GY] = start
        self._set_path(i, [start, start], [0.0, 0.0])
        IS[i, _IDLE] = 1

    def _grid_segment_free(self, ax: float, ay: float, bx: float, by: float) -> bool:
        """NavGrid.segment_free (every cell the segment crosses is free, sampled at <= res/2), fast."""
        return bool(_grid_free(self._clearance, self._prm, ax, ay, bx, by))

    # --- stepping --------------------------------------------------------------------------------
    def _preferred(self) -> None:
        """Preferred velocities into F[:, _UX:_UY]: the kernel, serving its requests until all are done."""
        F, IS, WP = self._F, self._IS, self._WP
        r, t = self._r, self._t
        # The RVO2 shortcut query of each human's current next waypoint, asked up front.
        for i, q in enumerate(F.tolist()):
            if q[_QASK]:
                IS[i, _VIS] = self._sim_of[i].query_visibility((q[_QAX], q[_QAY]), (q[_QBX], q[_QBY]), r)
                IS[i, _VIS_K] = int(q[_QK])
        waiting = _prefer(F, IS, WP, self._clearance, self._prm, t, True)
        while waiting:
            for i, phase in enumerate(IS[:, _PHASE].tolist()):
                if phase == _NEED_VIS:
                    k = int(IS[i, _K])
                    a = (float(F[i, _PX]), float(F[i, _PY]))
                    b = (float(self._WP[i, k + 1, 0]), float(self._WP[i, k + 1, 1]))
                    IS[i, _VIS] = self._sim_of[i].query_visibility(a, b, r)
                    IS[i, _VIS_K] = k
                    IS[i, _PHASE] = _ADVANCE
                elif phase == _GOAL_REACHED:
                    IS[i, _REACHED] += 1
                    self._new_goal(i)
                    IS[i, _PHASE] = _ADVANCE
                elif phase == _STUCK:
                    self._unstick(i)
                    IS[i, _PHASE] = _DIRECT
                elif phase == _IDLE_OVER:
                    self._new_goal(i)
                    if IS[i, _IDLE]:
                        F[i, _UX] = F[i, _UY] = 0.0
                        IS[i, _PHASE] = _DONE
                    else:
                        IS[i, _CHANGES] = 0
                        IS[i, _PHASE] = _ADVANCE
            # _new_goal/_plan may have grown the waypoint slots
            WP = self._WP
            waiting = _prefer(F, IS, WP, self._clearance, self._prm, t, False)

    def step(self, robot_xy: np.ndarray, robot_velocity_xy: np.ndarray) -> None:
        """Advance every human by one control step; the robot is at robot_xy moving at robot_velocity_xy."""
        if self._n == 0:
            raise RuntimeError(
                "HumanCrowd.step() before reset(): call reset(positions, yaws, rng, ignore_robot)"
            )
        n = self._n
        rx, ry = float(robot_xy[0]), float(robot_xy[1])
        self._robot_xy = (rx, ry)
        self._preferred()
        F = self._F
        state = F.tolist()
        for with_robot, sim in self._active:
            set_p, set_v, set_pref = (
                sim.set_agent_position,
                sim.set_agent_velocity,
                sim.set_agent_pref_velocity,
            )
            for i in range(n):
                row = state[i]
                set_p(i, (row[_PX], row[_PY]))
                set_v(i, (row[_VX], row[_VY]))
                set_pref(i, (row[_UX], row[_UY]))
            if with_robot:
                rv = (float(robot_velocity_xy[0]), float(robot_velocity_xy[1]))
                sim.set_agent_position(self._robot_id, (rx, ry))
                # (its preferred velocity is not set: RVO2 computes every new velocity from the current
                # ones before it moves anybody, and the robot agent's own new velocity is overwritten)
                sim.set_agent_velocity(self._robot_id, rv)
            sim.do_step()
        vel = [sim.get_agent_velocity(i) for i, sim in enumerate(self._sim_of)]
        F[:, _OVX : _OVY + 1] = [(v.x, v.y) for v in vel]  # one write instead of 2 N element writes
        if _move(F, self._IS, self._WP, self._prm, rx, ry, -1, self._t + 1) == _ASK_GATE:
            # A pair ends within rounding of contact: decide with the reference expression (libm pow).
            ex, ey = F[:, _SEX].tolist(), F[:, _SEY].tolist()
            limit = self._pair_limit_sq
            gate = any((ex[i] - ex[j]) ** 2 + (ey[i] - ey[j]) ** 2 < limit for i, j in self._pairs)
            _move(F, self._IS, self._WP, self._prm, rx, ry, int(gate), self._t + 1)
        self._t += 1
        self._publish()

    # --- state -----------------------------------------------------------------------------------
    @staticmethod
    def _frozen(a: np.ndarray) -> np.ndarray:
        a.flags.writeable = False
        return a

    def _publish(self) -> None:
        self._cache: dict[str, np.ndarray] = {}  # arrays are copied out on first access after a change

    def _array(self, name: str, cols) -> np.ndarray:
        a = self._cache.get(name)
        if a is None:
            a = self._cache[name] = self._frozen(self._F[:, cols].copy())
        return a

    @property
    def num_humans(self) -> int:
        return self._n

    @property
    def state_rows(self) -> np.ndarray:
        """The crowd's live float state rows (N, ...), poses at `POSE_COLUMNS`: read in place, no copy,
        by the crowd-only simulator (tasks.comm_sampled), for which `positions` / `yaws` (copies) cost 15%
        of a step. Read-only by contract: the next `step` overwrites it."""
        return self._F

    @property
    def positions(self) -> np.ndarray:
        return self._array("p", slice(_PX, _PY + 1))

    @property
    def velocities(self) -> np.ndarray:
        return self._array("v", slice(_VX, _VY + 1))

    @property
    def yaws(self) -> np.ndarray:
        return self._array("yaw", _YAW)

    @property
    def goals(self) -> np.ndarray:
        return self._array("goal", slice(_GX, _GY + 1))

    @property
    def ignore_robot(self) -> np.ndarray:
        return self._ignore_arr

    @property
    def goals_reached(self) -> np.ndarray:
        return self._IS[:, _REACHED].copy()

    @property
    def paths(self) -> list[np.ndarray]:
        """Per human, the waypoints still ahead (current target first, goal last), shape (K_i, 2)."""
        return [
            self._WP[i, k:m, _WX : _WY + 1].copy()
            for i, (k, m) in enumerate(self._IS[:, [_K, _LEN]].tolist())
        ]
