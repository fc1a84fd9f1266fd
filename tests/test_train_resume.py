"""Bit-for-bit --resume (docs/DESIGN.md "Sync points") on the real CommNav env: a run stopped after its first
checkpoint and resumed ends with exactly the weights (and log) of the uninterrupted run."""

from __future__ import annotations

import pytest
import torch

from commnav.policies.checkpoint import CheckpointError, load_checkpoint
from commnav.policies.nets import NetConfig, build_actor_critic, env_requirements
from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.train_log import TrainLog, read_train_log
from commnav.tasks.vector import env_factory

NET = NetConfig(hidden=32, embed=32)
# 2 envs x 24 steps per update, 5 updates, a sync point every 2: the kill comes after update 3, so
# the resume repeats update 3 from the checkpoint at 2 and ends off the save grid (final save at 5).
UPDATES, SAVE_EVERY, STOP_AFTER = 5, 2, 3


class Stop(Exception):
    pass


def env_fns(scenes_root, n=2):
    kw = {**env_requirements("ddppo", NET), "scenes_root": str(scenes_root), "split": "train"}
    return [env_factory("CommNav-v0", **kw) for _ in range(n)]


def model_for(fns, seed):
    env = fns[0]()
    torch.manual_seed(seed)
    model = build_actor_critic("ddppo", env.observation_space, NET)
    env.close()
    return model


def args(**kw):
    base = dict(
        num_envs=2, rollout=24, vector_mode="sync", save_every=SAVE_EVERY, total_steps=2 * 24 * UPDATES
    )
    return PPOArgs(**{**base, **kw})


def comparable(rows):
    return [
        {k: v for k, v in r.items() if k not in ("time", "steps_per_s") and not k.startswith("time/")}
        for r in rows
    ]


def test_resume_after_a_kill_is_bit_for_bit(tmp_path, built_scenes_root):
    fns = env_fns(built_scenes_root)
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"

    log = TrainLog(full_dir, tensorboard=False)
    full = model_for(fns, seed=0)
    run_ppo(args(), full, fns, full_dir, log=log)
    log.close()

    def stop(update, model):
        if update == STOP_AFTER:
            raise Stop  # the process dies here: update 3 is done but not checkpointed

    log = TrainLog(cut_dir, tensorboard=False)
    with pytest.raises(Stop):
        run_ppo(args(), model_for(fns, seed=0), fns, cut_dir, log=log, after_update=stop)
    log.close()
    assert load_checkpoint(cut_dir / "last.pt")["train"]["update"] == 2
    assert [r["update"] for r in read_train_log(cut_dir)] == [1, 2, 3]

    # A fresh process would build a fresh model: other initial weights, all replaced by the checkpoint.
    log = TrainLog(cut_dir, tensorboard=False, resume=True)
    resumed = model_for(fns, seed=123)
    run_ppo(args(), resumed, fns, cut_dir, log=log, start_checkpoint=cut_dir / "last.pt")
    log.close()

    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert comparable(read_train_log(cut_dir)) == comparable(read_train_log(full_dir))
    ca, cb = (load_checkpoint(d / "last.pt") for d in (full_dir, cut_dir))
    assert ca["train"] == cb["train"] and ca["train"]["update"] == UPDATES
    assert all(torch.equal(ca["model"][k], cb["model"][k]) for k in ca["model"])


def test_resume_with_other_settings_is_one_clear_error(tmp_path):
    from tests.ppo_toy import toy_env_fns, toy_model

    toy = dict(num_envs=4, rollout=8, vector_mode="sync", save_every=2, total_steps=4 * 8 * 2)
    run_ppo(PPOArgs(**toy), toy_model(), toy_env_fns(4), tmp_path)
    with pytest.raises(CheckpointError, match=r"other settings \(--ppo lr 0.00025 -> 0.001\)"):
        run_ppo(
            PPOArgs(**toy, lr=1e-3),
            toy_model(),
            toy_env_fns(4),
            tmp_path,
            start_checkpoint=tmp_path / "last.pt",
        )
    # Longer runs are fine: total_steps may grow on resume.
    run_ppo(
        PPOArgs(**{**toy, "total_steps": 4 * 8 * 3}),
        toy_model(),
        toy_env_fns(4),
        tmp_path,
        start_checkpoint=tmp_path / "last.pt",
    )
    assert load_checkpoint(tmp_path / "last.pt")["train"]["update"] == 3


# --- one settings object per run: commnav train / finetune (policies/settings.py) ------------------------
def cli(*args):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def one_line_error(result, code=2) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == code and len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def tiny_run(scenes, out, *extra):
    """A DAgger run of 2 iterations (2 envs x 8 steps), a checkpoint at each."""
    common = ["--bc-steps", 32, "--num-envs", 2, "--workers", 1, "--bc-rollout", 8, "--save-every", 1]
    return cli("train", "--hidden", 32, *common, "--scenes", scenes, "--out", out, *extra)


