"""The `commnav` command line: bad input is one line on stderr and exit code 2, for every command;
anything else (a RuntimeError from torch or NCCL, a library's own ValueError) keeps its traceback."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

import commnav.eval.collect
import commnav.eval.compare
from commnav.tasks.episodes import build_episode_set_file
from commnav_cli.main import app

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


@pytest.fixture(scope="module")
def episode_set(built_scenes_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("episodes") / "test_h2.json"
    build_episode_set_file(split="test", count=2, scenes_root=built_scenes_root, out=path)
    return path


def one_line_error(args: list[str], fragment: str) -> str:
    result = runner.invoke(app, args)
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert fragment in lines[0], lines[0]
    return lines[0]


def test_eval_bad_input(built_scenes_root, episode_set, tmp_path):
    common = [
        "--scenes",
        str(built_scenes_root),
        "--episode-set",
        str(episode_set),
        "--out",
        str(tmp_path / "r"),
    ]
    ev = ["eval", "--episodes", "1", "--workers", "1"]
    one_line_error([*ev, "--policy", "teleport", *common], "unknown policy 'teleport'")
    one_line_error([*ev, "--policy", "explorer", "--mask", "x_q", *common], "x_q")
    one_line_error(
        [*ev, "--policy", "explorer", "--set", "bogus=1", *common], "unknown task config key 'bogus'"
    )
    one_line_error([*ev, "--policy", "explorer", "--set", "sight_range=far", *common], "must be a number")
    one_line_error([*ev, "--policy", "explorer", "--set", "num_humans=0", *common], "num_humans must be >= 1")
    one_line_error(
        [*ev, "--policy", "explorer", "--config", str(tmp_path / "none.toml"), *common], "config file"
    )
    one_line_error(
        [*ev, "--policy", "explorer", "--house", "kitchen", *common], "no episodes in house 'kitchen'"
    )
    one_line_error(
        [*ev, "--policy", "explorer", "--num-humans", "3", "--set", "num_humans=2", *common], "disagree"
    )
    one_line_error(["eval", "--policy", "explorer", "--scenes", str(tmp_path / "nowhere")], "scene folder")
    one_line_error(
        [
            "eval",
            "--policy",
            "explorer",
            "--scenes",
            str(built_scenes_root),
            "--episode-set",
            str(tmp_path / "x.json"),
        ],
        "not found: build it with `commnav episodes build`",
    )
    one_line_error(
        ["eval", "--policy", "explorer", "--scenes", str(built_scenes_root), "--episodes", "0"], "--episodes"
    )
    assert not (tmp_path / "r").exists()


def test_episodes_build_bad_input(built_scenes_root, tmp_path):
    one_line_error(["episodes", "build", "--scenes", str(tmp_path / "nowhere")], "not found")
    one_line_error(
        ["episodes", "build", "--scenes", str(built_scenes_root), "--house", "kitchen"], "'kitchen'"
    )
    one_line_error(
        ["episodes", "build", "--scenes", str(built_scenes_root), "--split", "attic"], "unknown split"
    )
    one_line_error(["episodes", "build", "--scenes", str(built_scenes_root), "--count", "0"], "--count")


def test_view_bad_input(built_scenes_root, episode_set, tmp_path):
    base = ["view", "episode", "--scenes", str(built_scenes_root), "--episode-set", str(episode_set)]
    one_line_error([*base, "--index", "7", "--out", str(tmp_path / "e.rrd")], "holds 2")
    one_line_error([*base, "--policy", "teleport", "--out", str(tmp_path / "e.rrd")], "unknown policy")
    one_line_error([*base, "--index", "-1"], "--index")
    assert not (tmp_path / "e.rrd").exists()


def test_bench_bad_input(built_scenes_root, tmp_path):
    one_line_error(["bench", "env", "--scenes", str(tmp_path / "nowhere")], "not found")
    one_line_error(["bench", "env", "--scenes", str(built_scenes_root), "--house", "kitchen"], "'kitchen'")
    one_line_error(
        ["bench", "env", "--scenes", str(built_scenes_root), "--episode-set", str(tmp_path / "x.json")],
        "not found",
    )
    one_line_error(["bench", "geodesic", "--scene", str(tmp_path / "nowhere")], "nowhere")


def test_report_and_scenes_bad_input(tmp_path, monkeypatch):
    one_line_error(["report", str(tmp_path)], "not a finished evaluation run")
    one_line_error(
        ["scenes", "build", "--from-mesh", str(tmp_path / "plan.obj"), "--out", str(tmp_path / "s")],
        "plan.obj",
    )
    (tmp_path / "notes.txt").write_text("not a mesh")
    one_line_error(
        ["scenes", "build", "--from-mesh", str(tmp_path / "notes.txt"), "--out", str(tmp_path / "s")], "notes"
    )
    one_line_error(["scenes", "build", "--split", "attic", "--out", str(tmp_path / "s")], "unknown split")
    monkeypatch.setenv("COMMNAV_SCENES", str(tmp_path / "nowhere"))
    one_line_error(["scenes", "show", "test_000"], "missing")


def test_library_failures_keep_their_tracebacks(monkeypatch):
    """Not bad input: a RuntimeError (torch, NCCL, a failed episode) or a ValueError that a library
    raised is a bug or a broken setup, so the CLI neither shortens it nor turns it into exit code 2."""
    from commnav.eval import api as eval_api

    def nccl(**kwargs):
        raise RuntimeError("NCCL error: unhandled system error (run with NCCL_DEBUG=INFO for details)")

    monkeypatch.setattr(eval_api, "evaluate", nccl)
    result = runner.invoke(app, ["eval", "--policy", "explorer"])
    assert result.exit_code == 1 and isinstance(result.exception, RuntimeError)
    assert "error:" not in result.stderr

    def library_bug(**kwargs):
        json.loads("{broken")  # a ValueError raised inside the json module, not by a CommNav check

    monkeypatch.setattr(eval_api, "evaluate", library_bug)
    result = runner.invoke(app, ["eval", "--policy", "explorer"])
    assert result.exit_code == 1 and isinstance(result.exception, json.JSONDecodeError)


def test_user_error_detection_is_by_origin():
    from commnav.eval.overrides import OverrideError, parse_set_items
    from commnav_cli.main import is_user_error

    try:
        parse_set_items(["bogus=1"])
    except OverrideError as exc:
        assert is_user_error(exc)
    try:
        json.loads("{")
    except ValueError as exc:
        assert not is_user_error(exc)
    try:
        Path("/nonexistent/commnav").read_text()
    except FileNotFoundError as exc:
        assert is_user_error(exc)  # a path the user gave, wherever it was opened
    assert not is_user_error(RuntimeError("CUDA out of memory"))


def test_python_dash_m_runs_the_cli(tmp_path):
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    ok = subprocess.run(
        [sys.executable, "-m", "commnav_cli", "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert ok.returncode == 0 and "eval" in ok.stdout and "episodes" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "commnav_cli", "eval", "--policy", "teleport"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        "error: unknown policy 'teleport': choose one of oracle, explorer, explorer-comm, asker, "
        "asker-masked, random, still, a learned policy name with --checkpoint PATH, or a checkpoint path "
        "ending in .pt"
    ]


def test_scene_warnings_are_one_line(tmp_path):
    """Before (review R5): a house warning printed Python's format, naming a CLI source line and echoing
    its code ("/.../commnav_cli/main.py:118: SceneWarning: ... \\n  build_scenes(")."""
    from tests import plans

    mesh = tmp_path / "flat.obj"
    plans.front_door_house("storeroom").export(str(mesh))
    result = runner.invoke(
        app, ["scenes", "build", str(mesh), "--out", str(tmp_path / "s"), "--workers", "1"]
    )
    assert result.exit_code == 0, result.output
    warned = [line for line in result.stderr.splitlines() if "disconnected free regions" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: import_flat: "), result.stderr
    assert "main.py" not in result.stderr and "build_scenes(" not in result.stderr, result.stderr


# --- Ctrl-C ------------------------------------------------------------------------------------------
def test_ctrl_c_in_eval_says_how_to_continue_and_exits_130(built_scenes_root, tmp_path):
    """SIGINT mid-run: one line on stderr (no traceback), exit code 130, and the finished episodes kept."""
    episodes = tmp_path / "many.json"
    build_episode_set_file(split="test", count=200, scenes_root=built_scenes_root, out=episodes)
    out = tmp_path / "run"
    # explorer: full-length episodes (about a second each), so the signal lands mid-run on any machine
    cmd = [sys.executable, "-m", "commnav_cli", "eval", "--policy", "explorer", "--episodes", "200"]
    cmd += ["--workers", "1", "--scenes", str(built_scenes_root), "--episode-set", str(episodes)]
    # A child inherits an ignored SIGINT (as from a background job of a script), and Python then never
    # turns it into KeyboardInterrupt: give the command the disposition a terminal would.
    proc = subprocess.Popen(
        [*cmd, "--out", str(out)],
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    log = out / "episodes.jsonl"
    deadline = time.monotonic() + 240
    while not (log.is_file() and log.read_text().count("\n") >= 1) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert (
        stderr.strip().splitlines()[-1]
        == "interrupted: rerun the same command to resume (finished work is kept)"
    )
    assert 1 <= log.read_text().count("\n") < 200, "the run ended before the signal: make it longer"


def test_ctrl_c_message_names_resume_only_where_a_command_has_it(monkeypatch, tmp_path):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(commnav.eval.collect, "collect", interrupted)
    monkeypatch.setattr(commnav.eval.compare, "compare_runs", interrupted)
    result = runner.invoke(app, ["collect", "--out", str(tmp_path / "c")])
    assert (result.exit_code, result.stderr.strip()) == (130, "interrupted: rerun with --resume")
    result = runner.invoke(app, ["compare", str(tmp_path / "a"), str(tmp_path / "b")])
    assert (result.exit_code, result.stderr.strip()) == (130, "interrupted")


# --- plot-training --out -----------------------------------------------------------------------------------
def test_plot_training_writes_where_out_says(tmp_path):
    """A .png in a folder not yet made, an existing folder, a new folder name: each gets the PNG."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(ROOT / "docs/results/training/logs/comm-ft.jsonl", run / "train_log.jsonl")
    (tmp_path / "figs").mkdir()
    for out, written in [
        ("new/sub/curves.png", "new/sub/curves.png"),
        ("figs", "figs/learning_curves.png"),
        ("plots", "plots/learning_curves.png"),
    ]:
        result = runner.invoke(app, ["plot-training", str(run), "--out", str(tmp_path / out)])
        assert result.exit_code == 0, (result.output, result.exception)
        assert (tmp_path / written).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", out
        assert result.stdout.strip() == f"wrote {tmp_path / written}"
    one_line_error(
        ["plot-training", str(run), "--out", str(tmp_path / "c.jpg")], "give a .png path or a folder"
    )


