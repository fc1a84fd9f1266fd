"""Which episode set an evaluation runs on: the shipped benchmark on the default houses, a set built
beside your own houses otherwise (tasks.episodes.resolve_episode_set), `--house`, and never a write into
the installed package."""

from __future__ import annotations

import json
import shutil

import pytest

from commnav.tasks import episodes as episodes_lib
from commnav.tasks.episodes import (
    EpisodeSetError,
    bench_houses,
    build_episode_set_file,
    load_episode_set,
    own_episode_set_path,
    resolve_episode_set,
    shipped_episode_set_path,
)


@pytest.fixture
def package_data(tmp_path, monkeypatch):
    """The shipped sets, copied to a folder standing in for the installed package's tasks/data/."""
    shipped = tmp_path / "package_data"
    shutil.copytree(episodes_lib.SHIPPED_DIR, shipped)
    monkeypatch.setattr(episodes_lib, "SHIPPED_DIR", shipped)
    return shipped


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _root_with(built_scenes_root, tmp_path, *names):
    root = tmp_path / "scenes"
    for name in names:
        shutil.copytree(built_scenes_root / name, root / name)
    return root


def test_episodes_build_writes_beside_the_houses_not_into_the_package(
    built_scenes_root, package_data, tmp_path
):
    before = _files(package_data)
    root = _root_with(built_scenes_root, tmp_path, "test_000", "train_000")
    path = build_episode_set_file(split="test", count=3, scenes_root=root)
    assert path == root / "episodes" / "episodes_test_h2_v1.json"
    assert _files(package_data) == before  # the shipped sets are read-only package data
    data = load_episode_set(path)
    assert data["scenes"].keys() == {"test_000"} and len(data["episodes"]) == 3


def test_house_limits_a_set(built_scenes_root, tmp_path):
    root = _root_with(built_scenes_root, tmp_path, "test_000", "train_000")
    one = build_episode_set_file(count=4, scenes_root=root, houses=["train_000"])
    assert one == root / "episodes" / "episodes_train_h2_v1_train_000.json"
    assert {e["scene"] for e in load_episode_set(one)["episodes"]} == {"train_000"}
    both = load_episode_set(
        build_episode_set_file(count=4, scenes_root=root, houses=["train_000", "test_000"])
    )
    assert both["split"] == "all" and {e["scene"] for e in both["episodes"]} == {"train_000", "test_000"}
    with pytest.raises(EpisodeSetError, match=r"no house 'kitchen' in .*houses there: test_000, train_000"):
        build_episode_set_file(scenes_root=root, houses=["kitchen"])


def test_default_houses_get_the_benchmark_set(built_scenes_root, package_data, tmp_path):
    data, path = resolve_episode_set(built_scenes_root, houses=["test_000"], count=1)
    assert path == shipped_episode_set_path("test", 2)
    assert data["scenes"].keys() == {"test_000"} and {e["scene"] for e in data["episodes"]} == {"test_000"}
    full = load_episode_set(path)
    assert data["episodes"] == [e for e in full["episodes"] if e["scene"] == "test_000"]
    with pytest.raises(EpisodeSetError, match=r"holds \d+ .*in houses test_000"):
        resolve_episode_set(built_scenes_root, houses=["test_000"], count=400)
    # Benchmark houses that changed are an error, never a quietly different set of episodes.
    root = _root_with(built_scenes_root, tmp_path, "test_000")
    meta = json.loads((root / "test_000" / "meta.json").read_text())
    meta["content_hash"] = "0" * 64
    (root / "test_000" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(EpisodeSetError, match="differ from the ones the episode set was built on"):
        resolve_episode_set(root, houses=["test_000"], count=1)
    assert not (root / "episodes").exists()


def test_own_set_is_built_once_reused_and_rebuilt_when_stale(built_scenes_root, tmp_path):
    root = _root_with(built_scenes_root, tmp_path, "train_000")
    said = []
    data, path = resolve_episode_set(root, "train", count=5, log=said.append)
    assert path == own_episode_set_path(root, "train", 2) and len(data["episodes"]) == 400
    assert len(said) == 1 and "built episode set" in said[0]
    stamp = path.stat().st_mtime_ns
    again, _ = resolve_episode_set(root, "train", count=400, log=said.append)
    assert again == data and path.stat().st_mtime_ns == stamp and len(said) == 1  # reused as it is
    longer, _ = resolve_episode_set(root, "train", count=401, log=said.append)
    assert "shorter than asked" in said[1]
    assert longer["episodes"][:400] == data["episodes"]  # prefix-stable: earlier results stay valid
    stale = dict(longer, scenes={"train_000": "f" * 64})
    path.write_text(json.dumps(stale))
    rebuilt, _ = resolve_episode_set(root, "train", count=5, log=said.append)
    assert "its houses changed" in said[-2] and rebuilt["scenes"] == data["scenes"]


def test_a_folder_of_imports_defaults_to_its_imported_houses(tmp_path):
    from commnav.scenes.catalog import build_scenes
    from tests.house_meshes import write_meshes

    meshes = write_meshes(tmp_path / "meshes")
    root = tmp_path / "my_houses"
    build_scenes(root, from_mesh=[meshes["patio"]], workers=1, progress=False)
    data, path = resolve_episode_set(root, count=3)
    assert path == root / "episodes" / "episodes_import_h2_v1.json"
    assert data["split"] == "import" and data["scenes"].keys() == {"import_my_patio"}
    assert bench_houses(root) == ["import_my_patio"]  # no train houses: bench env uses the imports
    assert bench_houses(root, episode_set=path) == ["import_my_patio"]


def test_bench_houses(built_scenes_root, tmp_path):
    assert bench_houses(built_scenes_root) is None  # the env's default: the train split
    assert bench_houses(built_scenes_root, houses=["test_000"]) == ["test_000"]
    with pytest.raises(EpisodeSetError, match="not found"):
        bench_houses(tmp_path / "nowhere")
