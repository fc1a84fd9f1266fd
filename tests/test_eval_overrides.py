"""Every task constant from the command line (`--set key=value`) or a config file (`--config FILE`)."""

from __future__ import annotations

import json

import pytest

from commnav.eval.api import evaluate
from commnav.eval.overrides import OverrideError, load_config_file, parse_set_items, task_overrides
from commnav.tasks.episodes import build_episode_set_file


@pytest.fixture(scope="module")
def episode_set(built_scenes_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("episodes") / "test_h2.json"
    build_episode_set_file(
        split="test", count=2, num_humans=2, seed=0, scenes_root=built_scenes_root, out=path
    )
    return path


def test_values_are_typed_by_the_field():
    got = parse_set_items(
        [
            "sight_range=4",
            "max_episode_steps=300",
            "end_on_success=yes",
            "follow_band=1.0,2.5",
            'extras={"note": "x"}',
        ]
    )
    assert got == {
        "sight_range": 4.0,
        "max_episode_steps": 300,
        "end_on_success": True,
        "follow_band": (1.0, 2.5),
        "extras": {"note": "x"},
    }
    assert type(got["sight_range"]) is float and type(got["max_episode_steps"]) is int
    assert parse_set_items(["end_on_success=false"]) == {"end_on_success": False}


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("bogus=1", "unknown task config key 'bogus' (--set bogus=1): valid keys are band_reward, "),
        ("sight_range", "is not key=value"),
        ("=3", "is not key=value"),
        ("sight_range=far", "sight_range (--set sight_range=far) must be a number, not 'far'"),
        ("sight_range=inf", "must be a finite number"),
        ("max_episode_steps=1.5", "must be an integer"),
        ("end_on_success=maybe", "must be true or false"),
        ("follow_band=1.0", "takes 2 comma-separated values (e.g. follow_band=1.0,2.0)"),
        ("extras=[1]", "must be a JSON object"),
    ],
)
def test_bad_items_are_one_line_errors(item, message):
    with pytest.raises(OverrideError) as info:
        parse_set_items([item])
    assert message in str(info.value) and "\n" not in str(info.value)


def test_unknown_key_lists_every_valid_key():
    import dataclasses

    from commnav.tasks.config import TaskConfig

    with pytest.raises(OverrideError) as info:
        parse_set_items(["sightrange=4"])
    for f in dataclasses.fields(TaskConfig):
        assert f.name in str(info.value)