# --- eval --episodes extends a run -------------------------------------------------------------------------
def test_eval_extends_a_run_to_more_episodes(built_scenes_root, episode_set, tmp_path):
    out = tmp_path / "run"
    cmd = ["eval", "--policy", "random", "--workers", "1", "--scenes", str(built_scenes_root)]
    cmd += [
        "--episode-set",
        str(episode_set),
        "--set",
        "max_episode_steps=40",
        "--set",
        "episode_success_steps=40",
        "--out",
        str(out),
    ]
    assert runner.invoke(app, [*cmd, "--episodes", "1"]).exit_code == 0
    first = (out / "episodes.jsonl").read_text()
    result = runner.invoke(app, [*cmd, "--episodes", "2"])
    assert result.exit_code == 0, (result.output, result.exception)
    assert (out / "episodes.jsonl").read_text().startswith(first)  # the first row kept, not rerun
    timing = json.loads((out / "results.json").read_text())["timing"]
    assert (timing["episodes_resumed"], timing["episodes_run"]) == (1, 1)


# --- --workers 0 -------------------------------------------------------------------------------------------
def _commands_with_workers():
    import typer.main

    group = typer.main.get_command(app)

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                yield from walk(sub, [*path, name])
        else:
            yield " ".join(path), {p.name: p for p in cmd.params}

    return {path: params["workers"] for path, params in walk(group, []) if "workers" in params}


