"""policies.train_log.TrainLog (JSONL + TensorBoard + progress) and `commnav plot-training`."""

from __future__ import annotations

import io
import json
import time

import pytest

from commnav.eval.training_plot import PLOT_FILE, plot_training
from commnav.policies.train_log import LOG_FILE, TB_DIR, TrainLog, read_train_log


def rows(n: int, start: int = 0) -> list[dict]:
    return [
        {
            "update": u,
            "steps": 256 * (u + 1),
            "steps_per_s": 1000.0,
            "loss/policy": 0.1 / (u + 1),
            "loss/value": float("nan") if u == 1 else 1.0,
            "S": 0.5,
            "ES": 0.1 * u,
        }
        for u in range(start, n)
    ]


def test_jsonl_and_tensorboard_events(tmp_path):
    log = TrainLog(tmp_path)
    for r in rows(3):
        log.log_update(r)
    log.close()
    got = read_train_log(tmp_path)
    assert [r["update"] for r in got] == [0, 1, 2]
    assert got[1]["loss/value"] is None  # NaN is not JSON: written as null
    assert all("time" in r for r in got)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / TB_DIR))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss/policy")] == [256, 512, 768]
    assert [e.step for e in acc.Scalars("loss/value")] == [256, 768]  # the NaN is skipped
    assert acc.Scalars("ES")[2].value == pytest.approx(0.2)


def test_resume_drops_lines_after_the_checkpoint(tmp_path):
    log = TrainLog(tmp_path, tensorboard=False)
    for r in rows(4):
        log.log_update(r)
    log.close()
    with (tmp_path / LOG_FILE).open("a") as f:
        f.write('{"update": 4, "ste')  # a kill mid-write
    log = TrainLog(tmp_path, tensorboard=False, resume=True)
    log.rewind(update=1, steps=512)
    for r in rows(4, start=2):
        log.log_update(r)
    log.close()
    assert [r["update"] for r in read_train_log(tmp_path)] == [0, 1, 2, 3]


def test_rewind_purges_tensorboard_events_past_the_checkpoint(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = TrainLog(tmp_path)
    for r in rows(4):
        log.log_update({**r, "ES": 1.0})
    log.close()
    log = TrainLog(tmp_path, resume=True)
    log.rewind(update=1, steps=512)
    for r in rows(4, start=2):
        log.log_update({**r, "ES": 2.0})
    log.close()
    acc = EventAccumulator(str(tmp_path / TB_DIR))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("ES")] == [(256, 1.0), (512, 1.0), (768, 2.0), (1024, 2.0)]


def test_rewind_of_one_phase_keeps_the_other_phases_rows(tmp_path):
    log = TrainLog(tmp_path, tensorboard=False)
    for r in rows(3):
        log.log_update({**r, "phase": "dagger"})
    for r in rows(3):
        log.log_update({**r, "phase": "ppo"})
    log.close()
    log = TrainLog(tmp_path, tensorboard=False, resume=True)
    log.rewind(update=0, steps=256, phase="ppo")
    log.close()
    got = [(r["phase"], r["update"]) for r in read_train_log(tmp_path)]
    assert got == [("dagger", 0), ("dagger", 1), ("dagger", 2), ("ppo", 0)]


def test_phases_share_one_step_axis_across_a_resume(tmp_path):
    """DAgger then PPO (each counting its own steps from 0) -> run_steps continues across the phase
    change, in the JSONL, in TensorBoard, and after a rewind of the PPO phase."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = TrainLog(tmp_path)
    for r in rows(2):
        log.log_update({**r, "phase": "dagger"})
    for r in rows(3):
        log.log_update({**r, "phase": "ppo"})
    log.close()
    # TensorBoard reads a folder's event files in name order, and a name is <creation second>.<host>.
    # <pid>.<writer counter>: two writers of one process in the same second sort by the counter as text
    # (".10" before ".9"), which reads the resumed file first. A real resume comes seconds after the
    # run's first writer; here the test must wait for the next second to be one.
    start = int(time.time())
    while int(time.time()) == start:
        time.sleep(0.05)
    log = TrainLog(tmp_path, resume=True)
    log.rewind(update=0, steps=256, phase="ppo")
    for r in rows(3, start=1):
        log.log_update({**r, "phase": "ppo"})
    log.close()
    got = [(r["phase"], r["run_steps"]) for r in read_train_log(tmp_path)]
    assert got == [("dagger", 256), ("dagger", 512), ("ppo", 768), ("ppo", 1024), ("ppo", 1280)]
    acc = EventAccumulator(str(tmp_path / TB_DIR))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss/policy")] == [256, 512, 768, 1024, 1280]
    assert plot_training([tmp_path]).is_file()


def test_a_fresh_run_replaces_an_old_log(tmp_path):
    for _ in range(2):
        log = TrainLog(tmp_path, tensorboard=False)
        log.log_update(rows(1)[0])
        log.close()
    assert len(read_train_log(tmp_path)) == 1


def test_other_ranks_write_nothing(tmp_path):
    log = TrainLog(tmp_path / "run", is_main=False)
    with log.progress(100):
        log.log_update(rows(1)[0])
    log.close()
    assert not (tmp_path / "run").exists()


def test_progress_prints_plain_lines_off_a_terminal(tmp_path):
    stream = io.StringIO()
    log = TrainLog(tmp_path, tensorboard=False, print_every_s=0.0, stream=stream)
    with log.progress(1024):
        for r in rows(2):
            log.log_update(r)
    log.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "512/1,024 steps" in lines[1] and "ES 0.10" in lines[1]


def test_plot_training_writes_a_png(tmp_path):
    log = TrainLog(tmp_path, tensorboard=False)
    for r in rows(5):
        log.log_update(r)
    log.close()
    path = plot_training([tmp_path])
    assert path == tmp_path / PLOT_FILE and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_training_cli_errors_are_one_line(tmp_path):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    res = CliRunner().invoke(app, ["plot-training", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "train_log.jsonl does not exist" in res.output
    (tmp_path / LOG_FILE).write_text("")
    res = CliRunner().invoke(app, ["plot-training", str(tmp_path)])
    assert res.exit_code == 2 and "holds no update yet" in res.output
    (tmp_path / LOG_FILE).write_text(json.dumps(rows(1)[0]) + "\n")
    res = CliRunner().invoke(app, ["plot-training", str(tmp_path)])
    assert res.exit_code == 0 and (tmp_path / PLOT_FILE).is_file()


def test_one_throughput_key_also_for_old_dagger_logs(tmp_path):
    """DAgger logged "sps", PPO "steps_per_s" (two series for one quantity): both read as steps_per_s."""
    (tmp_path / LOG_FILE).write_text(
        json.dumps({"phase": "dagger", "update": 1, "steps": 64, "sps": 500.0})
        + "\n"
        + json.dumps({"phase": "ppo", "update": 1, "steps": 64, "steps_per_s": 400.0})
        + "\n"
    )
    rows = read_train_log(tmp_path)
    assert [r.get("steps_per_s") for r in rows] == [500.0, 400.0] and not any("sps" in r for r in rows)
