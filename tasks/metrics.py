"""Reward terms (TASK_SPEC 8) and per-episode metrics (TASK_SPEC 9). Pure Python, no simulator.

Step convention: ``step`` / ``t`` is the env's elapsed step count after the step (1 for the first
env step; the oracle may also be fed t = 0 at reset). Distances are geodesic metres from the caller.
"""

from __future__ import annotations

import math

from tasks.config import TaskConfig

__all__ = [
    "EPISODE_METRIC_KEYS",
    "PAPER_METRICS",
    "REWARD_TERMS",
    "EpisodeMetrics",
    "OracleMinimum",
    "found",
    "reward_terms",
]

#: The spec-9 metrics in the order of the paper's tables.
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


class OracleMinimum:
    """Online oracle minimum steps m (spec 9).

    Reading of the spec: a robot leaving its start at top speed (cfg.max_linear_per_step metres per
    step = robot_top_speed * control_timestep) along the geodesic could, by step t, be anywhere within
    t * step_len of the start along free space. It reaches the found band of the target's position at
    t when it is within follow_band[1] of it, so m = the first t with
    max(0, d_start(target_t) - follow_band[1]) <= t * step_len, d_start = geodesic from the robot's
    start to the target's position at t. It ignores turning (and the facing condition) and the
    band's inner edge, so m is a lower bound. m = max_episode_steps if never reached.
    """

    def __init__(self, cfg: TaskConfig):
        self.cfg = cfg
        self._step_len = cfg.robot_top_speed * cfg.control_timestep
        self._m: int | None = None

    def reset(self) -> None:
        self._m = None

    def update(self, t: int, geodesic_from_start_to_target_now: float) -> None:
        if self._m is not None:
            return
        gap = max(0.0, geodesic_from_start_to_target_now - self.cfg.follow_band[1])
        if gap <= t * self._step_len + 1e-9:  # slack for the t * step_len float product
            self._m = int(t)

    @property
    def reached(self) -> bool:
        return self._m is not None

    @property
    def value(self) -> int:
        return self.cfg.max_episode_steps if self._m is None else self._m


class EpisodeMetrics:
    """Accumulates one episode's spec-9 metrics; call :meth:`update` every step, then :meth:`finalize`."""

    def __init__(self, cfg: TaskConfig):
        self.cfg = cfg
        self.oracle = OracleMinimum(cfg)
        self.reset()

    def reset(self) -> None:
        self.oracle.reset()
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
    ) -> None:
        """One env step. ``collided_human``: index of a human touched this step, -1 for none.
        ``comm_error``: estimate error (m) of a message received this step, else None.
        ``oracle_distance``: geodesic from the robot's START to the target's current position."""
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
        self.oracle.update(step, oracle_distance)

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
