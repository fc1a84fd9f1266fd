"""`commnav bench eval` (eval/bench.py): its input checks and the command it times."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from commnav.eval.bench import BenchEvalError, Checkout, _eval_command, bench_eval


def test_bad_counts_and_baselines_are_one_line_errors(tmp_path):
    with pytest.raises(BenchEvalError, match="must be >= 1"):
        bench_eval("explorer", episodes=0)
    with pytest.raises(BenchEvalError, match="not a CommNav checkout"):
        Checkout.baseline(tmp_path)
    (tmp_path / "commnav_cli").mkdir()
    with pytest.raises(BenchEvalError, match=r"no \.venv/bin/python: create one there"):
        Checkout.baseline(tmp_path)


def test_the_timed_command_is_the_whole_eval_in_the_checkouts_own_python(tmp_path):
    this = Checkout.this()
    assert this.python == sys.executable and (this.root / "commnav_cli").is_dir()
    cmd = _eval_command(this, "policies/checkpoints/ddppo.pt", 400, 2, tmp_path / "out", None)
    assert cmd[:4] == [sys.executable, "-m", "commnav_cli", "eval"]
    policy = Path(cmd[cmd.index("--policy") + 1])
    assert policy.is_absolute() and policy.is_file()  # both checkouts read the same file
    assert cmd[cmd.index("--episodes") + 1] == "400" and cmd[cmd.index("--workers") + 1] == "2"
    assert "--force" in cmd and "--scenes" not in cmd
    assert _eval_command(this, "explorer", 1, 1, tmp_path, tmp_path / "s")[-2:] == [
        "--scenes",
        str(tmp_path / "s"),
    ]
