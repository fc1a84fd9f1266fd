"""Reward terms and per-episode metrics on hand-made trajectories (tasks/metrics.py)."""

from __future__ import annotations

import json
import math

import pytest

from tasks.config import TaskConfig
from tasks.metrics import REWARD_TERMS, EpisodeMetrics, OracleMinimum, found, reward_terms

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
def test_oracle_static_target():
    o = OracleMinimum(CFG)
    for t in range(0, 100):
        o.update(t, 5.0)  # the band starts 3 m away: 36 steps of 1/12 m
    assert o.value == 36


def test_oracle_receding_target():
    o = OracleMinimum(CFG)
    for t in range(0, 200):
        o.update(t, 5.0 + 0.05 * t)  # gap 3 + 0.05 t closes at 1/12 - 0.05 = 1/30 m per step
    assert o.value == 90


def test_oracle_never_and_already_in_band():
    o = OracleMinimum(CFG)
    for t in range(CFG.max_episode_steps):
        o.update(t, 5.0 + STEP_LEN * t)  # runs away at top speed
    assert not o.reached and o.value == CFG.max_episode_steps
    o.reset()
    o.update(0, 1.8)
    assert o.value == 0


# --- episode metrics ----------------------------------------------------------------------------------------
def run(found_steps=(), cfg=CFG, n=None, oracle_d=5.0, events=None):
    """Episode of n steps with a static target (m = 36 at oracle_d = 5); events: step -> update kwargs."""
    n = cfg.max_episode_steps if n is None else n
    em = EpisodeMetrics(cfg)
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
        em.update(step, step in found_set, oracle_distance=oracle_d, **kw)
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
    r = run(found_steps=range(50, 60), n=100, events={55: dict(message_received=True, comm_error=1.5)})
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
