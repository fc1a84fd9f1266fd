"""Aggregation on hand-made rows with known means, CIs, seed stds and NaNs."""

import math

import numpy as np
import pytest

from commnav.eval.aggregate import METRICS, TABLE_METRICS, Z95, aggregate, wilson_interval


def row(seed, ep, **metrics):
    base = dict.fromkeys(METRICS, 0.0)
    base.update(metrics)
    return {"seed": seed, "episode_id": ep, **base}


def test_metric_order_matches_paper_tables():
    assert TABLE_METRICS == ("S", "S_steps", "SPS", "F", "CR", "CR_T", "ES")
    assert METRICS[7:] == ("messages", "any_message", "identified", "comm_error_mean")


def test_metric_keys_have_one_home_and_match_what_an_episode_reports():
    """The harness checks episodes against tasks.metrics.REQUIRED_METRIC_KEYS (no second list in eval/):
    EPISODE_METRIC_KEYS less the episode log, which are exactly the keys EpisodeMetrics.finalize returns."""
    from commnav.eval import worker
    from commnav.tasks.config import TaskConfig
    from commnav.tasks.metrics import (
        EPISODE_LOG_KEYS,
        EPISODE_METRIC_KEYS,
        REQUIRED_METRIC_KEYS,
        EpisodeMetrics,
    )

    assert worker.REQUIRED_METRIC_KEYS is REQUIRED_METRIC_KEYS
    assert REQUIRED_METRIC_KEYS + EPISODE_LOG_KEYS == EPISODE_METRIC_KEYS
    assert tuple(EpisodeMetrics(TaskConfig()).finalize(0)) == EPISODE_METRIC_KEYS
    assert set(METRICS) <= set(EPISODE_METRIC_KEYS)


def test_single_seed_mean_wilson_ci_for_rates_and_normal_ci_otherwise():
    rows = [
        row(0, f"e{i}", S=s, S_steps=t) for i, (s, t) in enumerate([(1, 100), (0, 1500), (1, 300), (1, 500)])
    ]
    agg = aggregate(rows)
    st = agg["metrics"]["S"]
    assert agg["n_episodes"] == 4 and agg["seeds"] == [0]
    assert st["mean"] == pytest.approx(0.75)
    assert st["sd"] == pytest.approx(0.5)
    # Wilson score interval for 3 successes in 4 (textbook value [0.301, 0.954]).
    assert st["ci95_method"] == "wilson"
    assert st["ci95"] == pytest.approx([0.30064, 0.95441], abs=1e-5)
    assert st["ci95_half"] == pytest.approx((0.95441 - 0.30064) / 2, abs=1e-5)
    assert st["n"] == 4
    assert math.isnan(st["seed_std"]) and st["seed_means"] == [pytest.approx(0.75)]
    steps = agg["metrics"]["S_steps"]
    assert steps["mean"] == pytest.approx(600.0) and steps["ci95_method"] == "normal"
    assert steps["ci95_half"] == pytest.approx(Z95 * np.std([100, 1500, 300, 500], ddof=1) / 2)


def test_several_seeds_std_of_seed_means_and_episode_unit():
    rows = [
        row(0, "a", S=1),
        row(0, "b", S=0),
        row(1, "a", S=1),
        row(1, "b", S=1),
        row(2, "a", S=0),
        row(2, "b", S=0),
    ]
    st = aggregate(rows)["metrics"]["S"]
    assert st["seed_means"] == pytest.approx([0.5, 1.0, 0.0])
    assert st["seed_mean"] == pytest.approx(0.5)
    assert st["seed_std"] == pytest.approx(0.5)  # std([0.5, 1, 0], ddof=1)
    # CI unit = episode averaged over seeds: a -> 2/3, b -> 1/3, so n = 2 (not 6 rows).
    assert st["n"] == 2
    assert st["mean"] == pytest.approx(0.5)
    # Every row is 0 or 1, so S is a rate: Wilson on the episode mean 0.5 over n = 2 episodes.
    assert st["ci95_method"] == "wilson"
    assert st["ci95"] == pytest.approx(list(wilson_interval(0.5, 2)))