def test_workers_zero_is_documented_alike_in_every_command():
    from commnav_cli.main import WORKERS_HELP

    found = _commands_with_workers()
    assert {"eval", "collect", "train", "finetune", "scenes build", "bench collect"} <= set(found)
    for path, param in found.items():
        assert WORKERS_HELP in (param.help or ""), path


def test_workers_zero_means_one_per_core_in_eval_collect_and_train(built_scenes_root, episode_set, tmp_path):
    """eval, collect and train refused --workers 0 ('must be >= 1'); scenes build took it as all cores."""
    from commnav.cores import resolve_workers, usable_cores

    assert resolve_workers(0) == usable_cores() and resolve_workers(3) == 3
    with pytest.raises(ValueError, match="--workers must be an integer >= 0.*0 means one per CPU core"):
        resolve_workers(-1)
    short = ["--set", "max_episode_steps=40", "--set", "episode_success_steps=40"]
    out = tmp_path / "eval"
    result = runner.invoke(
        app,
        [
            "eval",
            "--policy",
            "random",
            "--episodes",
            "1",
            "--workers",
            "0",
            "--scenes",
            str(built_scenes_root),
        ]
        + ["--episode-set", str(episode_set), *short, "--out", str(out)],
    )
    assert result.exit_code == 0, (result.output, result.exception)
    assert json.loads((out / "results.json").read_text())["config"]["workers"] == usable_cores()
    result = runner.invoke(
        app,
        [
            "collect",
            "--out",
            str(tmp_path / "comm"),
            "--instances",
            "20",
            "--val-houses",
            "0",
            "--workers",
            "0",
        ]
        + ["--scenes", str(built_scenes_root), "--no-progress"],
    )
    assert result.exit_code == 0, (result.output, result.exception)
    # train: --workers 0 passes its check; the next one (a message teacher for a policy without messages)
    # answers instead.
    one_line_error(
        ["train", "--policy", "ddppo", "--teacher", "asker", "--workers", "0", "--out", str(tmp_path / "t")],
        "reads messages but ddppo trains without them",
    )
    one_line_error(
        [
            "eval",
            "--policy",
            "random",
            "--episodes",
            "1",
            "--workers",
            "-1",
            "--scenes",
            str(built_scenes_root),
        ]
        + ["--episode-set", str(episode_set), "--out", str(tmp_path / "e2")],
        "--workers must be an integer >= 0",
    )


