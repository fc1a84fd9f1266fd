"""`commnav train --teacher NAME --message-mask x_h,...`: DAgger from another scripted teacher, and the
masked-message twin of a message arm (the same recipe with every training env's message masked)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.dagger import TrainEnvSpec
from commnav.policies.learned import LearnedPolicy
from commnav.policies.settings import SettingError, TrainSettings, read_settings_file
from commnav_cli.main import app

WHOLE_MESSAGE = "x_h,x_t,x_l,x_d,x_p"


def tiny_train(policy_args: list[str], out, scenes_root) -> list[str]:
    """`commnav train` with POLICY_ARGS at toy size (one 16-step DAgger iteration of a 16-wide net)."""
    return [
        "train", *policy_args, "--out", str(out), "--bc-steps", "16", "--hidden", "16",
        "--scenes", str(scenes_root), "--num-envs", "2", "--workers", "1", "--bc-rollout", "8",
        "--bc-replay", "1", "--bc-epochs", "1",
    ]  # fmt: skip


def test_bad_teacher_or_mask_is_a_setting_error():
    with pytest.raises(SettingError, match="unknown --teacher 'teleport': choose one of oracle"):
        TrainSettings(teacher="teleport")
    with pytest.raises(SettingError, match="--message-mask: unknown message mask name"):
        TrainSettings(message_mask="x_h,x_q")
    assert TrainSettings(teacher="asker", message_mask=WHOLE_MESSAGE).teacher == "asker"


def test_train_refuses_a_message_teacher_for_a_policy_without_messages(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "--policy", "ddppo", "--teacher", "asker", "--out", str(out)])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "reads messages but ddppo trains without them" in lines[0]
    r = CliRunner().invoke(app, ["train", "--policy", "ddppo", "--message-mask", "x_h", "--out", str(out)])
    assert r.exit_code == 2 and "trains without them" in r.stderr
    assert not out.exists()  # refused before anything is written


def test_message_mask_reaches_the_training_env(built_scenes_root):
    spec = TrainEnvSpec(
        obs_mode="scan",
        comm_mode="structured",
        privileged=False,
        message_mask=WHOLE_MESSAGE,
        scenes_root=str(built_scenes_root),
    )
    assert spec.env_spec.mask == frozenset(WHOLE_MESSAGE.split(","))
    env = spec()
    try:
        assert env.unwrapped.env_spec.mask == frozenset(WHOLE_MESSAGE.split(","))
    finally:
        env.close()
    assert (
        TrainEnvSpec(obs_mode="scan", comm_mode="structured", privileged=False).env_spec.mask == frozenset()
    )


@pytest.mark.slow
def test_a_masked_twin_trains_from_the_asker_and_records_both(built_scenes_root, tmp_path):
    out = tmp_path / "twin"
    twin = ["--policy", "ddppo-int", "--teacher", "asker", "--message-mask", WHOLE_MESSAGE]
    args = tiny_train(twin, out, built_scenes_root)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    config = load_checkpoint(out / "policy.pt", kind="policy")["config"]
    assert (config["teacher"], config["message_mask"]) == ("asker", WHOLE_MESSAGE)
    settings = read_settings_file(out)
    assert (settings.teacher, settings.message_mask) == ("asker", WHOLE_MESSAGE)
    # a resume with another teacher would compute something else: refused, naming it
    r = CliRunner().invoke(app, [*args[:4], "explorer-comm", *args[5:], "--resume"])
    assert r.exit_code == 2 and "teacher" in r.output
    # eval defaults to the mask it was trained with; --mask '' evaluates it with the messages
    for given, want in ((None, sorted(WHOLE_MESSAGE.split(","))), ("", [])):
        res = tmp_path / f"eval-{want}"
        ev = ["eval", "--policy", str(out / "policy.pt"), "--episodes", "1", "--workers", "1", "--house"]
        ev += ["test_000", "--scenes", str(built_scenes_root), "--out", str(res)]
        ev += [] if given is None else ["--mask", given]
        r = CliRunner().invoke(app, ev)
        assert r.exit_code == 0, r.output
        assert json.loads((res / "results.json").read_text())["config"]["mask"] == want


@pytest.mark.slow
def test_a_student_without_messages_learns_from_the_content_blind_asker(built_scenes_root, tmp_path):
    """asker-masked zeroes every message before reading it: a ddppo student may learn from it; the
    training envs carry the channel for the teacher only, the checkpoint's env has no messages."""
    out = tmp_path / "ddppo"
    args = tiny_train(["--policy", "ddppo", "--teacher", "asker-masked"], out, built_scenes_root)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    config = load_checkpoint(out / "policy.pt", kind="policy")["config"]
    assert config["teacher"] == "asker-masked"
    assert config["env"]["comm_mode"] == "none"  # eval builds the student's own env
    assert "comm" not in config["obs_shapes"]


@pytest.mark.slow
def test_comm_trains_from_step_0_with_the_frozen_comm(built_scenes_root, tmp_path):
    """The paper's COMM (Train) of its Table IV: the COMM input from step 0 (not a fine-tune); the
    checkpoint embeds the frozen COMM the input came from, so eval rebuilds it."""
    out = tmp_path / "comm"
    args = tiny_train(["--policy", "comm", "--teacher", "asker"], out, built_scenes_root)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    policy = LearnedPolicy.from_checkpoint(out / "policy.pt")
    assert policy.name == "comm" and policy.feature is not None
