"""Reward terms (docs/TASK.md §8) and per-episode metrics (docs/TASK.md §9). Pure Python, no simulator.

Step convention: ``step`` / ``t`` is the env's elapsed step count after the step (1 for the first
env step; the oracle may also be fed t = 0 at reset). Distances are geodesic metres from the caller.
"""

from __future__ import annotations

import math

from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle

__all__ = [
    "EPISODE_METRIC_KEYS",
    "PAPER_METRICS",
    "REWARD_TERMS",
    "EpisodeMetrics",
    "OracleMinimum",
    "found",
    "reward_terms",
    "turn_then_move_steps",
]

#: The metrics of docs/TASK.md §9, in the order of the paper's tables.
PAPER_METRICS = ("S", "S_steps", "SPS", "F", "CR", "CR_T", "ES")
#: Every key of :meth:`EpisodeMetrics.finalize` (= `info["episode_metrics"]`), in its order: the one
#: list the evaluation harness checks episodes against and the results files are laid out by.
EPISODE_METRIC_KEYS = (
    *PAPER_METRICS,
    "oracle_min_steps",
    "messages",
    "any_message",
    "identified",
    "comm_error_mean",
    "steps",
    "found_steps",
)


def found(geodesic_distance: float, facing_cos: float, cfg: TaskConfig) -> bool:
    """Spec 9: geodesic robot-target distance in [follow_band] (closed) and facing cos > found_cos."""
    lo, hi = cfg.follow_band
    return lo <= geodesic_distance <= hi and facing_cos > cfg.found_cos


#: Keys of :func:`reward_terms` (besides "total", their sum).
REWARD_TERMS = ("slack", "distance", "facing", "wall_collision", "human_collision", "success")


def reward_terms(
    d: float,
    d_prev: float | None,
    facing_cos: float,
    first_step: bool,
    new_wall_collision: bool,
    human_collision: bool,
    success_now: bool,
    cfg: TaskConfig,
) -> dict[str, float]:
    """Spec 8 reward, term by term, plus "total" = their sum.

    distance: +band_reward for lo <= d < hi, +(d - d_prev) below the band, +(d_prev - d) above it.
    facing: facing_coef * cos when d < facing_range. Both are 0 on the first step (d_prev may then be
    None) and when d or d_prev is not finite (an unreachable geodesic must not poison the return with inf).
    """
    lo, hi = cfg.follow_band
    distance = facing = 0.0
    if not first_step and d_prev is not None and math.isfinite(d) and math.isfinite(d_prev):
        if lo <= d < hi:
            distance = cfg.band_reward
        elif d < lo:
            distance = d - d_prev
        else:
            distance = d_prev - d
        if d < cfg.facing_range:
            facing = cfg.facing_coef * facing_cos
    terms = {
        "slack": cfg.slack_reward,
        "distance": distance,
        "facing": facing,
        "wall_collision": cfg.wall_collision_penalty if new_wall_collision else 0.0,
        "human_collision": cfg.human_collision_penalty if human_collision else 0.0,
        "success": cfg.success_reward if success_now else 0.0,
    }
    terms["total"] = sum(terms.values())
    return terms


