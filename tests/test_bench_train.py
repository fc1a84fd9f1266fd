"""`commnav bench train` on a tiny config: the real loop with an env worker process, figures printed."""

from __future__ import annotations

import pytest

from commnav.policies.bench_train import PAPER_STEPS_PER_S, bench_train


def test_bench_train_prints_speed_phases_load_and_the_paper_ratio(built_scenes_root):
    lines = []
    r = bench_train(
        num_envs=2,
        workers=1,
        rollout=64,  # 256 timed steps: enough CPU ticks (10 ms) of the worker to read
        updates=2,
        warmup=1,
        hidden=16,
        scenes_root=built_scenes_root,
        print_fn=lines.append,
    )
    text = "\n".join(lines)
    assert r["steps_per_s"] > 0 and r["cpu_s_per_1k_steps"]["env_workers"] > 0  # /proc read the worker
    assert set(r["phase_s_per_1k_steps"]) == {"env", "inference", "update"}
    assert r["ratio_to_paper"] == pytest.approx(r["steps_per_s"] / PAPER_STEPS_PER_S)
    for part in ("env-steps/s (wall clock)", "load average", "Caveat:", "CPU s per 1,000 steps"):
        assert part in text


def test_bench_train_bad_counts_are_one_clear_error():
    with pytest.raises(ValueError, match="--updates and --warmup must be >= 1"):
        bench_train(updates=0)


def test_bench_train_dagger_times_the_real_dagger_stage_with_its_phases(built_scenes_root):
    lines = []
    r = bench_train(
        algo="dagger",
        num_envs=2,
        workers=2,  # worker processes (DAgger runs one worker in-process)
        rollout=64,
        updates=2,
        warmup=2,  # the replay buffer holds 2 rollouts when the timing starts
        hidden=16,
        scenes_root=built_scenes_root,
        print_fn=lines.append,
    )
    text = "\n".join(lines)
    assert r["config"]["algo"] == "dagger" and r["steps_per_s"] > 0
    phases = r["phase_s_per_1k_steps"]
    assert set(phases) == {"env", "inference", "update"} and all(v > 0 for v in phases.values())
    assert r["cpu_s_per_1k_steps"]["env_workers"] > 0  # the teacher runs in the worker processes
    assert "DAgger (teacher explorer in the env workers)" in text and "load average" in text


def test_bench_train_baseline_runs_both_checkouts_alternately_and_compares_results(built_scenes_root):
    """This checkout against itself: the same code, so the logs and weights must be identical."""
    from pathlib import Path

    lines = []
    here = Path(__file__).resolve().parent.parent
    r = bench_train(
        algo="dagger",
        num_envs=2,
        workers=1,
        rollout=16,
        updates=1,
        warmup=1,
        hidden=16,
        scenes_root=built_scenes_root,
        print_fn=lines.append,
        baseline=here,
    )
    ab = r["ab"]
    assert ab["identical_log"] and ab["identical_weights"]
    assert ab["ratio"] > 0 and set(ab["best_steps_per_s"]) == {"this", "baseline"}
    assert any("ratio (this / baseline" in line for line in lines)


def test_bench_train_bad_options_are_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown --algo 'sac': choose ppo or dagger"):
        bench_train(algo="sac")
    with pytest.raises(ValueError, match="not a CommNav checkout"):
        bench_train(algo="dagger", baseline=tmp_path)
    with pytest.raises(ValueError, match="PPO update options"):
        bench_train(algo="dagger", bf16=True)
