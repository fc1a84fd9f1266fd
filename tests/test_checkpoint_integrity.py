"""Checkpoint integrity (docs/DESIGN.md, "Checkpoint integrity"): every checkpoint records a sha256 of its
contents and every load verifies it and that the weights are finite, so a damaged file is a one-line
error naming it, in the Python loaders and in each command that reads one (eval, finetune --from,
finetune --comm, train --resume). Before: a one-bit flip changed a weight with no sign, and a NaN
written over a weight was caught by eval but became a 120-line traceback in finetune."""

from __future__ import annotations

import collections
import shutil
import struct
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from commnav.policies import load_policy
from commnav.policies.checkpoint import (
    DIGEST_KEY,
    SHIPPED_DIR,
    CheckpointError,
    CheckpointWarning,
    add_digest,
    content_digest,
    load_checkpoint,
    save_checkpoint,
)
from commnav.policies.comm_net import load_comm
from commnav.tasks.episodes import build_episode_set_file
from commnav_cli.main import app

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()

#: content_sha256 of each shipped checkpoint (recorded when digests were added: every tensor bit-identical
#: to the files before, and 4-episode evals of the policies gave identical episodes.csv). Replacing a
#: shipped checkpoint on purpose updates this table (ddppo-int.pt and ddppo-int-masked.pt: the asker's
#: PPO students, docs/results/comm_pays.md; the earlier ddppo-int.pt is
#: docs/results/training/checkpoints/ddppo-int-explorer-comm.pt, digest d3b01c76...).
SHIPPED_DIGESTS = {
    "comm-l.pt": "f59742812bee4716f465bf43550e3abfd979bd6a1b894638f6e961cb53b15ea5",
    "comm.pt": "64d8e8670a8a949b030aae3a310c8e7f2ea34a35a662fdb6eaf71df656ffb6c2",
    "comm_l_colloquial.pt": "beb8c1c1094851781e2cb15d45281b21cd8963db1665c90e1a91af93909c5e2e",
    "comm_l_precise.pt": "0fb5de63baed3d098097b5f3bf8c88a6df5ffb937f505bdfbf738277feddfc2c",
    "comm_st_mlp.pt": "db0f6405870184ecf938eee1c76c9b3e47318b88d71bcfae56d177d04f7a817d",
    "ddppo-int-masked.pt": "66dfb4c114b749dcb2231548a74cbb1d094468aa088efefe083ebcc8a15f25b3",
    "ddppo-int.pt": "6c1ae7359ddc2dd6c317b820cd9477b6b948d2984b7a4c3520e69cfb6b6ce545",
    "ddppo.pt": "d54ae77df89190e6863922ad6d28435ed4a7099024e7abee2a23a6b0e006d8ae",
    "sda.pt": "046ac624a7d874f4881412e087cc7711df4b46b82b2eb163a00d915a1da35b2a",
}
DAMAGES = ("flip", "nan")


@pytest.fixture(autouse=True)
def fresh_warning_memory(monkeypatch):
    """The no-digest warning is given once per file per process tree (an environment variable)."""
    monkeypatch.delenv("COMMNAV_WARNED_UNDIGESTED", raising=False)


