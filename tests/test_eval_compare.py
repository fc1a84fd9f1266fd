"""eval/compare.py (`commnav compare`): paired differences of two runs over their shared episodes."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from commnav.eval.compare import compare_runs, paired_comparison
from commnav_cli.main import app

FIELDS = ["seed", "episode_id", "scene", "reset_seed", "S", "S_steps", "SPS", "F", "CR", "CR_T", "ES"]


def write_run(folder, rows):
    folder.mkdir(parents=True)
    with (folder / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k, 0)) for k in FIELDS})
    return folder


def row(ep, seed=0, scene=None, **metrics):
    return {"seed": seed, "episode_id": ep, "scene": scene or f"h{ep}", "reset_seed": 100 + ep, **metrics}


def test_paired_difference_averages_seeds_and_skips_undefined(tmp_path):
    es_a = [1, 0, 1, 1, 0]
    es_b = [0, 0, 1, 0, 0]
    a = write_run(
        tmp_path / "a",
        [row(i, ES=v, S_steps=10 * i) for i, v in enumerate(es_a)]
        + [row(i, seed=1, ES=1 - v, S_steps=10 * i) for i, v in enumerate(es_a)][:1],  # ep 0: seeds 1, 0
    )
    b = write_run(
        tmp_path / "b",
        [row(i, ES=v, S_steps=None if i == 4 else 5) for i, v in enumerate(es_b)] + [row(9, ES=1)],
    )
    res = paired_comparison(a, b)
    assert res["shared_episodes"] == 5
    d = np.array([0.5, 0, 0, 1, 0])  # episode 0: A's two seeds average to 0.5
    es = res["metrics"]["ES"]
    assert es["diff"] == pytest.approx(d.mean())
    assert es["ci95_half"] == pytest.approx(1.96 * d.std(ddof=1) / math.sqrt(5))
    assert (es["a_higher"], es["b_higher"], es["n"]) == (2, 0, 5)
    steps = res["metrics"]["S_steps"]
    assert steps["n"] == 4 and steps["diff"] == pytest.approx(np.mean([0 - 5, 10 - 5, 20 - 5, 30 - 5]))


def test_compare_refuses_runs_that_are_not_the_same_episodes(tmp_path):
    a = write_run(tmp_path / "a", [row(0, ES=1), row(1, ES=0)])
    b = write_run(tmp_path / "b", [row(0, ES=1, scene="elsewhere"), row(1, ES=0)])
    with pytest.raises(ValueError, match="different episode sets"):
        paired_comparison(a, b)
    c = write_run(tmp_path / "c", [row(5, ES=1)])
    with pytest.raises(ValueError, match="share no episode"):
        paired_comparison(a, c)


def test_cli_compare_prints_and_writes_json_without_nan(tmp_path):
    a = write_run(tmp_path / "a", [row(0, ES=1, F=0.5), row(1, ES=0, F=None)])
    b = write_run(tmp_path / "b", [row(0, ES=0, F=0.25), row(1, ES=0, F=0.1)])
    result = CliRunner().invoke(app, ["compare", str(a), str(b), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert "| ES ↑ | 0.50 | 0.00 | +0.500 | [-0.480, 1.480] | 1 : 0 | 2 |" in result.output
    saved = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert saved["metrics"]["F"]["ci95_half"] is None and saved["metrics"]["F"]["n"] == 1
    assert (tmp_path / "out" / "compare.md").read_text() in result.output
    bad = CliRunner().invoke(app, ["compare", str(a), str(tmp_path / "nowhere")])
    assert bad.exit_code == 2 and "neither results.json nor episodes.csv" in bad.output


def test_compare_reads_an_eval_output_folder(tmp_path):
    """The shipped docs runs (episodes.csv only) and their published paired ES difference."""
    res, _ = compare_runs(
        "docs/results/training/eval/first-round/comm", "docs/results/training/eval/first-round/ddppo-int"
    )
    assert res["shared_episodes"] == 400
    assert res["metrics"]["ES"]["diff"] == pytest.approx(-0.0675)


def test_runs_with_one_label_are_told_apart_by_their_folders(tmp_path):
    """Two fine-tunes of one policy used to print "# comm vs comm"."""
    from tests.test_eval_report import make_run

    a = make_run(tmp_path / "comm-ft", "comm", s_rate=0.75, policy="comm")
    b = make_run(tmp_path / "comm-ppo", "comm", s_rate=0.25, policy="comm")
    result, md = compare_runs(a, b, tmp_path / "out")
    assert md.splitlines()[0].startswith("# comm (comm-ft) vs comm (comm-ppo): paired over 4")
    assert (result["a"]["label"], result["a"]["name"]) == ("comm", "comm (comm-ft)")
    saved = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert saved["b"]["name"] == "comm (comm-ppo)"


def test_several_training_seeds_per_side_average_each_episode_over_runs(tmp_path):
    """`compare A1 A2 --vs B1`: an episode's A value is the mean of A1's and A2's (each run weighs the
    same whatever its eval seeds), pairs over the episodes every run shares, and reports each run's mean."""
    a1 = write_run(tmp_path / "a1", [row(0, ES=1), row(1, ES=1), row(2, ES=0), row(3, ES=1)])
    a2 = write_run(
        tmp_path / "a2",
        [row(0, ES=0), row(1, ES=1), row(2, ES=0)] + [row(0, seed=1, ES=0), row(0, seed=2, ES=0)],
    )
    b = write_run(tmp_path / "b", [row(0, ES=0), row(1, ES=0), row(2, ES=1), row(3, ES=0)])
    res = paired_comparison([a1, a2], [b])
    assert res["shared_episodes"] == 3  # episode 3 is not in a2
    es = res["metrics"]["ES"]
    d = np.array([0.5 - 0, 1 - 0, 0 - 1])  # ep 0: a1 = 1, a2 = 0 (three eval seeds, all 0) -> 0.5
    assert es["diff"] == pytest.approx(d.mean())
    assert es["a_run_means"] == pytest.approx([2 / 3, 1 / 3])
    assert es["a_run_sd"] == pytest.approx(np.std([2 / 3, 1 / 3], ddof=1))
    assert es["b_run_means"] == pytest.approx([1 / 3]) and math.isnan(es["b_run_sd"])
    _, md = compare_runs([a1, a2], [b], tmp_path / "out")
    assert "(2 runs)" in md and "sd over 2 runs" in md and str(a2) in md
    assert json.loads((tmp_path / "out" / "compare.json").read_text())["a"]["runs"] == [str(a1), str(a2)]
    # one run per side is the plain comparison, table for table
    assert paired_comparison([a1], [b]) == paired_comparison(a1, b)


