"""Reward terms and per-episode metrics on hand-made trajectories (tasks/metrics.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from commnav.tasks.config import TaskConfig
from commnav.tasks.metrics import (
    EPISODE_LOG_KEYS,
    REWARD_TERMS,
    ROBOT_STILL_SPEED,
    EpisodeMetrics,
    OracleMinimum,
    collision_kind,
    found,
    reward_terms,
)

CFG = TaskConfig()
STEP_LEN = CFG.robot_top_speed * CFG.control_timestep  # 1/12 m


# --- found -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("d", "ok"), [(0.99, False), (1.0, True), (1.5, True), (2.0, True), (2.01, False)])
def test_found_band_edges(d, ok):
    assert found(d, 0.9, CFG) is ok


def test_found_needs_facing():
    assert not found(1.5, 0.5, CFG)
    assert found(1.5, 0.51, CFG)


# --- reward ----------------------------------------------------------------------------------------------
def terms(d, d_prev, cos=0.0, first=False, wall=False, human=False, success=False):
    return reward_terms(d, d_prev, cos, first, wall, human, success, CFG)


def test_reward_distance_bands():
    assert terms(1.5, 1.7)["distance"] == CFG.band_reward
    assert terms(1.0, 0.9)["distance"] == CFG.band_reward  # inner edge is in the band
    assert terms(0.8, 0.9)["distance"] == pytest.approx(-0.1)  # too close and closing: penalised
    assert terms(0.9, 0.8)["distance"] == pytest.approx(0.1)
    assert terms(2.0, 2.2)["distance"] == pytest.approx(0.2)  # 2.0 is outside the reward band
    assert terms(4.0, 3.5)["distance"] == pytest.approx(-0.5)


def test_reward_facing():
    assert terms(2.5, 2.6, cos=0.8)["facing"] == pytest.approx(CFG.facing_coef * 0.8)
    assert terms(1.5, 1.5, cos=-1.0)["facing"] == pytest.approx(-CFG.facing_coef)
    assert terms(3.0, 3.1, cos=1.0)["facing"] == 0.0


def test_reward_first_step_has_no_distance_or_facing():
    t = terms(1.5, 99.0, cos=1.0, first=True)
    assert t["distance"] == 0.0 and t["facing"] == 0.0
    assert t["total"] == pytest.approx(CFG.slack_reward)
    assert terms(1.5, None, cos=1.0, first=True)["total"] == pytest.approx(CFG.slack_reward)


def test_reward_collisions_success_and_total():
    t = terms(5.0, 5.0, wall=True, human=True, success=True)
    assert t["slack"] == CFG.slack_reward
    assert t["wall_collision"] == CFG.wall_collision_penalty
    assert t["human_collision"] == CFG.human_collision_penalty
    assert t["success"] == CFG.success_reward
    assert set(t) == {*REWARD_TERMS, "total"}
    assert t["total"] == pytest.approx(sum(t[k] for k in REWARD_TERMS))
    assert t["total"] == pytest.approx(-0.1 - 0.01 - 1.0 + 10.0)
    quiet = terms(5.0, 5.0)
    assert quiet["wall_collision"] == quiet["human_collision"] == quiet["success"] == 0.0


def test_reward_unreachable_geodesic_is_finite():
    t = terms(math.inf, 3.0, cos=1.0)
    assert t["distance"] == 0.0 and t["facing"] == 0.0 and math.isfinite(t["total"])


# --- oracle minimum --------------------------------------------------------------------------------
def straight(start=(0.0, 0.0)):
    """path_from_start in open space: the straight segment from the start."""
    return lambda xy: np.array([start, (float(xy[0]), float(xy[1]))])


def corridor(*corners):
    """path_from_start through fixed corners (an L-shaped corridor), then to the target."""
    return lambda xy: np.array([*corners, (float(xy[0]), float(xy[1]))])


def oracle_m(target_at, yaw=0.0, path=None, steps=400, cfg=CFG):
    """m for a target at target_at(t), robot starting at the origin with ``yaw``."""
    path = path or straight()
    o = OracleMinimum(cfg, (0.0, 0.0, yaw), path)
    for t in range(1, steps):
        xy = target_at(t)
        o.update(t, xy, float(np.sum(np.linalg.norm(np.diff(path(xy), axis=0), axis=1))))
    return o.value


def test_oracle_static_target_ahead():
    assert oracle_m(lambda t: (5.0, 0.0)) == 36  # the band starts 3 m away: 36 steps of 1/12 m


def test_oracle_receding_target():
    # gap 3 + 0.05 t closes at 1/12 - 0.05 = 1/30 m per step
    assert oracle_m(lambda t: (5.0 + 0.05 * t, 0.0)) == 90


def test_oracle_never_and_already_in_band():
    assert oracle_m(lambda t: (5.0 + STEP_LEN * t, 0.0), steps=CFG.max_episode_steps) == CFG.max_episode_steps
    o = OracleMinimum(CFG, (0.0, 0.0, 0.0), straight())
    o.update(0, (1.8, 0.0), 1.8)
    assert o.value == 0


def test_oracle_turns_before_it_moves():
    """Regression: m ignored turning. A target behind the robot needs a half turn (pi / (1/12) = 37.7
    steps) before the 36 steps of driving: m grows by 38 steps; a quarter turn adds 19."""
    assert oracle_m(lambda t: (5.0, 0.0), yaw=math.pi) == 74
    assert oracle_m(lambda t: (5.0, 0.0), yaw=math.pi / 2) == 55
    assert oracle_m(lambda t: (5.0, 0.0), yaw=-math.pi / 2) == 55


def test_oracle_must_also_face_the_target():
    # In the band from the start (1.5 m) but 90 degrees off: turn until cos > 0.5 (30 deg = 6.3 steps).
    assert oracle_m(lambda t: (0.0, 1.5), yaw=0.0) == 7
    assert oracle_m(lambda t: (0.0, 1.5), yaw=math.pi / 2) == 1  # facing already: found at step 1


def test_oracle_turns_at_corners_and_stops_where_it_is_cheapest():
    # L corridor 4 m east then 4 m north: 48 + 19 (corner) + 24 steps; no-turning bound: 72.
    assert oracle_m(lambda t: (4.0, 4.0), path=corridor((0.0, 0.0), (4.0, 0.0))) == 91
    # Target 1.5 m past the corner: stop 0.5 m before the corner (in the band) and turn 11.6 deg to
    # face it (42 + 2.4 steps), cheaper than the corner's 90 deg turn.
    assert oracle_m(lambda t: (4.0, 1.5), path=corridor((0.0, 0.0), (4.0, 0.0))) == 45


def test_oracle_inside_the_inner_edge_faces_and_backs_off():
    # 0.6 m ahead: back off 0.4 m (4.8 steps), already facing.
    assert oracle_m(lambda t: (0.6, 0.0)) == 5


def _simulate_turn_then_move(path, yaw, target, cfg=CFG, limit=2000):
    """Habitat's oracle loop, step by step: turn (at most max_angular_per_step) to face the next
    waypoint, else drive (at most max_linear_per_step) towards it; done once in the band, facing."""
    from commnav.tasks.frames import wrap_angle

    pos, k = np.array(path[0], dtype=float), 1
    lo, hi = cfg.follow_band
    for step in range(limit):
        remaining = np.linalg.norm(path[k] - pos) + sum(
            np.linalg.norm(path[j + 1] - path[j]) for j in range(k, len(path) - 1)
        )
        to_target = target - pos
        facing = np.dot((math.cos(yaw), math.sin(yaw)), to_target) / max(np.linalg.norm(to_target), 1e-12)
        if lo <= remaining <= hi and facing > cfg.found_cos:
            return step
        goal = target if remaining <= hi else path[k]  # in the band: turn towards the target
        err = wrap_angle(math.atan2(goal[1] - pos[1], goal[0] - pos[0]) - yaw)
        if remaining <= hi or abs(err) > 1e-9:
            yaw += max(-cfg.max_angular_per_step, min(cfg.max_angular_per_step, err))
            continue
        seg = path[k] - pos
        d = min(cfg.max_linear_per_step, float(np.linalg.norm(seg)))
        pos = pos + seg / np.linalg.norm(seg) * d
        if np.linalg.norm(path[k] - pos) < 1e-12 and k < len(path) - 1:
            k += 1
    return limit


@pytest.mark.parametrize("seed", range(6))
def test_oracle_is_the_minimum_of_the_step_by_step_turn_then_move_robot(seed):
    """Our continuous count (rounded up once) is never above Habitat's discrete loop, and below it by
    at most the rounding of each turn and each leg."""
    from commnav.tasks.metrics import turn_then_move_steps

    rng = np.random.default_rng(seed)
    path = np.cumsum(np.vstack([[0.0, 0.0], rng.uniform(-3, 3, (3, 2))]), axis=0)
    yaw = float(rng.uniform(-math.pi, math.pi))
    ours = math.ceil(turn_then_move_steps(path, yaw, path[-1], CFG) - 1e-9)
    discrete = _simulate_turn_then_move(path, yaw, path[-1])
    assert ours <= discrete <= ours + 2 * len(path)


def test_oracle_on_a_real_episode_is_at_least_the_no_turning_bound(built_scenes_root):
    """In a house the turn-aware m (from the world's geodesic path hook) is >= the old no-turning
    bound computed from the same per-step oracle distances; trajectories are unchanged by it."""
    import gymnasium as gym

    import commnav.tasks  # noqa: F401  (registers the envs)

    env = gym.make("CommNav-v0", scenes_root=str(built_scenes_root), split="all", obs_mode="state").unwrapped
    try:
        for seed in range(3):
            env.reset(seed=seed)
            w, bound = env.world, None
            for _ in range(400):
                target = w.target_xy.copy()
                _, _, term, trunc, info = env.step(np.array([0.0, 0.0]))
                d = w.start_field(target)
                t = info["elapsed_steps"]
                if bound is None and max(0.0, d - CFG.follow_band[1]) <= t * STEP_LEN + 1e-9:
                    bound = t
                if env.task.episode_metrics.oracle.reached or term or trunc:
                    break
            m = env.task.episode_metrics.oracle.value
            assert bound is not None and m >= bound
            start = w.episode.robot_start
            path = w.path_from_start(w.target_xy)
            np.testing.assert_allclose(path[0], start[:2])
    finally:
        env.close()


# --- episode metrics ----------------------------------------------------------------------------------------
def run(found_steps=(), cfg=CFG, n=None, oracle_d=5.0, events=None):
    """Episode of n steps with a static target straight ahead (m = 36 at oracle_d = 5); events: step ->
    update kwargs."""
    n = cfg.max_episode_steps if n is None else n
    em = EpisodeMetrics(cfg, (0.0, 0.0, 0.0), straight())
    found_set = set(found_steps)
    for step in range(1, n + 1):
        kw = dict(
            collided_human=-1,
            collided_target=False,
            message_received=False,
            target_identified=False,
            comm_error=None,
        )
        kw.update((events or {}).get(step, {}))
        em.update(step, step in found_set, oracle_distance=oracle_d, oracle_target=(oracle_d, 0.0), **kw)
    return em.finalize(n)


def test_never_found():
    r = run()
    assert r["S"] is False and r["S_steps"] == CFG.max_episode_steps
    assert r["SPS"] == 0.0 and r["F"] == 0.0 and r["ES"] is False
    assert r["oracle_min_steps"] == 36
    assert r["steps"] == CFG.max_episode_steps
    assert math.isnan(r["comm_error_mean"]) and r["messages"] == 0 and r["any_message"] is False


def test_sps_and_f_with_known_m():
    # First found at 72 = 2 m: SPS = 0.5. 732 found steps of 1500 - 36 = 1464: F = 0.5.
    r = run(found_steps=range(72, 72 + 732))
    assert r["S"] is True and r["S_steps"] == 72
    assert r["SPS"] == pytest.approx(0.5)
    assert r["F"] == pytest.approx(0.5)
    assert r["found_steps"] == 732
    em = EpisodeMetrics(CFG)
    em.update(1, True, -1, False, False, False, None, 5.0)
    assert em.found_steps == 1
    assert em.finalize(1)["oracle_min_steps"] == CFG.max_episode_steps  # not reached after 1 step
    assert em.finalize(1, oracle_min_steps=1)["SPS"] == 1.0


def test_sps_capped_at_one():
    assert run(found_steps=[20])["SPS"] == 1.0  # found before the oracle could (m is a lower bound)


def test_episode_success_needs_400_found_steps_not_consecutive():
    steps_399 = list(range(100, 300)) + list(range(500, 699))
    assert len(steps_399) == 399
    assert run(found_steps=steps_399)["ES"] is False
    assert run(found_steps=[*steps_399, 1000])["ES"] is True


def test_collisions_cr_vs_cr_t():
    by = run(n=50, events={50: dict(collided_human=0)})
    assert by["CR"] is True and by["CR_T"] is False and by["steps"] == 50
    tgt = run(n=50, events={50: dict(collided_human=1, collided_target=True)})
    assert tgt["CR"] is True and tgt["CR_T"] is True
    clean = run(n=50)
    assert clean["CR"] is False and clean["CR_T"] is False


def test_f_denominator():
    short = TaskConfig(max_episode_steps=30, episode_success_steps=30)
    r = run(found_steps=[5], cfg=short)  # 5 m target never reachable in 30 steps: m = 30
    assert r["oracle_min_steps"] == 30 and r["F"] == 0.0
    assert r["SPS"] == 1.0  # found at 5 <= m


def test_messages_identification_and_comm_error():
    r = run(
        n=100,
        events={
            10: dict(message_received=True, comm_error=2.0),
            40: dict(message_received=True, comm_error=4.0),
            60: dict(target_identified=True),
            61: dict(target_identified=True),
        },
    )
    assert r["messages"] == 2 and r["any_message"] is True
    assert r["identified"] is True
    assert r["comm_error_mean"] == pytest.approx(3.0)


def test_finalize_is_plain_json():
    # Every field defined (no NaN, which compares unequal): a seen message, a sighting, a collision.
    collision = dict(collided_human=1, collision_motion=((0, 0), (0.5, 0), (0.5, 0), (0, 0)))
    events = {
        55: dict(message_received=True, comm_error=1.5, message_x_h=1, target_identified=True),
        56: dict(target_in_view=True),
        100: collision,
    }
    r = run(found_steps=range(50, 60), n=100, events=events)
    assert json.loads(json.dumps(r)) == r
    assert {type(v) for v in r.values()} <= {bool, int, float}
    assert set(r) >= {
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
    }


def test_steps_must_increase():
    em = EpisodeMetrics(CFG)
    em.update(1, False, -1, False, False, False, None, 5.0)
    with pytest.raises(ValueError, match="must increase"):
        em.update(1, False, -1, False, False, False, None, 5.0)
    em.reset()
    em.update(1, False, -1, False, False, False, None, 5.0)


# --- the episode log (docs/TASK.md §9) ---------------------------------------------------------------------
def test_log_is_nan_or_zero_when_nothing_happens():
    r = run(n=50)
    for key in EPISODE_LOG_KEYS:
        assert r[key] in (0, False) or math.isnan(r[key]), key
    assert math.isnan(r["first_message_step"]) and math.isnan(r["longest_lost_steps"])
    assert math.isnan(r["collision_step"]) and r["wall_collisions"] == 0


def test_log_message_steps_first_and_first_seen():
    events = {
        10: dict(message_received=True, message_x_h=0),
        20: dict(message_received=True, message_x_h=1),
        30: dict(message_received=True, message_x_h=1),
    }
    r = run(n=50, events=events)
    assert r["first_message_step"] == 10 and r["first_seen_message_step"] == 20 and r["messages"] == 3


def test_log_queries_and_messages_after_identification():
    # Identified on step 20 (and stays so); step 20's own query and message count as before it.
    events = {s: dict(target_identified=True) for s in range(20, 51)}
    events[5] = dict(queries=1, message_received=True)
    events[20].update(queries=1, message_received=True)
    events[30].update(queries=2, message_received=True)
    events[40].update(queries=1)  # comm off: a query, no message
    r = run(n=50, events=events)
    assert r["identified_step"] == 20
    assert r["queries_after_identified"] == 3 and r["messages_after_identified"] == 1


def test_log_in_view_and_longest_lost_stretch():
    # Out of view until 10; in view 10-19, lost 20-49 (30 steps), in view 50-59, lost 60-100 (41, to the end).
    in_view = set(range(10, 20)) | set(range(50, 60))
    events = {s: dict(target_in_view=True) for s in in_view}
    r = run(n=100, events=events)
    assert r["first_in_view_step"] == 10 and r["target_in_view_steps"] == 20
    assert r["longest_lost_steps"] == 41
    r = run(n=100, events={s: dict(target_in_view=True) for s in range(10, 91)})
    assert r["longest_lost_steps"] == 10  # the stretch before the first sighting does not count


def test_log_wall_collisions_are_counted():
    r = run(n=20, events={3: dict(wall_collision=True), 9: dict(wall_collision=True)})
    assert r["wall_collisions"] == 2 and not r["CR"]


@pytest.mark.parametrize(
    ("robot_v", "human_v", "kind"),
    [
        ((0.0, 0.0), (-0.8, 0.0), "person_into_still_robot"),  # parked robot, person walks into it
        ((0.5 * ROBOT_STILL_SPEED, 0.0), (-0.8, 0.0), "person_into_still_robot"),  # creeping = still
        ((0.8, 0.0), (0.0, 0.0), "robot_into_person"),  # robot drives into a standing person
        ((0.8, 0.0), (-0.5, 0.0), "robot_into_person"),  # head on, the robot faster
        ((0.3, 0.0), (-0.8, 0.0), "person_into_moving_robot"),  # head on, the person faster
        ((-0.5, 0.0), (-0.8, 0.0), "person_into_moving_robot"),  # backing away, caught up
    ],
)
def test_collision_kind_rule(robot_v, human_v, kind):
    # The person stands 0.6 m in front (+x) of the robot.
    got, speed, robot_approach, human_approach = collision_kind((1.0, 2.0), robot_v, (1.6, 2.0), human_v)
    assert got == kind
    assert speed == pytest.approx(math.hypot(*robot_v))
    assert robot_approach == pytest.approx(robot_v[0]) and human_approach == pytest.approx(-human_v[0])


def test_log_records_the_collision_step_and_kind():
    motion = ((0.0, 0.0), (0.0, 0.0), (0.5, 0.0), (-0.8, 0.0))
    r = run(n=40, events={40: dict(collided_human=0, collided_target=True, collision_motion=motion)})
    assert r["CR"] and r["CR_T"] and r["collision_step"] == 40
    assert r["CR_person_into_still_robot"] and not r["CR_robot_into_person"]
    assert not r["CR_person_into_moving_robot"]
    assert r["collision_robot_speed"] == 0.0 and r["collision_human_approach"] == pytest.approx(0.8)


def _episode_near_the_robot(env, seed: int, angle: float, distance: float) -> dict:
    """Episode `seed` with the target `distance` m from the robot's start at `angle` (robot frame) and
    every human ignoring the robot (so it walks into it rather than around it)."""
    from commnav.tasks.world import Episode

    env.reset(seed=seed)
    ep = env.world.episode.to_dict()
    x, y, yaw = ep["robot_start"]
    ep["human_starts"] = [list(h) for h in ep["human_starts"]]
    a = yaw + angle
    ep["human_starts"][ep["target_index"]] = [
        x + distance * math.cos(a),
        y + distance * math.sin(a),
        a + math.pi,
    ]
    ep["ignore_robot"] = [True] * len(ep["human_starts"])
    return Episode.from_dict(ep)


def _drive(env, episode, action, steps: int) -> dict:
    env.reset(options={"episode": episode})
    for _ in range(steps):
        _, _, term, trunc, info = env.step(np.array(action))
        if term or trunc:
            return info["episode_metrics"]
    return {}


def test_collision_kinds_on_scripted_runs(built_scenes_root):
    """A parked robot that people walk into: "person into still robot"; a robot driven at full speed
    into a person just ahead: "robot into person" (and the target is in view from the first step)."""
    import gymnasium as gym

    import commnav.tasks  # noqa: F401  (registers the envs)

    env = gym.make("CommNav-v0", scenes_root=str(built_scenes_root), split="all", obs_mode="state").unwrapped
    try:
        parked = []
        for angle in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
            m = _drive(env, _episode_near_the_robot(env, 0, float(angle), 0.7), (0.0, 0.0), 100)
            if m.get("CR"):
                parked.append(m)
        assert parked, "no person walked into the parked robot: move the people closer"
        for m in parked:
            assert m["CR_person_into_still_robot"] and not m["CR_robot_into_person"], m
            assert m["collision_robot_speed"] == 0.0 and m["collision_human_approach"] > 0.0
        for seed in range(3):
            m = _drive(env, _episode_near_the_robot(env, seed, 0.0, 0.62), (1.0, 0.0), 20)
            assert m["CR"] and m["CR_robot_into_person"] and not m["CR_person_into_still_robot"], m
            assert m["collision_robot_speed"] == pytest.approx(CFG.robot_top_speed)
            assert m["collision_step"] == m["steps"] and m["first_in_view_step"] == 1
    finally:
        env.close()
