"""docs/bench/current_table.py: the current benchmarks table is read from raw outputs, never typed in."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("current_table", ROOT / "docs/bench/current_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(out: Path, name: str, body: str, exit_status: int = 0, load=(1.0, 1.5), wall=30.0) -> None:
    (out / f"{name}.txt").write_text(
        f"command: /x/.venv/bin/python -m commnav_cli bench {name} --out /tmp/x\n"
        f"load_before: {load[0]}\n{body}\nexit: {exit_status}\nwall_s: {wall}\nload_after: {load[1]}\n"
    )


def test_rows_are_read_from_the_raw_files_and_checked_against_their_goals(tmp_path):
    ct = _module()
    (tmp_path / "machine.txt").write_text("date: D\ncommit: abc1234\ncpu: CPU X\ncores: 2\nram: 8 GiB\n")
    _row(
        tmp_path,
        "scenes",
        "  this: 20.0 houses/s (1000 in 50.0 s, command 52.0 s, CPU 40.0 s = 40 ms per house); projected "
        "10,000 houses: 8.4 min; load 1 -> 1\n    peak RSS main 213 MB, largest worker 169 MB; RSS a quarter "
        "in / at the end: main 200 MB / 210 MB, worker 160 MB / 240 MB",
    )
    _row(tmp_path, "collect", "200000 ...: 6.5 s wall, 30,987 instances/s (goal >= 20,000)", load=(3.5, 2.0))
    _row(tmp_path, "bench_train", "nothing useful", exit_status=124)
    _row(tmp_path, "ppo", "")
    rows = [{"run_steps": 1024, "time": 100.0}, {"run_steps": 33792, "time": 110.0}]
    (tmp_path / "ppo_train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = ct.table(tmp_path)
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("|")}
    scenes = next(v for k, v in lines.items() if "scenes build" in k)
    # 8.4 min is within the goal, but the worker grew from 160 to 240 MB: not flat, not met.
    assert "**8.4 min** projected from 1000 houses" in scenes and "not met (memory grows)" in scenes
    assert "`commnav bench scenes`" in scenes and "/tmp/x" not in scenes
    assert "**30,987 instances/s** (6.5 s) | >= 20,000 instances/s | **met** | 3.5 -> 2.0" in text
    assert "failed (exit 124): printed no figure" in next(v for k, v in lines.items() if "PPO loop" in k)
    ppo = next(v for k, v in lines.items() if k.startswith("PPO end to end"))
    assert "**3,277 env-steps/s** after the first update" in ppo and "1,126 env-steps/s over the whole" in ppo
    assert "not run" in next(v for k, v in lines.items() if "explorer" in k)
    assert "pretraining" not in text  # the optional row is left out when it did not run
    assert "commit abc1234" in text and "**Measured under load**" in text  # collect ran at load 3.5


def test_update_replaces_only_the_marked_block(tmp_path):
    ct = _module()
    doc = tmp_path / "BENCHMARKS.md"
    doc.write_text(f"# B\n\nintro\n\n{ct.BEGIN}\nold table\n{ct.END}\n\nafter\n")
    ct.update_block(doc, "new table\n")
    assert doc.read_text() == f"# B\n\nintro\n\n{ct.BEGIN}\nnew table\n{ct.END}\n\nafter\n"
    bench = (ROOT / "docs/BENCHMARKS.md").read_text()
    assert ct.BEGIN in bench and ct.END in bench  # the shipped doc has the block current.sh fills
