"""`commnav collect` and the communication dataset (docs/COMM.md): both modes end to end, resume after a kill,
corrupt / truncated / missing shards, instances replayed against the simulator, the split by house."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from commnav.eval.collect import CollectError, CollectOptions, collect, split_houses, write_language
from commnav.tasks import comm_data as cd

#: A short horizon keeps a tiny collection to a fraction of a second per chunk.
SHORT = {"max_episode_steps": 240, "episode_success_steps": 100}
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def three_houses(tmp_path_factory) -> Path:
    """Three train houses (the split by house needs more than one)."""
    from commnav.scenes.catalog import build_scenes

    root = tmp_path_factory.mktemp("scenes3")
    build_scenes(root, split="train", count=3, seed=0, workers=1, progress=False)
    return root


def _opts(out, scenes, **kw) -> CollectOptions:
    base = dict(
        out=out, instances=360, chunk_size=90, val_houses=1, scenes_root=scenes, task=SHORT, progress=False
    )
    return CollectOptions(**{**base, **kw})


@pytest.fixture(scope="module")
def sampled(three_houses, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("comm") / "sampled"
    collect(_opts(out, three_houses))
    return out


def test_sampled_dataset_layout_and_split_by_house(sampled):
    ds = cd.CommDataset(sampled)
    m = ds.manifest
    assert m["format"] == cd.FORMAT and m["splits"] == {"train": 240, "val": 120}
    assert m["config"]["task"]["path_length"] == 100 and m["config"]["every"] == 5
    houses = {h["name"]: h["split"] for h in m["houses"]}
    assert houses == {"train_000": "train", "train_001": "train", "train_002": "val"}
    assert sorted(s["name"] for s in m["shards"]) == [
        "train/w00_c0000",
        "train/w00_c0001",
        "train/w00_c0002",
        "val/w00_c0000",
        "val/w00_c0001",
    ]
    for split in cd.DATA_SPLITS:
        d = ds.load(split)
        n = ds.count(split)
        for k, (dt, _) in cd.FIELDS.items():
            assert d[k].dtype == dt and len(d[k]) == n, k
        assert d["x_p"].shape == (n, 100, 3)
        # never the same house in train and validation
        names = {m["houses"][i]["name"] for i in np.unique(d["house"])}
        assert {houses[h] for h in names} == {split}
        # every (speaker, target) pair of 2 humans, each a valid answer: x_h in {0, 1}, x_l zero when unseen
        assert set(np.unique(d["x_h"]).tolist()) <= {0.0, 1.0}
        unseen = d["x_h"] == 0
        assert not d["x_l"][unseen].any() and not d["x_d"][unseen].any()
        assert (d["speaker"] != d["target_id"]).all()
        assert (d["step"] % 5 == 0).all() and (d["step"] > 0).all()
        # the newest path point is the speaker itself (origin of its frame)
        assert np.abs(d["x_p"][:, -1]).max() < 1e-5
    assert ds.load("train", fields=["x_h"], max_instances=10)["x_h"].shape == (10,)


def test_split_by_house_rules():
    names = [f"train_{i:03d}" for i in range(32)]
    s = split_houses(names, "train", 0.125)
    assert len(s["val"]) == 4 and not set(s["train"]) & set(s["val"])
    assert split_houses(names, "train", 3)["val"] == names[-3:]
    assert split_houses(names, "train", 0)["val"] == []
    assert split_houses(names, "val", 0.125) == {"train": [], "val": sorted(names)}
    with pytest.raises(CollectError, match="no training house"):
        split_houses(names[:2], "train", 2)


def test_options_refused(three_houses, tmp_path):
    with pytest.raises(CollectError, match="test houses are never used"):
        collect(_opts(tmp_path / "a", three_houses, split="test"))
    with pytest.raises(CollectError, match="unknown --policy"):
        collect(_opts(tmp_path / "b", three_houses, mode="encounters", policy="runs/ckpt.pt"))
    with pytest.raises(CollectError, match="unknown --mode"):
        collect(_opts(tmp_path / "c", three_houses, mode="dreamed"))


def test_sampled_instances_replay_in_the_env(sampled, three_houses):
    """Sampled (crowd-only) instances == message_instance of the real env at that step (robot parked)."""
    ds = cd.CommDataset(sampled)
    d = ds.load("train", fields=["x_h", "x_t"])
    seen = np.flatnonzero((d["x_h"] == 1) & (d["x_t"] > 0))
    now = np.flatnonzero((d["x_h"] == 1) & (d["x_t"] == 0))
    never = np.flatnonzero(d["x_h"] == 0)
    picks = [int(a[len(a) // 2]) for a in (seen, now, never) if len(a)] + [len(d["x_h"]) - 1]
    assert len(picks) >= 3
    for i in picks:
        res = cd.replay_instance(ds, "train", i, scenes_root=three_houses)
        assert res["match"], (i, {k: v for k, v in res["diff"].items() if v})
    # and a changed instance does not match
    stored = ds.instance("train", picks[0])
    from commnav.eval.collect import replay_in_env

    sim = replay_in_env(ds.manifest, stored, three_houses)
    stored["target"] = stored["target"] + np.float32(0.01)
    assert cd.compare_instances(stored, sim)["target"] > 0


def test_line_of_sight_kernel_is_mj_ray(built_scenes_root):
    """The compiled sight test == tasks.sensors.line_of_sight in the compiled scene, segment by segment."""
    from commnav.scenes import config as scene_cfg
    from commnav.tasks.comm_sampled import line_of_sight_kernel, structure_geometry
    from commnav.tasks.env import CommNavEnv
    from commnav.tasks.sensors import line_of_sight

    env = CommNavEnv(scenes_root=built_scenes_root, scene_names=["train_000"], obs_mode="state")
    env.reset(seed=0)
    world = env.unwrapped.world
    geo = structure_geometry(world.scene)
    rng = np.random.default_rng(0)
    pts = world.scene.navgrid.sample_free(rng, 1200)
    eye = scene_cfg.HUMAN_EYE_HEIGHT
    answers = []
    for a, b in zip(pts[::2], pts[1::2], strict=True):
        ref = line_of_sight(world.model, world.data, np.array([*a, eye]), np.array([*b, eye]))
        assert line_of_sight_kernel(*geo, float(a[0]), float(a[1]), float(b[0]), float(b[1]), eye) == ref
        answers.append(ref)
    assert 0.1 < np.mean(answers) < 0.9  # both answers were exercised
    env.close()


def test_env_info_carries_the_received_instance(built_scenes_root):
    """info["comm_instance"] is the message the robot received (its comm observation) + the true target."""
    from commnav.tasks.comm import message_layout, to_world
    from commnav.tasks.env import CommNavEnv

    env = CommNavEnv(
        scenes_root=built_scenes_root,
        scene_names=["train_000"],
        obs_mode="state",
        num_humans=3,
        privileged="comm_instance",  # the target's true position: privileged, only when asked for
    )
    layout = message_layout(env.unwrapped.cfg)
    got = 0
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(400):
            obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
            if "comm_instance" in info:
                inst, world = info["comm_instance"], env.unwrapped.world
                assert info["message_received"]
                v = obs["comm"]
                for k in ("x_h", "x_t", "x_l", "x_d", "x_p"):
                    np.testing.assert_array_equal(np.ravel(inst[k]), v[layout[k]], err_msg=k)
                true = to_world(
                    inst["target"].astype(np.float64), inst["speaker_pose"][:2], inst["speaker_pose"][2]
                )
                np.testing.assert_allclose(true[:2], world.target_xy, atol=1e-5)
                assert int(inst["target_id"]) == world.episode.target_index
                got += 1
            else:
                assert not info["message_received"]
            if term or trunc:
                break
        if got >= 2:
            break
    assert got >= 1
    env.close()


def test_encounters_mode_end_to_end_and_replay(three_houses, tmp_path):
    out = tmp_path / "enc"
    opts = _opts(
        out,
        three_houses,
        mode="encounters",
        policy="explorer",
        instances=4,
        chunk_size=2,
        val_houses=0,
        task={**SHORT, "num_humans": 3},
    )
    res = collect(opts)
    assert res["splits"] == {"train": 4, "val": 0}
    ds = cd.CommDataset(out)
    d = ds.load("train")
    assert (d["speaker"] != d["target_id"]).all()
    with pytest.raises(cd.CommDataError, match="eval.collect.replay_instance"):
        cd.replay_instance(ds, "train", 3, scenes_root=three_houses)
    from commnav.eval.collect import replay_instance

    res = replay_instance(ds, "train", 3, scenes_root=three_houses)
    assert res["match"], {k: v for k, v in res["diff"].items() if v}


def _files(root: Path) -> dict[str, np.ndarray]:
    ds = cd.CommDataset(root)
    return {f"{s}/{k}": v for s in cd.DATA_SPLITS for k, v in ds.load(s).items()}


def test_resume_after_kill_equals_uninterrupted(three_houses, tmp_path):
    """A CLI run killed mid-way (SIGKILL to its process group), then --resume: the same instances as one
    uninterrupted run, none lost or doubled; and with 2 workers too."""
    args = [
        "--instances", "1800", "--chunk-size", "60", "--val-houses", "1", "--scenes", str(three_houses),
        "--set", "max_episode_steps=240", "--set", "episode_success_steps=100", "--no-progress",
    ]  # fmt: skip
    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "commnav_cli", "collect", "--out", str(killed), *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE)
    manifest = killed / cd.MANIFEST
    listed = 0
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        try:
            listed = len(json.loads(manifest.read_text())["shards"])
        except (OSError, ValueError):
            listed = 0
        if listed >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= listed < 30, f"the run was not killed mid-way ({listed} shards listed)"
    with pytest.raises(CollectError, match="--resume"):
        collect(_opts(killed, three_houses, instances=1800, chunk_size=60, resume=False))
    with pytest.raises(CollectError, match="other options"):
        collect(_opts(killed, three_houses, instances=1800, chunk_size=60, every=3, resume=True))
    ok = subprocess.run([*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    whole = tmp_path / "whole"
    collect(_opts(whole, three_houses, instances=1800, chunk_size=60, workers=2))
    a, b = _files(killed), _files(whole)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert cd.CommDataset(killed).manifest["splits"] == {"train": 1200, "val": 600}
    # no leftovers of the interrupted writes
    assert not list((killed / cd.SHARDS).glob("*/.tmp-*"))


@pytest.fixture()
def damaged(sampled, tmp_path) -> Path:
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(sampled, out)
    return out


def test_corrupt_shard_is_named(damaged):
    path = damaged / cd.SHARDS / "train/w00_c0001/x_p.npy"
    raw = bytearray(path.read_bytes())
    raw[-7] ^= 0xFF
    path.write_bytes(bytes(raw))
    ds = cd.CommDataset(damaged)
    with pytest.raises(
        cd.CommDataError, match=r"shard train/w00_c0001: x_p.npy does not match its manifest"
    ) as e:
        ds.load("train")
    assert "--resume" in str(e.value) and "\n" not in str(e.value)
    ds.load("val")  # the other split is fine
    ds.load("train", verify=False)  # same size: only the checksum can tell


def test_truncated_and_missing_shards_are_named(damaged):
    path = damaged / cd.SHARDS / "train/w00_c0002/target.npy"
    path.write_bytes(path.read_bytes()[:-12])
    ds = cd.CommDataset(damaged)
    for verify in (True, False):
        with pytest.raises(cd.CommDataError, match=r"shard train/w00_c0002: target.npy is truncated"):
            ds.load("train", verify=verify)
    import shutil

    shutil.rmtree(damaged / cd.SHARDS / "val/w00_c0000")
    with pytest.raises(cd.CommDataError, match=r"shard val/w00_c0000 is missing x_h.npy"):
        ds.load("val")
    (damaged / cd.MANIFEST).unlink()
    with pytest.raises(cd.CommDataError, match="commnav collect"):
        cd.CommDataset(damaged)


def test_resume_redoes_a_damaged_shard_after_deletion(damaged, three_houses, sampled):
    import shutil

    shutil.rmtree(damaged / cd.SHARDS / "train/w00_c0001")
    m = json.loads((damaged / cd.MANIFEST).read_text())
    m["shards"] = [s for s in m["shards"] if s["name"] != "train/w00_c0001"]
    cd.write_manifest(damaged, m)
    collect(_opts(damaged, three_houses, resume=True))
    a, b = _files(damaged), _files(sampled)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_cli_errors_are_one_line(three_houses, tmp_path):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    base = ["collect", "--scenes", str(three_houses), "--no-progress", "--out", str(tmp_path / "x")]
    for extra, needle in (
        (["--split", "test"], "test houses are never used"),
        (["--mode", "encounters", "--policy", "ckpt.pt"], "unknown --policy"),
        (["--verbalise", "shouty"], "unknown --verbalise"),
        (["--every", "0"], "--every must be >= 1"),
    ):
        r = CliRunner().invoke(app, [*base, *extra])
        assert r.exit_code == 2 and needle in r.output and r.output.count("\n") == 1, r.output


def test_language_subset_rows(sampled, tmp_path):
    import shutil

    out = tmp_path / "lang"
    shutil.copytree(sampled, out)
    paths = write_language(out, "precise", seed=3, n=20)
    assert [p.name for p in paths] == ["precise.jsonl", "precise.val.jsonl"]
    rows = [json.loads(line) for line in paths[0].read_text().splitlines()]
    assert len(rows) == 20
    d = cd.CommDataset(out).load("train")
    for row in rows:
        assert set(row) == {"index", "split", "house", "verbaliser", "seed", "utterance", "x_h", "target"}
        i = row["index"]
        assert row["split"] == "train" and row["verbaliser"] == "precise" and row["seed"] == 3
        assert row["x_h"] == int(d["x_h"][i]) and row["utterance"]
        assert row["house"] == cd.CommDataset(out).houses[int(d["house"][i])]["name"]
        np.testing.assert_allclose(row["target"], d["target"][i])


def test_process_vector_env_passes_the_instance(built_scenes_root):
    """The received message's instance comes back through ProcessVectorEnv as infos["comm_instance"][i]
    when asked for (the env's privileged grant, and info_keys)."""
    from commnav.tasks.vector import make_vector_env

    venv = make_vector_env(
        1,
        mode="processes",
        workers=1,
        info_keys=("message_received", "comm_instance"),
        scenes_root=str(built_scenes_root),
        scene_names=["train_000"],
        obs_mode="state",
        privileged="comm_instance",
        num_humans=4,
        query_range=4.0,
        reencounter_range=5.0,
    )  # fmt: skip  (a wide query range: messages in a few random steps)
    try:
        venv.reset(seed=0)
        rng = np.random.default_rng(0)
        got = None
        for _ in range(600):
            _, _, _, _, infos = venv.step(rng.uniform(-1, 1, (1, 2)))
            if infos["message_received"][0]:
                got = infos["comm_instance"][0]
                break
        assert got is not None
        assert set(cd.FIELDS) - {"episode"} <= set(got) and got["x_p"].shape == (100, 3)
    finally:
        venv.close()


def test_small_collection_uses_every_house(three_houses, tmp_path):
    """Without --chunk-size, a collection smaller than a default chunk per house still visits every house
    (a chunk runs in one house: before, 240 train instances all came from train_000)."""
    out = tmp_path / "small"
    res = collect(
        CollectOptions(
            out=out, instances=360, val_houses=1, scenes_root=three_houses, task=SHORT, progress=False
        )
    )
    ds = cd.CommDataset(out)
    names = ds.house_names()
    houses = {names[i] for i in np.unique(ds.load("train", fields=["house"])["house"])}
    assert houses == {"train_000", "train_001"}
    assert res["config"]["chunk_size"] == 120


def _reference_episode(sim, seed: int, every: int, n_out: int) -> dict:
    """The crowd-only episode the way collect ran it before the block kernel: the comm rules and the
    emission called once per step (the first version, kept here as the reference)."""
    from commnav.tasks.comm_sampled import NO_ROBOT, _comm_update, _emit, sampled_episode

    cfg = sim.cfg
    arrays = cd.empty_arrays(n_out, cfg.path_length)
    ep = sampled_episode(sim.scene, sim.geodesic, cfg, seed)
    starts = np.array(ep.human_starts, dtype=np.float64)
    sim.crowd.reset(
        starts[:, :2], starts[:, 2], np.random.default_rng(ep.human_seed), np.ones(len(starts), bool)
    )
    n = cfg.num_humans
    path = np.zeros((n, cfg.path_length, 3))
    path[:, :, :2] = starts[:, None, :2]
    seen, x_t = np.zeros((n, n), np.uint8), np.zeros((n, n), np.int64)
    loc, dirs = np.zeros((n, n, 3)), np.zeros((n, n, 3))
    head, at = cfg.path_length - 1, 0
    keys = ("x_h", "x_t", "x_l", "x_d", "x_p", "target", "step", "speaker", "target_id")
    out = tuple(arrays[k] for k in (*keys, "speaker_pose", "target_pose"))
    quota = np.array([n_out, n_out], dtype=np.int64)
    for t in range(1, cfg.max_episode_steps + 1):
        if at >= n_out:
            break
        sim.crowd.step(NO_ROBOT, (0.0, 0.0))
        F = sim.crowd.state_rows
        head = _comm_update(
            F, path, head, seen, x_t, loc, dirs, sim.range2, sim.cos_fov, sim.edge_eps, sim.geo, sim.eye
        )
        if t % every == 0:
            at = _emit(F, path, head, seen, x_t, loc, dirs, t, out, at, n_out, quota)
    return {k: v[:at] for k, v in arrays.items()}


def test_block_kernel_equals_the_per_step_reference(three_houses):
    """CrowdOnly.run (crowd recorded, comm rules over blocks of steps, early stop when the chunk is full)
    gives bit for bit the per-step loop's instances, whole episodes and one cut off mid-way."""
    from commnav.scenes.catalog import load_scene
    from commnav.tasks.comm_sampled import CrowdOnly
    from commnav.tasks.config import TaskConfig

    cfg = TaskConfig.from_overrides(**SHORT)
    sim = CrowdOnly(load_scene(three_houses / "train_001"), cfg)
    per_episode = cfg.max_episode_steps // 3 * 2  # every 3 steps, 2 pairs
    for seed, limit in ((11, per_episode), (12, 77)):
        ref = _reference_episode(sim, seed, 3, limit)
        arrays = cd.empty_arrays(limit + 5, cfg.path_length)
        at = sim.run(seed, 3, arrays, 5, limit + 5, 2)
        assert at - 5 == len(ref["x_h"]) == limit
        for k, v in ref.items():
            if k not in ("house", "episode"):
                np.testing.assert_array_equal(arrays[k][5:at], v, err_msg=k)
        assert (arrays["house"][5:at] == 2).all() and (arrays["episode"][5:at] == seed).all()
        assert not arrays["x_h"][:5].any() and not arrays["step"][:5].any()  # rows before `at` untouched


def test_xh0_share_is_exact_per_chunk_and_replays(three_houses, tmp_path):
    """--xh0-share: every chunk holds exactly round(share * count) x_h = 0 instances; they are still the
    simulator's (replayed); the manifest counts them per split; bad values are refused."""
    out = tmp_path / "balanced"
    res = collect(_opts(out, three_houses, xh0_share=0.5))
    ds = cd.CommDataset(out)
    assert ds.manifest["config"]["xh0_share"] == 0.5
    for shard, arrays in ds.iter_shards("train"):
        assert int((arrays["x_h"] == 0).sum()) == round(0.5 * shard["count"]) == shard["xh0"], shard["name"]
    d = {s: ds.load(s, fields=["x_h"])["x_h"] for s in cd.DATA_SPLITS}
    assert res["xh0"] == ds.manifest["xh0"] == {s: int((d[s] == 0).sum()) for s in cd.DATA_SPLITS}
    assert ds.manifest["xh0"]["train"] == 120
    for i in (int(np.flatnonzero(d["train"] == 0)[-1]), int(np.flatnonzero(d["train"] == 1)[-1])):
        r = cd.replay_instance(ds, "train", i, scenes_root=three_houses)
        assert r["match"], (i, {k: v for k, v in r["diff"].items() if v})
    with pytest.raises(CollectError, match="sampled mode only"):
        collect(_opts(tmp_path / "e", three_houses, mode="encounters", xh0_share=0.5))
    with pytest.raises(CollectError, match=r"--xh0-share must be a fraction in \[0, 1\]"):
        collect(_opts(tmp_path / "f", three_houses, xh0_share=1.5))


def test_natural_collection_counts_xh0_in_the_manifest(sampled):
    ds = cd.CommDataset(sampled)
    for s in cd.DATA_SPLITS:
        assert ds.manifest["xh0"][s] == int((ds.load(s, fields=["x_h"])["x_h"] == 0).sum())
    assert "xh0_share" not in ds.manifest["config"]  # unset: the config of datasets made before the option


def test_cli_verbalise_phrases_only_its_own_count(sampled, three_houses, tmp_path):
    """`collect --verbalise` phrases --verbalise-instances train rows (default 7000) and a validation share
    in proportion to the houses, never every instance of a big dataset (it did: 2.4 M LLM calls)."""
    import shutil

    from typer.testing import CliRunner

    from commnav_cli.main import app

    out = tmp_path / "lang"
    shutil.copytree(sampled, out)
    cfg = cd.CommDataset(out).manifest["config"]
    base = ["collect", "--out", str(out), "--resume", "--no-progress", "--instances", str(cfg["instances"])]
    base += ["--chunk-size", str(cfg["chunk_size"]), "--val-houses", "1", "--scenes", str(three_houses)]
    base += [f"--set={k}={v}" for k, v in SHORT.items()]
    r = CliRunner().invoke(app, [*base, "--verbalise", "precise", "--verbalise-instances", "30"])
    assert r.exit_code == 0, r.output
    lang = out / "language"
    rows = {p.name: len(p.read_text().splitlines()) for p in lang.glob("*.jsonl")}
    assert rows == {"precise.jsonl": 30, "precise.val.jsonl": 15}  # 240 train : 120 val instances
    r = CliRunner().invoke(
        app, [*base, "--verbalise", "colloquial", "--verbalise-instances", "8", "--verbalise-val", "3"]
    )
    assert r.exit_code == 0, r.output
    assert len((lang / "colloquial.jsonl").read_text().splitlines()) == 8
    assert len((lang / "colloquial.val.jsonl").read_text().splitlines()) == 3
