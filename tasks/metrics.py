"""Reward terms (docs/TASK.md §8) and per-episode metrics (docs/TASK.md §9). Pure Python, no simulator.

Step convention: ``step`` / ``t`` is the env's elapsed step count after the step (1 for the first
env step; the oracle may also be fed t = 0 at reset). Distances are geodesic metres from the caller.
"""

from __future__ import annotations

import math

from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle

__all__ = [
    "COLLISION_KINDS",
    "EPISODE_LOG_KEYS",
    "REQUIRED_METRIC_KEYS",
    "EPISODE_METRIC_KEYS",
    "ROBOT_STILL_SPEED",
    "PAPER_METRICS",
    "REWARD_TERMS",
    "EpisodeMetrics",
    "OracleMinimum",
    "collision_kind",
    "found",
    "reward_terms",
    "turn_then_move_steps",
]

#: The metrics of docs/TASK.md §9, in the order of the paper's tables.
PAPER_METRICS = ("S", "S_steps", "SPS", "F", "CR", "CR_T", "ES")
#: How a human collision happened (:func:`collision_kind`, docs/TASK.md §9), each a 0/1 episode field
#: "CR_<kind>"; exactly one is 1 when CR is.
COLLISION_KINDS = ("robot_into_person", "person_into_still_robot", "person_into_moving_robot")
#: Below this speed (m/s, the robot's own commanded linear speed) the robot counts as still in a collision:
#: 12% of its full speed (1/12 m per 0.1 s step), slower than any driving the scripted policies do.
ROBOT_STILL_SPEED = 0.1
#: The per-episode log (docs/TASK.md §9, "Episode log"): what happened in the episode, beside the metrics.
#: Step fields are NaN when the event never happened.
EPISODE_LOG_KEYS = (
    "first_message_step",
    "first_seen_message_step",
    "identified_step",
    "first_in_view_step",
    "target_in_view_steps",
    "longest_lost_steps",
    "queries_after_identified",
    "messages_after_identified",
    "wall_collisions",
    "collision_step",
    *(f"CR_{kind}" for kind in COLLISION_KINDS),
    "collision_robot_speed",
    "collision_robot_approach",
    "collision_human_approach",
)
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
    *EPISODE_LOG_KEYS,
)
#: What an env must report for the evaluation to score an episode: the metrics. The episode log is
#: diagnostics (an env without it, or an older results file, reads as "not recorded").
REQUIRED_METRIC_KEYS = tuple(k for k in EPISODE_METRIC_KEYS if k not in EPISODE_LOG_KEYS)


def found(geodesic_distance: float, facing_cos: float, cfg: TaskConfig) -> bool:
    """Spec 9: geodesic robot-target distance in [follow_band] (closed) and facing cos > found_cos."""
    lo, hi = cfg.follow_band
    return lo <= geodesic_distance <= hi and facing_cos > cfg.found_cos


