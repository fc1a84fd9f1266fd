"""Large scene builds (docs/SCENES.md "Building many houses"): seeds past the first 1000 houses of a
split, flat worker memory, and `commnav bench scenes` (scenes/bench.py)."""

from __future__ import annotations

import json
import sys

import mujoco
import pytest

from commnav.scenes import bench
from commnav.scenes.bench import BenchScenesError, BuildCheckout, bench_scenes
from commnav.scenes.builder import HOUSE_FILES, _hashed_meta_bytes, content_hash, json_bytes
from commnav.scenes.catalog import _generated_jobs, _run_job, build_scenes, house_seed
from commnav.scenes.config import SPLIT_SEED_BASE


def test_a_split_of_10000_houses_has_distinct_seeds_and_keeps_the_first_thousand():
    jobs = _generated_jobs("train", 10_000, 0)
    seeds = [j["seed"] for j in jobs]
    assert len(set(seeds)) == 10_000
    assert seeds[:1000] == [SPLIT_SEED_BASE["train"] + i for i in range(1000)]  # the old rule, unchanged
    assert jobs[1000]["name"] == "train_1000" and jobs[-1]["name"] == "train_9999"
    others = {house_seed(s, i, b) for s in SPLIT_SEED_BASE for b in range(4) for i in range(0, 3000, 7)}
    others -= {house_seed("train", i, 0) for i in range(3000)}
    assert not others & set(seeds), "a large train split shares seeds with another split or base seed"
    with pytest.raises(ValueError, match="--seed 100000 is too large for a split of more than 1000"):
        house_seed("train", 1000, 100_000)
    with pytest.raises(ValueError, match="at most 1,000,000 houses"):
        house_seed("train", 1_000_000)


def test_a_house_past_the_first_thousand_builds(tmp_path):
    seed = house_seed("train", 1000)
    job = {"kind": "generated", "name": "train_1000", "split": "train", "seed": seed}
    result = _run_job({**job, "out": str(tmp_path), "force": False})
    assert result["status"] == "built" and result["seed"] == seed
    again = _run_job({**job, "out": str(tmp_path), "force": False})
    assert again["status"] == "skipped" and again["content_hash"] == result["content_hash"]


def test_building_does_not_fill_mujocos_asset_cache(tmp_path):
    """Each house's check compile used to leave its mesh in MuJoCo's asset cache (500 MB cap): a worker
    grew by ~150 KB a house, so a 10,000-house build's memory was not flat."""
    cache = mujoco.mj_getCache()
    capacity = mujoco.mj_getCacheCapacity(cache)
    before = mujoco.mj_getCacheSize(cache)
    build_scenes(tmp_path, split="train", count=2, workers=1, progress=False)
    assert mujoco.mj_getCacheSize(cache) <= before
    assert mujoco.mj_getCacheCapacity(cache) == capacity  # the cache is back on for everything else


def test_bench_scenes_bad_input_is_a_one_line_error(tmp_path):
    with pytest.raises(BenchScenesError, match="--count and --repeats must be >= 1"):
        bench_scenes(count=0)
    with pytest.raises(BenchScenesError, match="unknown split 'holdout'"):
        bench_scenes(count=2, split="holdout")
    with pytest.raises(BenchScenesError, match="not a CommNav checkout"):
        BuildCheckout.baseline(tmp_path)
    (tmp_path / "commnav_cli").mkdir()
    with pytest.raises(BenchScenesError, match=r"no \.venv/bin/python: create one there"):
        BuildCheckout.baseline(tmp_path)
    with pytest.raises(BenchScenesError, match="already exists: name a new folder"):
        bench_scenes(count=2, keep=tmp_path)


def test_bench_scenes_times_builds_and_compares_checkouts(monkeypatch, tmp_path):
    this = BuildCheckout.this()
    # The baseline is this checkout again (a clean clone has no second one): the houses must agree.
    monkeypatch.setattr(
        BuildCheckout, "baseline", classmethod(lambda cls, p: cls("baseline", sys.executable, this.root))
    )
    lines: list[str] = []
    out = bench_scenes(count=8, workers=2, baseline=this.root, keep=tmp_path / "kept", print_fn=lines.append)
    assert out["identical"] is True and out["ratio"] > 0 and out["cpu_ratio"] > 0
    assert [r["label"] for r in out["runs"]] == ["baseline", "this"]
    for label in ("this", "baseline"):
        fig = out[label]
        assert fig["count"] == 8 and 0 < fig["build_s"] <= fig["wall_s"] and fig["cpu_s"] > 0
        assert fig["main_peak_rss"] > 0 and fig["worker_peak_rss"] > 0  # the 2 pool workers were seen
        assert fig["projected_s"] > fig["wall_s"]
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == ["baseline_0", "this_0"]
    assert (tmp_path / "kept" / "this_0" / "train_001" / "scene.xml").is_file()
    text = "\n".join(lines)
    assert "houses/s" in text and "projected 10,000 houses" in text and "byte-identical" in text


def test_a_failing_build_is_reported_with_its_output(monkeypatch, tmp_path):
    monkeypatch.setattr(
        bench, "_build_command", lambda *a: [sys.executable, "-c", "raise SystemExit('no houses')"]
    )
    with pytest.raises(BenchScenesError, match=r"this checkout .*failed \(exit 1\): no houses"):
        bench.run_build_once(BuildCheckout.this(), "train", 2, 1, tmp_path / "out")


def test_meta_json_encoded_once_is_what_json_bytes_and_content_hash_give(built_scenes_root):
    """build_house encodes meta.json once and hashes the files from memory: the bytes must be those of
    `json_bytes(meta)`, the hash the one `content_hash` computes from the folder (resuming needs it)."""
    folder = built_scenes_root / "train_000"
    data = (folder / "meta.json").read_bytes()
    meta = json.loads(data)
    assert data == json_bytes(meta) and content_hash(folder, meta) == meta["content_hash"]
    files = {f: (folder / f).read_bytes() for f in HOUSE_FILES}
    for source in (meta["source"], {"kind": "imported", "file": "plan.obj", "sha256": "0" * 64}):
        fresh = {**meta, "source": source, "content_hash": ""}
        out = _hashed_meta_bytes(files, fresh)
        assert out == json_bytes(fresh) and fresh["content_hash"] == content_hash(folder, fresh)