def test_settings_file_reproduces_the_run_and_flags_never_silently_win(tmp_path, built_scenes_root):
    first = tiny_run(built_scenes_root, tmp_path / "a", "--set", "sight_range=4.0")
    assert first.exit_code == 0, first.output
    saved = (tmp_path / "a" / "settings.toml").read_text()
    assert "bc_steps = 32" in saved and "[task]\nsight_range = 4.0" in saved and "[dagger]" in saved
    again = cli("train", "--config", tmp_path / "a" / "settings.toml", "--out", tmp_path / "b")
    assert again.exit_code == 0, again.output
    wa, wb = (load_checkpoint(tmp_path / d / "policy.pt")["model"] for d in ("a", "b"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the same run, bit for bit
    assert (tmp_path / "b" / "settings.toml").read_text() == saved
    # A flag that repeats the file is fine; one that changes it is an error, and writes nothing.
    changed = cli(
        "train", "--config", tmp_path / "a" / "settings.toml", "--num-envs", 3, "--out", tmp_path / "c"
    )
    line = one_line_error(changed)
    assert "--num-envs 3 conflicts with num_envs = 2 in settings.toml" in line, line
    assert not (tmp_path / "c").exists()
    # The checkpoints record every setting, DAgger's too.
    ck = load_checkpoint(tmp_path / "a" / "dagger" / "last.pt")
    assert ck["config"]["settings"]["dagger.rollout"] == 8 and ck["config"]["settings"]["bc_steps"] == 32


def test_resume_with_other_settings_is_refused_by_name(tmp_path, built_scenes_root):
    assert tiny_run(built_scenes_root, tmp_path / "a").exit_code == 0
    # Was: a 59-line state_dict traceback (another policy), silently accepted (--num-envs on a finished run).
    other = tiny_run(built_scenes_root, tmp_path / "a", "--resume", "--policy", "ddppo-int")
    assert "--policy 'ddppo' -> 'ddppo-int'" in one_line_error(other)
    base = ["--bc-steps", 32, "--workers", 1, "--bc-rollout", 8, "--save-every", 1, "--hidden", 32]
    more_envs = cli(
        "train", *base, "--num-envs", 3, "--scenes", built_scenes_root, "--out", tmp_path / "a", "--resume"
    )
    assert "--num-envs 2 -> 3" in one_line_error(more_envs)
    # A flag may repeat the file, not change it (the file is the run's record) ...
    same = cli("train", "--config", tmp_path / "a" / "settings.toml", "--workers", 2, "--out", tmp_path / "a")
    assert "--workers 2 conflicts with workers = 1 in settings.toml" in one_line_error(same)
    # ... and what does not change the computation may differ on --resume: more workers.
    where = ["--scenes", built_scenes_root, "--out", tmp_path / "a", "--resume"]
    ok = cli("train", *base, "--num-envs", 2, "--workers", 2, *where)
    assert ok.exit_code == 0, ok.output
    assert "workers = 2" in (tmp_path / "a" / "settings.toml").read_text()  # the record follows the run
    # --resume alone continues the run as its settings.toml says; a flag may change what is resumable.
    alone = cli("train", "--out", tmp_path / "a", "--resume", "--workers", 1)
    assert alone.exit_code == 0, alone.output
    assert "--bc-rollout 8 -> 16" in one_line_error(
        cli("train", "--out", tmp_path / "a", "--resume", "--bc-rollout", 16)
    )


def test_a_rejected_option_leaves_no_run_folder(tmp_path, built_scenes_root):
    assert tiny_run(built_scenes_root, tmp_path / "a").exit_code == 0
    src = tmp_path / "a" / "policy.pt"
    ppo = [
        "--policy",
        "ddppo",
        "--bc-steps",
        0,
        "--ppo-steps",
        16,
        "--workers",
        1,
        "--scenes",
        built_scenes_root,
    ]
    # Was: --out/train_log.jsonl written before the refusal, then "already holds a run" for the fix.
    bad = cli("finetune", "--from", src, *ppo, "--num-envs", 1, "--out", tmp_path / "ft")
    assert "minibatches" in one_line_error(bad)
    assert not (tmp_path / "ft").exists()
    no_scenes = tiny_run(tmp_path / "no-such-scenes", tmp_path / "ft")  # the probe env is before any write
    assert "no-such-scenes" in one_line_error(no_scenes)
    assert not (tmp_path / "ft").exists()
    assert "finetune needs --from" in one_line_error(cli("finetune", "--out", tmp_path / "ft"))
    fixed = cli(
        "finetune", "--from", src, *ppo, "--num-envs", 2, "--ppo", "rollout=8", "--ppo", "minibatches=1",
        "--ppo", "vector_mode=sync", "--out", tmp_path / "ft",
    )  # fmt: skip
    assert fixed.exit_code == 0, fixed.output
    saved = (tmp_path / "ft" / "settings.toml").read_text()
    assert f'finetune_from = "{src}"' in saved and "[ppo]" in saved and "rollout = 8" in saved


def test_divergence_on_the_command_line_is_one_line(tmp_path, built_scenes_root):
    # Was a 365-line traceback (--ppo lr=1e30) and Adam's overflow traceback (--bc-lr 1e38).
    ppo = [
        "--bc-steps",
        0,
        "--ppo-steps",
        64,
        "--ppo",
        "lr=1e30",
        "--ppo",
        "rollout=8",
        "--ppo",
        "vector_mode=sync",
    ]
    res = cli("train", *ppo, "--ppo", "save_every=1", "--num-envs", 2, "--workers", 1, "--hidden", 32,
              "--scenes", built_scenes_root, "--out", tmp_path / "p")  # fmt: skip
    line = one_line_error(res, code=1)
    assert line.startswith("error: PPO ") and "lower --ppo lr" in line, line
    res = tiny_run(built_scenes_root, tmp_path / "d", "--bc-lr", 1e38)
    line = one_line_error(res, code=1)
    assert "DAgger optimizer step overflows float32" in line and "--bc-lr" in line, line
