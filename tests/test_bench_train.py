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