def test_compare_cli_takes_seed_groups_and_refuses_bad_sides(tmp_path):
    a1 = write_run(tmp_path / "a1", [row(0, ES=1), row(1, ES=0)])
    a2 = write_run(tmp_path / "a2", [row(0, ES=1), row(1, ES=1)])
    b1 = write_run(tmp_path / "b1", [row(0, ES=0), row(1, ES=0)])
    b2 = write_run(tmp_path / "b2", [row(0, ES=1), row(1, ES=0)])
    runner = CliRunner()
    ok = runner.invoke(app, ["compare", str(a1), str(a2), "--vs", str(b1), "--vs", str(b2)])
    assert ok.exit_code == 0, ok.output
    assert "+0.500" in ok.output  # A: 1, 0.5; B: 0.5, 0 -> diff 0.5
    three = runner.invoke(app, ["compare", str(a1), str(a2), str(b1)])
    assert three.exit_code == 2 and "--vs" in three.output
    twice = runner.invoke(app, ["compare", str(a1), str(a1), "--vs", str(b1)])
    assert twice.exit_code == 2 and "same run twice" in twice.output
    clash = write_run(tmp_path / "clash", [row(0, ES=1, scene="elsewhere"), row(1, ES=0)])
    bad = runner.invoke(app, ["compare", str(a1), str(clash), "--vs", str(b1)])
    assert bad.exit_code == 2 and "different episode sets" in bad.output