# --- errors name the CLI's flags ---------------------------------------------------------------------------
def test_errors_name_cli_flags_not_keyword_arguments(built_scenes_root, episode_set, tmp_path):
    """Each used to print a Python name (seeds=[0], record, count, num_envs, comm_mode) or a traceback."""
    ev = [
        "eval",
        "--policy",
        "explorer",
        "--episodes",
        "1",
        "--workers",
        "1",
        "--scenes",
        str(built_scenes_root),
    ]
    ev += ["--episode-set", str(episode_set), "--out", str(tmp_path / "e")]
    for args, fragment in [
        ([*ev, "--seeds", "0"], "--seeds 1"),
        ([*ev, "--record", "-1"], "--record must be"),
        ([*ev, "--comm-mode", "telepathy"], "(--comm-mode): choose one of none, structured, language"),
        ([*ev, "--comm-mode", "none", "--mask", "x_h"], "--mask x_h given with --comm-mode none"),
        ([*ev, "--verbaliser", "precise"], "--verbaliser precise given with --comm-mode none"),
        (["scenes", "build", "--out", str(tmp_path / "s"), "--count", "-1"], "--count must be >= 0"),
        (["scenes", "build", "--out", str(tmp_path / "s"), "--seed", "-1"], "--seed must be"),
        (["scenes", "build", "--out", str(tmp_path / "s"), "--split", "bogus"], "'bogus' (--split)"),
        (
            [
                "episodes",
                "build",
                "--scenes",
                str(built_scenes_root),
                "--seed",
                "-1",
                "--out",
                str(tmp_path / "x"),
            ],
            "--seed must be",
        ),
        (
            ["bench", "env", "--scenes", str(built_scenes_root), "--num-envs", "0"],
            "--num-envs, --steps and --rounds must be >= 1",
        ),
        (["bench", "geodesic", "--queries", "0"], "--queries must be >= 1"),
    ]:
        line = one_line_error(args, fragment)
        assert not any(f"{name}=" in line for name in ("seeds", "record", "num_envs", "count", "seed")), line


# --- scenes show: a legend ---------------------------------------------------------------------------------
def test_scenes_show_writes_a_preview_with_a_legend(built_scenes_root, tmp_path, monkeypatch):
    import numpy as np
    from PIL import Image

    from commnav.scenes.preview import _COLORS, legend_entries

    house = built_scenes_root / "train_000"
    stored = (house / "preview.png").read_bytes()
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["scenes", "show", "train_000", "--scenes", str(built_scenes_root)])
    assert result.exit_code == 0, (result.output, result.exception)
    png = tmp_path / "runs" / "scenes" / "train_000.png"
    assert result.stdout.strip().splitlines()[-1] == "preview: runs/scenes/train_000.png"
    plan_height = Image.open(house / "preview.png").height
    image = np.asarray(Image.open(png).convert("RGB"))
    legend = image[plan_height:]
    assert legend.shape[0] >= 16, "a legend strip under the plan"
    meta = json.loads((house / "meta.json").read_text())
    keys = [k for k, _ in legend_entries(meta)]
    assert {"wall", "furniture", "navigable", "door", "robot", "human"} <= set(keys)
    for key in keys:
        assert (legend == _COLORS[key]).all(axis=-1).sum() >= 50, f"no {key} swatch in the legend"
    assert (house / "preview.png").read_bytes() == stored  # part of the house's content hash: untouched


def test_eval_help_lists_every_scripted_policy():
    """The --policy help is written out by hand (the CLI imports no policy code at start-up): it must
    name every scripted policy the library builds."""
    from commnav.policies import SCRIPTED

    text = CliRunner().invoke(app, ["eval", "--help"], terminal_width=400).output
    missing = [name for name in SCRIPTED if name not in text]
    assert not missing, f"commnav eval --help does not name {missing}"