def test_range_checks_are_taskconfig_validate():
    with pytest.raises(OverrideError, match="bad task config: num_humans must be >= 1"):
        task_overrides(set_items=["num_humans=0"])


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_config_file_then_set_items_on_top(tmp_path, suffix):
    path = tmp_path / f"task{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"sight_range": 4, "follow_band": [1.0, 2.5], "max_episode_steps": 900}))
    else:
        path.write_text("sight_range = 4\nfollow_band = [1.0, 2.5]\nmax_episode_steps = 900\n")
    assert load_config_file(path) == {"sight_range": 4.0, "follow_band": (1.0, 2.5), "max_episode_steps": 900}
    merged = task_overrides(path, ["sight_range=3.5"])
    assert merged == {"sight_range": 3.5, "follow_band": (1.0, 2.5), "max_episode_steps": 900}


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("task.yaml", "a: 1", "is not .json or .toml"),
        ("task.json", "{", "does not parse"),
        ("task.json", "[1, 2]", "holds a list, not key/value pairs"),
        ("task.json", '{"nope": 1}', "unknown task config key 'nope' (in task.json)"),
        ("task.json", '{"max_episode_steps": true}', "max_episode_steps (in task.json) must be an integer"),
        ("task.toml", "follow_band = [1.0]", "must be a list of 2 values"),
    ],
)
def test_bad_config_files_are_one_line_errors(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(OverrideError) as info:
        load_config_file(path)
    assert message in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(OverrideError, match="not found"):
        load_config_file(tmp_path / "missing.json")


def test_eval_applies_and_records_both_sources(built_scenes_root, episode_set, tmp_path):
    config = tmp_path / "task.toml"
    config.write_text("max_episode_steps = 40\nepisode_success_steps = 20\nsight_range = 4.0\n")
    results = evaluate(
        "explorer-comm",
        tmp_path / "run",
        episodes=1,
        scenes_root=built_scenes_root,
        episode_set=episode_set,
        workers=1,
        config_file=config,
        set_items=["follow_band=1.0,2.5", "num_humans=2"],
        progress=False,
    )
    assert results["episodes"][0]["steps"] == 40  # the horizon from the file is the one the env ran
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    assert saved["task_config"]["sight_range"] == 4.0 and saved["task_config"]["follow_band"] == [1.0, 2.5]
    assert saved["config"]["task_overrides"] == {
        "max_episode_steps": 40,
        "episode_success_steps": 20,
        "sight_range": 4.0,
        "follow_band": [1.0, 2.5],
    }
    assert saved["config"]["task_sources"] == {
        "config_file": str(config),
        "set": ["follow_band=1.0,2.5", "num_humans=2"],
    }
    summary = (tmp_path / "run" / "summary.md").read_text()
    assert (
        "- task overrides: episode_success_steps=20, follow_band=[1.0, 2.5], max_episode_steps=40" in summary
    )


def test_study_axes_are_set_once(built_scenes_root, episode_set, tmp_path):
    with pytest.raises(ValueError, match="--num-humans 3 and num_humans=2 .* disagree"):
        evaluate(
            "explorer",
            tmp_path / "x",
            episodes=1,
            num_humans=3,
            set_items=["num_humans=2"],
            scenes_root=built_scenes_root,
            episode_set=episode_set,
        )
    with pytest.raises(OverrideError, match="unknown task config key 'bogus'"):
        evaluate(
            "explorer",
            tmp_path / "x",
            episodes=1,
            set_items=["bogus=1"],
            scenes_root=built_scenes_root,
            episode_set=episode_set,
        )
    assert not (tmp_path / "x").exists()


def test_sampling_constants_go_into_the_episode_set(built_scenes_root, episode_set, tmp_path):
    """ignore_robot_prob only shapes sampling: a fixed set bakes it into each episode's ignore_robot
    flags, so eval refuses it (it would silently do nothing) and `episodes build --set` takes it."""
    from typer.testing import CliRunner

    from commnav_cli.main import app

    with pytest.raises(ValueError, match="ignore_robot_prob is fixed by each episode of a set"):
        evaluate(
            "explorer",
            tmp_path / "x",
            episodes=1,
            set_items=["ignore_robot_prob=1.0"],
            scenes_root=built_scenes_root,
            episode_set=episode_set,
        )
    out = tmp_path / "all_ignore.json"
    args = ["episodes", "build", "--scenes", str(built_scenes_root), "--count", "3", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--set", "ignore_robot_prob=1.0"])
    assert result.exit_code == 0, result.output
    episodes = json.loads(out.read_text())["episodes"]
    assert all(all(ep["ignore_robot"]) for ep in episodes)
    result = CliRunner().invoke(app, [*args, "--set", "ignore_robot_prob=2"])
    assert result.exit_code == 2 and "ignore_robot_prob" in result.stderr


def test_a_tuple_error_suggests_a_valid_value():
    """Before (review R4): the suggestion was follow_band=1.0,1.0, an empty band TaskConfig rejects."""
    with pytest.raises(OverrideError) as info:
        parse_set_items(["follow_band=1.0"])
    example = str(info.value).split("(e.g. ")[1].split(")")[0]
    from commnav.tasks.config import TaskConfig

    TaskConfig.from_overrides(**parse_set_items([example]))  # must not raise


# --- the one typed KEY=VALUE parser, for every settings object (commnav/typed.py, policies/settings.py) ---
def test_ppo_and_dagger_items_are_typed_by_their_fields():
    from commnav.policies.dagger import DAggerArgs
    from commnav.policies.ppo import PPOArgs
    from commnav.typed import parse_items

    got = parse_items(PPOArgs, ["info_keys=a,b", "log_std=none", "anneal_lr=yes", "lr=1e-3"], "--ppo")
    assert got == {
        "info_keys": ("a", "b"),
        "log_std": None,
        "anneal_lr": True,
        "lr": 1e-3,
    }  # not ('a', ',', 'b')
    assert parse_items(PPOArgs, ["log_std=-1.5", "update_threads=2"], "--ppo") == {
        "log_std": -1.5,
        "update_threads": 2,
    }
    assert parse_items(DAggerArgs, ["loss=nll", "keep-snapshots=true"], "--dagger") == {
        "loss": "nll",
        "keep_snapshots": True,
    }
    with pytest.raises(OverrideError, match=r"^epochs \(--ppo epochs=2.5\) must be an integer, not '2.5'$"):
        parse_items(PPOArgs, ["epochs=2.5"], "--ppo")
    with pytest.raises(
        OverrideError, match=r"unknown dagger option key 'lrr' \(--dagger lrr=1\): valid keys"
    ):
        parse_items(DAggerArgs, ["lrr=1"], "--dagger", "dagger option")


def test_run_settings_are_set_once():
    from commnav.policies.ppo import PPOArgs
    from commnav.policies.settings import SettingError, TrainSettings, resolve_settings

    s = resolve_settings(
        flags={"ppo_steps": ("--ppo-steps", 64), "num_envs": ("--num-envs", 2)}, ppo_items=["minibatches=1"]
    )
    assert (s.dagger.steps, s.ppo.total_steps, s.ppo.num_envs, s.ppo.workers) == (1_000_000, 64, 2, 2)
    assert s.dagger.seed == s.ppo.seed == s.seed == 0  # one seed
    # --ppo num_envs=16 alone sets num_envs; against --num-envs 8 it is an error (was: silently overwritten).
    assert resolve_settings(flags={"ppo_steps": ("--ppo-steps", 8)}, ppo_items=["num_envs=16"]).num_envs == 16
    with pytest.raises(SettingError, match="--ppo num_envs=16 conflicts with --num-envs 8"):
        resolve_settings(
            flags={"num_envs": ("--num-envs", 8), "ppo_steps": ("--ppo-steps", 8)}, ppo_items=["num_envs=16"]
        )
    assert resolve_settings(
        flags={"num_envs": ("--num-envs", 16), "ppo_steps": ("--ppo-steps", 8)}, ppo_items=["num_envs=16"]
    )
    with pytest.raises(SettingError, match="--dagger seed=3 conflicts with --seed 1"):
        resolve_settings(flags={"seed": ("--seed", 1)}, dagger_items=["seed=3"])
    # The Python API alike: a sub-object that disagrees with the run is an error, not overwritten.
    with pytest.raises(SettingError, match="ppo.num_envs=16 conflicts with num_envs=4"):
        TrainSettings(ppo_steps=8, ppo=PPOArgs(num_envs=16))
    with pytest.raises(SettingError, match="PPO options .* with --ppo-steps 0"):
        resolve_settings(ppo_items=["lr=1e-3"])


def test_experiment_file_round_trip_and_conflicts(tmp_path):
    from commnav.policies.settings import (
        SettingError,
        build_settings,
        file_values,
        resolve_settings,
        settings_toml,
    )

    s = resolve_settings(
        flags={"ppo_steps": ("--ppo-steps", 64), "policy": ("--policy", "sda")},
        set_items=["follow_band=1.0,2.5", 'extras={"a": 1}'],
        ppo_items=["info_keys=x,y", "lr=3e-05"],
        dagger_items=["loss=nll"],
    )
    path = tmp_path / "run.toml"
    path.write_text(settings_toml(s))
    assert build_settings(file_values(path)) == s
    assert resolve_settings(path, {"policy": ("--policy", "sda")}) == s  # repeating a value is fine
    with pytest.raises(SettingError, match=r"--policy ddppo conflicts with policy = 'sda' in run.toml"):
        resolve_settings(path, {"policy": ("--policy", "ddppo")})
    with pytest.raises(SettingError, match=r"--ppo lr=0.001 conflicts with ppo.lr = 3e-05 in run.toml"):
        resolve_settings(path, ppo_items=["lr=1e-3"])
    path.write_text("sight_range = 4.0\n")  # a task-constants file is not an experiment file
    with pytest.raises(
        SettingError, match=r"unknown training setting 'sight_range' in run.toml \(task constants go"
    ):
        resolve_settings(path)


def test_training_settings_reference_lists_every_setting():
    from pathlib import Path

    from commnav.policies.settings import TrainSettings

    doc = (Path(__file__).resolve().parents[1] / "docs" / "TRAINING_SETTINGS.md").read_text()
    keys = [k for k in TrainSettings(ppo_steps=1).flat() if not k.startswith("task.")]
    missing = [k for k in keys if f"`{k.split('.')[-1]}`" not in doc]
    assert not missing, f"docs/TRAINING_SETTINGS.md does not list {missing}"