def test_nan_and_none_are_left_out_of_that_metric_only():
    rows = [
        row(0, "a", comm_error_mean=None, S=1),
        row(0, "b", comm_error_mean=2.0, S=0),
        row(0, "c", comm_error_mean=float("nan"), S=1),
        row(0, "d", comm_error_mean=4.0, S=0),
    ]
    agg = aggregate(rows)["metrics"]
    assert agg["comm_error_mean"]["mean"] == pytest.approx(3.0)
    assert agg["comm_error_mean"]["n"] == 2
    assert agg["S"]["n"] == 4 and agg["S"]["mean"] == pytest.approx(0.5)


def test_all_nan_metric_is_nan_without_warnings():
    rows = [row(0, "a", comm_error_mean=None), row(1, "a", comm_error_mean=None)]
    with np.errstate(all="raise"):
        st = aggregate(rows)["metrics"]["comm_error_mean"]
    assert math.isnan(st["mean"]) and st["n"] == 0 and math.isnan(st["seed_mean"])


def test_nan_on_one_seed_uses_the_other_for_that_episode():
    rows = [
        row(0, "a", comm_error_mean=None),
        row(1, "a", comm_error_mean=3.0),
        row(0, "b", comm_error_mean=1.0),
        row(1, "b", comm_error_mean=1.0),
    ]
    st = aggregate(rows)["metrics"]["comm_error_mean"]
    assert st["n"] == 2 and st["mean"] == pytest.approx(2.0)  # a -> 3.0, b -> 1.0
    assert st["seed_means"] == pytest.approx([1.0, 2.0])


def test_single_episode_has_undefined_ci():
    st = aggregate([row(0, "a", S=1)])["metrics"]["S"]
    assert st["mean"] == 1.0 and math.isnan(st["ci95_half"])


def test_bad_rows_are_refused():
    with pytest.raises(ValueError, match="no episode rows"):
        aggregate([])
    with pytest.raises(ValueError, match="two rows for episode 'a' seed 0"):
        aggregate([row(0, "a"), row(0, "a")])
    bad = row(0, "a")
    del bad["ES"]
    with pytest.raises(ValueError, match="lacks metric 'ES'"):
        aggregate([bad])


def test_subset_of_metrics():
    agg = aggregate([row(0, "a", S=1)], metrics=("S",))
    assert list(agg["metrics"]) == ["S"]


@pytest.mark.parametrize("successes", [0, 1, 9, 10])
def test_rate_intervals_stay_in_0_1(successes):
    """1 of 10 gave a normal interval of [-0.096, 0.296]; at 0 or 10 of 10 it collapsed to a point."""
    rows = [row(0, f"e{i}", S=float(i < successes), identified=float(i >= successes)) for i in range(10)]
    for metric in ("S", "identified"):
        st = aggregate(rows)["metrics"][metric]
        lo, hi = st["ci95"]
        assert st["ci95_method"] == "wilson"
        assert 0.0 <= lo < hi <= 1.0 and lo <= st["mean"] <= hi
    assert aggregate(rows)["metrics"]["S"]["ci95"] == pytest.approx(list(wilson_interval(successes / 10, 10)))


def test_non_rate_metric_keeps_the_normal_interval():
    rows = [row(0, f"e{i}", ES=v) for i, v in enumerate([0.2, 0.5, 0.9, 1.0])]
    st = aggregate(rows)["metrics"]["ES"]
    half = Z95 * np.std([0.2, 0.5, 0.9, 1.0], ddof=1) / 2
    assert st["ci95_method"] == "normal" and st["ci95"] == pytest.approx([0.65 - half, 0.65 + half])
