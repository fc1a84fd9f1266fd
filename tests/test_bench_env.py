"""`commnav bench env --baseline`: the A/B against another checkout (tasks/bench.py `bench_against`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from commnav.tasks import bench

ROOT = Path(bench.__file__).resolve().parent.parent


def test_a_baseline_that_is_no_checkout_or_has_no_venv_is_a_one_line_error(tmp_path):
    with pytest.raises(bench.BenchEnvError, match="is not a CommNav checkout") as e:
        bench.EnvCheckout.baseline(tmp_path)
    assert "\n" not in str(e.value)
    (tmp_path / "commnav_cli").mkdir()
    with pytest.raises(bench.BenchEnvError, match=r"has no \.venv/bin/python: create one there"):
        bench.EnvCheckout.baseline(tmp_path)
    with pytest.raises(bench.BenchEnvError, match="has no .venv"):  # before any measurement runs
        bench.bench_env(baseline=tmp_path, scenes_root=tmp_path)


def test_ratios_are_medians_of_alternating_rounds_and_an_older_baseline_gets_the_plain_row(
    tmp_path, monkeypatch
):
    """Runs alternate this / baseline per measurement and round; the ratio is the median of the rounds'
    ratios; a baseline without main_block (its run answers None) is compared with its plain
    ProcessVectorEnv."""
    base = tmp_path / "base"
    (base / "commnav_cli").mkdir(parents=True)
    (base / ".venv" / "bin").mkdir(parents=True)
    (base / ".venv" / "bin" / "python").write_text("")
    order, counter = [], {"n": 0}

    def fake(python, root, args):
        side = "baseline" if Path(root) == base.resolve() else "this"
        order.append((side, args["what"], args.get("main_block")))
        counter["n"] += 1
        if side == "baseline" and args.get("main_block"):
            return None
        speed = {"this": 2.0, "baseline": 1.0}[side] * (1 + counter["n"])  # the load drifts
        return [1000 * speed, 2000 * speed]

    monkeypatch.setattr(bench, "run_ab_measurement", fake)
    out = bench.bench_against(base, tmp_path, None, 100, 10, 4, rounds=3, print_fn=lambda *_: None)
    assert order[:2] == [("this", "one", None), ("baseline", "one", None)]  # alternating
    assert len(order) == 3 * 3 * 2
    one = next(v for k, v in out.items() if k.startswith("1 env"))
    assert len(one["this"]) == 3 and len(one["load"]) == 6
    # Round r's one-env runs are calls 6r + 1 (this) and 6r + 2 (baseline) of the six of a round.
    ratios = sorted(2.0 * (6 * r + 2) / (6 * r + 3) for r in range(3))
    assert one["ratio_wall"] == pytest.approx(ratios[1]) and one["ratio_cpu"] == pytest.approx(ratios[1])
    fallback = [k for k in out if k.endswith("(baseline: without main_block)")]
    assert len(fallback) == 1
    plain = next(v for k, v in out.items() if k.startswith("ProcessVectorEnv") and "main_block" not in k)
    assert out[fallback[0]]["baseline"] == plain["baseline"]


def test_a_run_without_a_cpu_figure_leaves_it_out_of_the_cpu_mean_and_ratio(tmp_path, monkeypatch):
    """A short window's CPU time can read 0 ticks (the run answers None for it): the CPU mean and ratio
    come from the other rounds, or are None, and the wall figures are unaffected (was: TypeError)."""
    base = tmp_path / "base"
    (base / "commnav_cli").mkdir(parents=True)
    (base / ".venv" / "bin").mkdir(parents=True)
    (base / ".venv" / "bin" / "python").write_text("")
    calls = {"n": 0}

    def fake(python, root, args):
        calls["n"] += 1
        side = "baseline" if Path(root) == base.resolve() else "this"
        cpu = None if calls["n"] <= 6 or args["what"] == "vector" else 3000.0
        return [2000.0 if side == "this" else 1000.0, cpu]

    monkeypatch.setattr(bench, "run_ab_measurement", fake)
    lines = []
    out = bench.bench_against(base, tmp_path, None, 100, 10, 4, rounds=2, print_fn=lines.append)
    one = next(v for k, v in out.items() if k.startswith("1 env"))
    assert one["ratio_wall"] == pytest.approx(2.0) and one["ratio_cpu"] == pytest.approx(1.0)  # round 2 only
    vector = next(v for k, v in out.items() if k.startswith("ProcessVectorEnv"))
    assert vector["ratio_wall"] == pytest.approx(2.0) and vector["ratio_cpu"] is None
    assert any("CPU -x" in line for line in lines)


@pytest.mark.skipif(not (ROOT / ".venv" / "bin" / "python").is_file(), reason="needs this checkout's .venv")
def test_against_this_checkout_runs_every_measurement_in_fresh_processes(built_scenes_root):
    """The runner really runs in a checkout (here this one against itself): every row has figures."""
    out = bench.bench_against(
        ROOT, built_scenes_root, ["train_000"], 20, 5, 2, rounds=1, print_fn=lambda *_: None
    )
    assert len(out) == 3
    for row in out.values():
        (wall, cpu), (bwall, _) = row["this"][0], row["baseline"][0]
        assert wall > 0 and bwall > 0 and (cpu is None or cpu > 0)
        assert row["ratio_wall"] > 0