def turn_then_move_steps(path, start_yaw: float, target_xy, cfg: TaskConfig) -> float:
    """Steps a turn-then-move robot needs from the start of ``path`` to be "found" by a target standing
    at ``target_xy`` (the path's end): within the follow band (geodesic, closed) and facing it
    (cos > found_cos). Habitat 3.0's social-nav oracle (``_compute_robot_to_human_min_step``).

    The robot turns in place at cfg.max_angular_per_step (rad per step) to face the next path segment,
    then drives it at cfg.max_linear_per_step (m per step), and so on along the geodesic ``path``
    ((K, 2) world points, first = the robot's start, last = the target); once its remaining geodesic
    is in the band it turns in place until it faces the target. It may stop anywhere in the band (the
    best point is searched every half step and at every path vertex). Turning and driving times add up
    as real numbers (a step may hold a partial turn or move): the caller rounds the total up once, so
    this is the turn-then-move robot's minimum. Inside the band's inner edge from the start it turns to
    face the target and backs straight off (walls ignored). Returns a float number of steps.
    """
    v, w = cfg.max_linear_per_step, cfg.max_angular_per_step
    lo, hi = cfg.follow_band
    tx, ty = float(target_xy[0]), float(target_xy[1])
    half = math.acos(cfg.found_cos)  # facing holds while |bearing - heading| < half

    def deficit(x: float, y: float, heading: float) -> float:
        """Turn (rad) still needed at (x, y) with ``heading`` to face the target."""
        if x == tx and y == ty:
            return math.pi  # no direction to face (and outside the band anyway)
        return max(0.0, abs(wrap_angle(math.atan2(ty - y, tx - x) - heading)) - half)

    pts = [(float(p[0]), float(p[1])) for p in path]
    # Segments of positive length: (start x, start y, heading, length, arc length at start).
    segs = []
    arc = 0.0
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        if length > 0.0:
            segs.append((x0, y0, math.atan2(y1 - y0, x1 - x0), length, arc))
            arc += length
    total = arc
    sx, sy = pts[0]
    if total < lo:  # inside the inner edge: face the target, back straight off
        return deficit(sx, sy, start_yaw) / w + (lo - total) / v
    s_lo, s_hi = max(0.0, total - hi), total - lo
    if s_lo == 0.0:
        best = deficit(sx, sy, start_yaw) / w  # already in the band: just turn to face
    else:
        best = math.inf
    # Turn (rad) accumulated before driving segment i: onto segment 0, then at each vertex.
    turned, heading = 0.0, start_yaw
    step = 0.5 * v
    for x0, y0, phi, length, s0 in segs:
        turned += abs(wrap_angle(phi - heading))
        heading = phi
        a, b = max(s_lo, s0), min(s_hi, s0 + length)
        if a > b or (b == s0 and s0 > 0.0):
            continue  # no band point on this segment (a vertex is scored with the segment before)
        n = max(1, math.ceil((b - a) / step))
        c, s = math.cos(phi), math.sin(phi)
        for k in range(n + 1):
            s_k = a + (b - a) * k / n
            x, y = x0 + c * (s_k - s0), y0 + s * (s_k - s0)
            best = min(best, turned / w + s_k / v + deficit(x, y, phi) / w)
    return best


class OracleMinimum:
    """Online oracle minimum steps m (docs/TASK.md §9), turn-aware as Habitat 3.0 computes it.

    m = the first step t >= 1 at which a turn-then-move robot leaving the robot's start pose could be
    found by the target standing where it is at t (in the follow band AND facing it):
    ceil(:func:`turn_then_move_steps`) <= t, on the geodesic path from the start to the target's
    position at t. m = max_episode_steps if never reached. Habitat simulates that robot step by step;
    here its turning and driving times add up exactly and are rounded up once (so m is that robot's
    minimum). Only a step that passes the no-turning bound max(0, d_start - follow_band[1]) <= t *
    max_linear_per_step needs the path (d_start: geodesic start -> target at t).
    """

    def __init__(self, cfg: TaskConfig, start_pose=None, path_from_start=None):
        self.cfg = cfg
        self._step_len = cfg.max_linear_per_step
        self._path, self._yaw = None, 0.0
        self.reset(start_pose, path_from_start)

    def reset(self, start_pose=None, path_from_start=None) -> None:
        """``start_pose``: the robot's world (x, y, yaw) at the start; ``path_from_start(xy)``: the
        geodesic path from the start position to ``xy`` ((K, 2) points; ValueError if unreachable)."""
        self._m: int | None = None
        if start_pose is not None:
            self._yaw = float(start_pose[2])
        if path_from_start is not None:
            self._path = path_from_start

    def update(self, t: int, target_xy, geodesic_from_start: float) -> None:
        """Step t with the target at ``target_xy`` and ``geodesic_from_start`` (start -> target, m)."""
        if self._m is not None or not math.isfinite(geodesic_from_start):
            return
        if max(0.0, geodesic_from_start - self.cfg.follow_band[1]) > t * self._step_len + 1e-9:
            return  # not even a robot that never turns could be there yet
        if self._path is None:
            raise RuntimeError(
                "OracleMinimum needs the robot's start pose and a geodesic path function: pass "
                "start_pose and path_from_start (EpisodeMetrics(cfg, start_pose, path_from_start))"
            )
        try:
            path = self._path(target_xy)
        except ValueError:  # the target is off the free space this step
            return
        if math.ceil(turn_then_move_steps(path, self._yaw, target_xy, self.cfg) - 1e-9) <= t:
            self._m = int(t)

    @property
    def reached(self) -> bool:
        return self._m is not None

    @property
    def value(self) -> int:
        return self.cfg.max_episode_steps if self._m is None else self._m


