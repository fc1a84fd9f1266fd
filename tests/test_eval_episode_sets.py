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
    HouseCannotHostError,
    bench_houses,
    build_episode_set_file,
    load_episode_set,
    own_episode_set_path,
    resolve_episode_set,
    shipped_episode_set_path,
    skipped_houses,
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


# --- a folder with a house that cannot host an episode ------------------------------------------------
CLOSET = "import_closet"  # 4.6 x 3.4 m: 9 m^2 navigable, but no two points 5 m apart


def _closet_mesh(width: float = 4.6, depth: float = 3.4, wall: float = 0.2):
    """A one-room house with a 0.9 m front door: big enough to build, too small for an episode."""
    import trimesh

    from tests.house_meshes import _box

    floor = trimesh.creation.box(extents=(width, depth, 0.05))
    floor.apply_translation((width / 2, depth / 2, -0.025))
    walls = [
        _box(0, 0, 1.5, wall),
        _box(2.4, 0, width, wall),  # front door x 1.5-2.4 m
        _box(0, depth - wall, width, depth),
        _box(0, 0, wall, depth),
        _box(width - wall, 0, width, depth),
    ]
    return trimesh.util.concatenate([floor, *walls])


@pytest.fixture(scope="module")
def mixed_folder(tmp_path_factory):
    """Two imported houses: `import_my_patio` (hosts episodes) and `import_closet` (cannot)."""
    from commnav.scenes.catalog import build_scenes
    from tests.house_meshes import write_meshes

    tmp = tmp_path_factory.mktemp("mixed")
    meshes = write_meshes(tmp / "meshes")
    _closet_mesh().export(str(tmp / "meshes" / "closet.obj"))
    root = tmp / "houses"
    build_scenes(root, from_mesh=[meshes["patio"], tmp / "meshes" / "closet.obj"], workers=1, progress=False)
    return root


def test_a_house_that_cannot_host_is_skipped_and_named(mixed_folder):
    with pytest.warns(episodes_lib.SkippedHouseWarning, match=f"house {CLOSET} left out .*5.0 m apart"):
        data, path = resolve_episode_set(mixed_folder, count=3)
    assert data["scenes"].keys() == {"import_my_patio"}
    assert {e["scene"] for e in data["episodes"]} == {"import_my_patio"} and len(data["episodes"]) == 400
    why = skipped_houses(data)[CLOSET]
    assert "no robot/target pair is >= 5.0 m apart" in why and "farthest two points are 4." in why
    assert skipped_houses(load_episode_set(path)) == {CLOSET: why}  # recorded in the set's file
    # Reused as it is (the skipped house's hash counts as seen), and --strict makes the skip an error.
    stamp = path.stat().st_mtime_ns
    with pytest.warns(episodes_lib.SkippedHouseWarning):
        resolve_episode_set(mixed_folder, count=3)
    assert path.stat().st_mtime_ns == stamp
    with pytest.raises(HouseCannotHostError, match=f"house {CLOSET} cannot host .*--strict") as info:
        resolve_episode_set(mixed_folder, count=3, strict=True)
    assert "\n" not in str(info.value)
    with pytest.raises(HouseCannotHostError, match=f"no episodes in house '{CLOSET}': it cannot host"):
        resolve_episode_set(mixed_folder, episode_set=path, houses=[CLOSET], count=1)


def test_eval_runs_the_other_houses_and_records_the_skipped_one(mixed_folder, tmp_path):
    from commnav.eval.api import evaluate

    with pytest.warns(episodes_lib.SkippedHouseWarning, match=CLOSET):
        results = evaluate(
            "still",
            tmp_path / "run",
            episodes=1,
            scenes_root=mixed_folder,
            workers=1,
            set_items=["max_episode_steps=5", "episode_success_steps=5"],
            progress=False,
        )
    assert [e["scene"] for e in results["episodes"]] == ["import_my_patio"]
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    assert CLOSET in saved["config"]["skipped_houses"]
    assert "5.0 m apart" in saved["config"]["skipped_houses"][CLOSET]
    summary = (tmp_path / "run" / "summary.md").read_text()
    assert f"- houses left out (cannot host an episode): {CLOSET}: " in summary


def test_eval_strict_names_the_skipped_house(mixed_folder, tmp_path):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    args = ["eval", "--policy", "still", "--episodes", "1", "--workers", "1", "--scenes", str(mixed_folder)]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "run"), "--strict"])
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert lines[0].startswith(f"error: house {CLOSET} cannot host an episode") and "--strict" in lines[0]
    assert not (tmp_path / "run").exists()


def test_a_folder_of_only_hopeless_houses_is_one_line_error(mixed_folder, tmp_path):
    root = tmp_path / "closets"
    shutil.copytree(mixed_folder / CLOSET, root / CLOSET)
    with pytest.raises(HouseCannotHostError) as info:
        resolve_episode_set(root, count=1)
    message = str(info.value)
    assert "\n" not in message and message.startswith("no house can host an episode with 2 humans")
    assert f"{CLOSET}: no robot/target pair is >= 5.0 m apart" in message and "use a larger" not in message
    assert not (root / "episodes").exists()


def test_sampling_in_a_hopeless_house_says_why(mixed_folder):
    import numpy as np

    from commnav.scenes.catalog import load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.config import TaskConfig

    scene = load_scene(mixed_folder / CLOSET)
    geo = GeodesicService(scene.navgrid)
    assert episodes_lib.hosting_problem(scene, geo, 2) is not None
    assert episodes_lib.geodesic_extent(scene.navgrid, geo) < 5.0
    with pytest.raises(HouseCannotHostError, match=f"house {CLOSET} cannot host .*farthest two points"):
        episodes_lib.sample_episode(scene, geo, 2, np.random.default_rng(0), TaskConfig(), "e")
    good = load_scene(mixed_folder / "import_my_patio")
    assert episodes_lib.hosting_problem(good, GeodesicService(good.navgrid), 2) is None


def test_episodes_build_warns_about_a_skipped_house(mixed_folder, tmp_path):
    out = tmp_path / "set.json"
    with pytest.warns(episodes_lib.SkippedHouseWarning, match=f"house {CLOSET} left out of the episode set"):
        build_episode_set_file(count=2, scenes_root=mixed_folder, out=out)
    assert CLOSET in skipped_houses(load_episode_set(out))
    with pytest.raises(HouseCannotHostError, match="--strict"):
        build_episode_set_file(count=2, scenes_root=mixed_folder, out=tmp_path / "strict.json", strict=True)
    assert not (tmp_path / "strict.json").exists()


def test_episodes_build_strict_flag(mixed_folder, tmp_path):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    out = tmp_path / "strict.json"
    args = ["episodes", "build", "--count", "2", "--scenes", str(mixed_folder), "--out", str(out), "--strict"]
    result = CliRunner().invoke(app, args)
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and CLOSET in lines[0], result.output
    assert not out.exists()