# --- damaging a file as a disk or a copy would ---------------------------------------------------------
def _raw(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _tensors(obj, where=""):
    if isinstance(obj, torch.Tensor):
        yield where, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _tensors(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from _tensors(v, f"{where}[{i}]")


def damage(src: Path, dst: Path, how: str) -> str:
    """Copy `src` to `dst` and, in the largest tensor's bytes (inside the zip torch.save writes, stored
    uncompressed), flip one bit ("flip": a float32's lowest mantissa bit, a tiny finite change) or write a
    NaN over one float32 ("nan"). Returns the key path of the tensor that changed (checked: the file
    still unpickles, and exactly that tensor differs)."""
    shutil.copyfile(src, dst)
    with zipfile.ZipFile(dst) as z:
        entry = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(dst.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[entry.header_offset + 26 : entry.header_offset + 30])
    at = entry.header_offset + 30 + name_len + extra_len + (entry.file_size // 2 & ~3)
    if how == "flip":
        data[at] ^= 1
    else:
        data[at : at + 4] = struct.pack("<f", float("nan"))
    dst.write_bytes(bytes(data))
    before, after = dict(_tensors(_raw(src))), dict(_tensors(_raw(dst)))
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert len(changed) == 1, changed
    return changed[0]


def one_line_refusal(args: list[str], path: Path) -> str:
    result = runner.invoke(app, args)
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert len(lines) == 1 and lines[0].startswith(f"error: checkpoint {path} is damaged"), result.stderr
    return lines[0]


# --- the digest ------------------------------------------------------------------------------------------
def test_every_shipped_checkpoint_carries_its_digest():
    shipped = sorted(p.name for p in SHIPPED_DIR.glob("*.pt"))
    assert shipped == sorted(SHIPPED_DIGESTS)
    for name in shipped:
        raw = _raw(SHIPPED_DIR / name)
        assert raw[DIGEST_KEY] == SHIPPED_DIGESTS[name], name
        assert content_digest(raw) == SHIPPED_DIGESTS[name], name
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no "no digest" warning
            load_checkpoint(SHIPPED_DIR / name)


def test_digest_is_canonical_and_covers_every_entry():
    w = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    body = {"kind": "policy", "config": {"lr": 3e-4, "hidden": 128}, "model": {"a": w, "b": torch.ones(2)}}
    ref = content_digest(body)
    # the same contents in another order / container class: the same digest
    reordered = {"model": collections.OrderedDict([("b", torch.ones(2)), ("a", w.t().contiguous().t())]),
                 "config": {"hidden": 128, "lr": 3e-4}, "kind": "policy"}  # fmt: skip
    assert content_digest(reordered) == ref
    assert content_digest({**body, DIGEST_KEY: "anything"}) == ref  # the digest entry itself is left out
    one_ulp = w.clone()
    one_ulp.view(torch.int32)[0, 0] += 1
    changed = [
        {**body, "model": {"a": one_ulp, "b": torch.ones(2)}},  # one bit of one weight
        {**body, "model": {"a": w.double(), "b": torch.ones(2)}},  # dtype
        {**body, "model": {"a": w.reshape(3, 2), "b": torch.ones(2)}},  # shape
        {**body, "model": {"a2": w, "b": torch.ones(2)}},  # a name
        {**body, "model": {"a": torch.ones(2), "b": w}},  # tensors swapped between names
        {**body, "config": {"lr": 3.0000000000000003e-4, "hidden": 128}},  # a config float's last bit
        {**body, "config": {"lr": 3e-4, "hidden": 128.0}},  # int vs float
        {**body, "comm": {"model": {"a": w}}},  # an added (embedded) entry
    ]
    assert len({content_digest(b) for b in changed} | {ref}) == len(changed) + 1


def test_save_records_the_digest_and_load_verifies_it(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"kind": "comm", "model": {"w": torch.zeros(3)}})
    raw = _raw(path)
    assert raw[DIGEST_KEY] == content_digest(raw)
    raw["model"]["w"][1] = 1e-30  # a changed weight, written back without a new digest
    torch.save(raw, path)
    with pytest.raises(
        CheckpointError, match=rf"^checkpoint {path} is damaged: .*restore it from a good copy"
    ):
        load_checkpoint(path)
    with pytest.raises(TypeError, match="checkpoint entry /str:'train'/str:'when' is a set"):
        save_checkpoint(tmp_path / "d.pt", {"kind": "comm", "train": {"when": {1, 2}}})
    assert not (tmp_path / "d.pt").exists()


# --- damaged copies of shipped checkpoints -----------------------------------------------------------
@pytest.mark.parametrize("how", DAMAGES)
def test_python_loaders_refuse_a_damaged_copy(tmp_path, how):
    copy = tmp_path / f"ddppo-{how}.pt"
    assert damage(SHIPPED_DIR / "ddppo.pt", copy, how).startswith("model.")
    with pytest.raises(CheckpointError) as err:
        load_policy(str(copy))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"checkpoint {copy} is damaged: ") and "restore it" in msg
    for name in ("comm_st_mlp.pt", "comm_l_precise.pt"):
        comm_copy = tmp_path / f"{how}-{name}"
        damage(SHIPPED_DIR / name, comm_copy, how)
        with pytest.raises(CheckpointError, match=rf"^checkpoint {comm_copy} is damaged: [^\n]*$"):
            load_comm(comm_copy)


def test_a_damaged_shipped_file_names_its_restore(tmp_path, monkeypatch):
    """The fix for a shipped checkpoint is reinstalling it (the installed folder stood in by a copy: other
    tests read the real one meanwhile)."""
    import commnav.policies.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED_DIR", tmp_path.resolve())
    damage(SHIPPED_DIR / "ddppo.pt", tmp_path / "ddppo.pt", "flip")
    with pytest.raises(
        CheckpointError, match=r"reinstall commnav .*`git checkout policies/checkpoints/ddppo.pt`"
    ):
        load_checkpoint(tmp_path / "ddppo.pt")


@pytest.fixture(scope="module")
def episode_set(built_scenes_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("episodes") / "test_h2.json"
    build_episode_set_file(split="test", count=2, scenes_root=built_scenes_root, out=path)
    return path


@pytest.mark.parametrize("how", DAMAGES)
def test_eval_and_view_refuse_a_damaged_policy(built_scenes_root, episode_set, tmp_path, how):
    copy = tmp_path / "ddppo.pt"
    damage(SHIPPED_DIR / "ddppo.pt", copy, how)
    out = tmp_path / "r"
    scenes = ["--scenes", str(built_scenes_root), "--episode-set", str(episode_set)]
    one_line_refusal(
        ["eval", "--policy", str(copy), "--episodes", "1", "--workers", "1", *scenes, "--out", str(out)], copy
    )
    assert not out.exists()
    recording = tmp_path / "e.rrd"
    one_line_refusal(["view", "episode", "--policy", str(copy), *scenes, "--out", str(recording)], copy)
    assert not recording.exists()


#: The smallest fine-tune: 16 DAgger steps on 2 envs in this process's worker.
TINY_TRAIN = ["--num-envs", "2", "--workers", "1", "--bc-steps", "16", "--bc-rollout", "8",
              "--bc-replay", "1", "--bc-epochs", "1", "--save-every", "2"]  # fmt: skip


@pytest.mark.parametrize("how", DAMAGES)
def test_finetune_refuses_a_damaged_source_or_comm(built_scenes_root, tmp_path, how):
    copy = tmp_path / "ddppo.pt"
    damage(SHIPPED_DIR / "ddppo.pt", copy, how)
    common = ["--scenes", str(built_scenes_root), *TINY_TRAIN]
    one_line_refusal(["finetune", "--from", str(copy), "--policy", "ddppo-int", "--out", str(tmp_path / "a"),
                      *common], copy)  # fmt: skip
    comm_copy = tmp_path / "comm.pt"
    damage(SHIPPED_DIR / "comm_st_mlp.pt", comm_copy, how)
    one_line_refusal(["finetune", "--from", "policies/checkpoints/ddppo.pt", "--policy", "comm", "--comm",
                      str(comm_copy), "--out", str(tmp_path / "b"), *common], comm_copy)  # fmt: skip


def test_train_resume_refuses_a_damaged_last_checkpoint(built_scenes_root, tmp_path):
    out = tmp_path / "run"
    args = ["train", "--policy", "ddppo", "--hidden", "16", "--out", str(out),
            "--scenes", str(built_scenes_root), *TINY_TRAIN]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    last, policy = out / "dagger" / "last.pt", out / "policy.pt"
    good, exported = last.read_bytes(), policy.read_bytes()
    for how in DAMAGES:
        damage(last, tmp_path / "damaged.pt", how)
        shutil.copyfile(tmp_path / "damaged.pt", last)
        one_line_refusal([*args, "--resume"], last)
        assert policy.read_bytes() == exported  # nothing already written is lost
    last.write_bytes(good)
    r = runner.invoke(app, [*args, "--resume"])
    assert r.exit_code == 0, r.output


# --- non-finite weights ----------------------------------------------------------------------------
def test_non_finite_weights_are_refused_with_the_tensor_named(tmp_path):
    w = torch.ones(4)
    w[2] = float("nan")
    body = {"kind": "policy", "config": {}, "model": {"ok": torch.ones(2), "core.weight": w}}
    saved = save_checkpoint(tmp_path / "diverged.pt", body)  # a valid digest over NaN weights
    with pytest.raises(CheckpointError, match=r"^checkpoint .*diverged.pt holds non-finite weights "
                                              r"\(model.core.weight: 1 NaN/inf values"):  # fmt: skip
        load_checkpoint(saved)
    inf_comm = {
        **body,
        "model": {"ok": torch.ones(2)},
        "comm": {"model": {"w": torch.tensor([float("inf")])}},
    }
    with pytest.raises(CheckpointError, match=r"\(comm.model.w: 1 NaN/inf"):
        load_checkpoint(save_checkpoint(tmp_path / "inf.pt", inf_comm))
    # training data may hold +-inf (observation spaces are unbounded): only weights must be finite
    replay = {
        **body,
        "model": {"ok": torch.ones(2)},
        "train": {"replay": [{"obs": torch.tensor([float("inf")])}]},
    }
    assert load_checkpoint(save_checkpoint(tmp_path / "replay.pt", replay))["train"]["replay"]


# --- checkpoints written before digests ---------------------------------------------------------------
def _undigested(tmp_path: Path, name: str = "old.pt") -> Path:
    """A shipped checkpoint as it was before digests: the same contents, no digest entry."""
    raw = _raw(SHIPPED_DIR / "ddppo.pt")
    del raw[DIGEST_KEY]
    torch.save(raw, tmp_path / name)
    return tmp_path / name


def test_a_checkpoint_without_digest_loads_with_one_warning_and_gets_one(tmp_path):
    old = _undigested(tmp_path)
    with pytest.warns(CheckpointWarning) as caught:
        policy = load_policy(str(old))  # reads the file twice: one warning
    assert policy.name == "ddppo" and len(caught) == 1
    msg = str(caught[0].message)
    assert "\n" not in msg and f"checkpoint {old} has no digest" in msg
    assert f"python -m commnav.policies.checkpoint {old}" in msg
    before = _raw(old)
    r = subprocess.run(
        [sys.executable, "-m", "commnav.policies.checkpoint", str(old)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0 and r.stdout.strip() == f"{old}: digest recorded", r.stderr
    after = _raw(old)
    assert after.pop(DIGEST_KEY) == content_digest(before) == SHIPPED_DIGESTS["ddppo.pt"]
    assert before.keys() == after.keys() and before["config"] == after["config"]
    assert all(torch.equal(v, after["model"][k]) for k, v in before["model"].items())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_policy(str(old))
    assert add_digest(old) is False  # already there: verified, unchanged


def test_add_digest_refuses_non_finite_weights(tmp_path):
    old = _undigested(tmp_path)
    raw = _raw(old)
    raw["model"][next(iter(raw["model"]))].view(-1)[0] = float("nan")
    torch.save(raw, old)
    with pytest.raises(CheckpointError, match="holds non-finite weights"):
        add_digest(old)
    assert DIGEST_KEY not in _raw(old)


def test_cli_shows_the_no_digest_warning_once_in_one_line(built_scenes_root, episode_set, tmp_path):
    """Two eval workers load the checkpoint after the main process: still one warning, in one line."""
    old = _undigested(tmp_path)
    r = runner.invoke(
        app,
        ["eval", "--policy", str(old), "--episodes", "2", "--workers", "2",
         "--scenes", str(built_scenes_root), "--episode-set", str(episode_set), "--out", str(tmp_path / "r")],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    warned = [line for line in r.stderr.splitlines() if "digest" in line]
    assert warned == [
        f"warning: checkpoint {old} has no digest (written before CommNav recorded them), so damage to it "
        f"cannot be detected: record one with `python -m commnav.policies.checkpoint {old}`"
    ], r.stderr