class EpisodeMetrics:
    """Accumulates one episode's metrics (docs/TASK.md §9); call :meth:`update` every step, then
    :meth:`finalize`."""

    def __init__(self, cfg: TaskConfig, start_pose=None, path_from_start=None):
        """``start_pose`` (robot's world x, y, yaw) and ``path_from_start`` feed the oracle minimum m
        (see :class:`OracleMinimum`); without them m stays max_episode_steps unless given to finalize."""
        self.cfg = cfg
        self.oracle = OracleMinimum(cfg, start_pose, path_from_start)
        self.reset()

    def reset(self, start_pose=None, path_from_start=None) -> None:
        self.oracle.reset(start_pose, path_from_start)
        self._last_step = -1
        self._found_steps = 0
        self._first_found: int | None = None
        self._collided = False
        self._collided_target = False
        self._messages = 0
        self._identified = False
        self._err_sum = 0.0
        self._err_count = 0

    def update(
        self,
        step: int,
        found: bool,
        collided_human: int,
        collided_target: bool,
        message_received: bool,
        target_identified: bool,
        comm_error: float | None,
        oracle_distance: float,
        oracle_target=None,
    ) -> None:
        """One env step. ``collided_human``: index of a human touched this step, -1 for none.
        ``comm_error``: estimate error (m) of a message received this step, else None.
        ``oracle_distance``: geodesic from the robot's START to the target's current position
        ``oracle_target`` (x, y); NaN once the oracle minimum is known."""
        if step <= self._last_step:
            raise ValueError(
                f"EpisodeMetrics.update got step {step} after {self._last_step}: steps must increase"
            )
        self._last_step = step
        if found:
            self._found_steps += 1
            if self._first_found is None:
                self._first_found = int(step)
        if collided_human >= 0 or collided_target:
            self._collided = True
        if collided_target:
            self._collided_target = True
        if message_received:
            self._messages += 1
        if target_identified:
            self._identified = True
        if comm_error is not None:
            self._err_sum += float(comm_error)
            self._err_count += 1
        self.oracle.update(step, oracle_target, oracle_distance)

    @property
    def found_steps(self) -> int:
        """Found steps so far (ES needs cfg.episode_success_steps of them)."""
        return self._found_steps

    def finalize(self, steps_run: int, oracle_min_steps: int | None = None) -> dict:
        """The episode's metrics as plain JSON-serialisable Python values (comm_error_mean may be NaN).

        ``oracle_min_steps`` overrides m; by default m comes from the oracle fed by :meth:`update`.
        """
        cfg = self.cfg
        success = self._first_found is not None
        s_steps = self._first_found if success else cfg.max_episode_steps
        m = self.oracle.value if oracle_min_steps is None else int(oracle_min_steps)
        denom_sps = max(m, s_steps)
        sps = (1.0 if denom_sps == 0 else m / denom_sps) if success else 0.0
        denom_f = cfg.max_episode_steps - m
        return {
            "S": bool(success),
            "S_steps": int(s_steps),
            "SPS": float(sps),
            "F": float(self._found_steps / denom_f) if denom_f > 0 else 0.0,
            "CR": bool(self._collided),
            "CR_T": bool(self._collided_target),
            "ES": bool(self._found_steps >= cfg.episode_success_steps),
            "oracle_min_steps": int(m),
            "messages": int(self._messages),
            "any_message": bool(self._messages > 0),
            "identified": bool(self._identified),
            "comm_error_mean": float(self._err_sum / self._err_count) if self._err_count else math.nan,
            "steps": int(steps_run),
            "found_steps": int(self._found_steps),
        }