def collision_kind(robot_xy, robot_velocity, human_xy, human_velocity) -> tuple[str, float, float, float]:
    """Who moved into whom in a robot-human collision (docs/TASK.md §9): (kind, robot speed, robot
    approach, human approach), speeds in m/s, from the positions and velocities at the end of the contact
    step. The approaches are each one's velocity along the line towards the other (negative: moving away).

    - "person_into_still_robot": the robot's own speed is below :data:`ROBOT_STILL_SPEED`;
    - "robot_into_person": the robot moves and approaches at least as fast as the person does;
    - "person_into_moving_robot": the robot moves, but the person closes in faster.
    """
    rx, ry = float(robot_xy[0]), float(robot_xy[1])
    dx, dy = float(human_xy[0]) - rx, float(human_xy[1]) - ry
    norm = math.hypot(dx, dy)
    ux, uy = (dx / norm, dy / norm) if norm > 0.0 else (0.0, 0.0)
    rvx, rvy = float(robot_velocity[0]), float(robot_velocity[1])
    hvx, hvy = float(human_velocity[0]), float(human_velocity[1])
    speed = math.hypot(rvx, rvy)
    robot_approach = rvx * ux + rvy * uy
    human_approach = -(hvx * ux + hvy * uy)
    if speed < ROBOT_STILL_SPEED:
        kind = "person_into_still_robot"
    elif robot_approach >= human_approach:
        kind = "robot_into_person"
    else:
        kind = "person_into_moving_robot"
    return kind, speed, robot_approach, human_approach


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
        self._first_message: int | None = None
        self._first_seen_message: int | None = None
        self._identified_step: int | None = None
        self._first_in_view: int | None = None
        self._in_view_steps = 0
        self._lost_run = 0
        self._longest_lost = 0
        self._queries_after_identified = 0
        self._messages_after_identified = 0
        self._wall_collisions = 0
        self._collision: tuple[int, str, float, float, float] | None = None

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
        target_in_view: bool = False,
        message_x_h: int | None = None,
        queries: int = 0,
        wall_collision: bool = False,
        collision_motion=None,
    ) -> None:
        """One env step. ``collided_human``: index of a human touched this step, -1 for none.
        ``comm_error``: estimate error (m) of a message received this step, else None.
        ``oracle_distance``: geodesic from the robot's START to the target's current position
        ``oracle_target`` (x, y); NaN once the oracle minimum is known.

        The episode log (docs/TASK.md §9): ``target_in_view``: the robot's camera sees the target;
        ``message_x_h``: the x_h of the message received this step (None without one); ``queries``:
        bystanders queried this step (with or without comm); ``wall_collision``: a new wall collision;
        ``collision_motion``: (robot xy, robot velocity, human xy, human velocity) of a human collision
        this step (:func:`collision_kind`), else None."""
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
        self._log(step, message_received, target_identified, target_in_view, message_x_h, queries)
        if wall_collision:
            self._wall_collisions += 1
        if collision_motion is not None and self._collision is None:
            self._collision = (int(step), *collision_kind(*collision_motion))
        self.oracle.update(step, oracle_target, oracle_distance)

    def _log(self, step, message_received, target_identified, target_in_view, message_x_h, queries) -> None:
        """The episode log's messages, queries and sightings (docs/TASK.md §9)."""
        if message_received:
            if self._first_message is None:
                self._first_message = int(step)
            if message_x_h and self._first_seen_message is None:
                self._first_seen_message = int(step)
        # "After identification": on the steps after the one that identified the target.
        if self._identified_step is not None:
            self._queries_after_identified += int(queries)
            self._messages_after_identified += int(message_received)
        elif target_identified:
            self._identified_step = int(step)
        if target_in_view:
            self._in_view_steps += 1
            self._lost_run = 0
            if self._first_in_view is None:
                self._first_in_view = int(step)
        elif self._first_in_view is not None:
            self._lost_run += 1
            self._longest_lost = max(self._longest_lost, self._lost_run)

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
            **self._log_fields(),
        }

    def _log_fields(self) -> dict:
        """The :data:`EPISODE_LOG_KEYS` values (NaN: the event never happened)."""

        def step_or_nan(step: int | None) -> float | int:
            return math.nan if step is None else int(step)

        out = {
            "first_message_step": step_or_nan(self._first_message),
            "first_seen_message_step": step_or_nan(self._first_seen_message),
            "identified_step": step_or_nan(self._identified_step),
            "first_in_view_step": step_or_nan(self._first_in_view),
            "target_in_view_steps": int(self._in_view_steps),
            "longest_lost_steps": math.nan if self._first_in_view is None else int(self._longest_lost),
            "queries_after_identified": int(self._queries_after_identified),
            "messages_after_identified": int(self._messages_after_identified),
            "wall_collisions": int(self._wall_collisions),
        }
        step, kind, speed, robot_approach, human_approach = self._collision or (None, None, *[math.nan] * 3)
        out["collision_step"] = step_or_nan(step)
        out.update({f"CR_{k}": bool(kind == k) for k in COLLISION_KINDS})
        out["collision_robot_speed"] = float(speed)
        out["collision_robot_approach"] = float(robot_approach)
        out["collision_human_approach"] = float(human_approach)
        return out
