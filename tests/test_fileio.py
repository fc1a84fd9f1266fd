"""commnav.fileio: atomic writes and temp folders make files and folders that follow the umask."""

from __future__ import annotations

import os
import stat

import pytest

from commnav.fileio import atomic_write_bytes, make_temp_dir


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture(params=[0o022, 0o027])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def test_temp_dirs_and_atomic_files_follow_the_umask(tmp_path, umask):
    folder = make_temp_dir(tmp_path, prefix=".tmp-shard-")
    assert folder.parent == tmp_path and folder.name.startswith(".tmp-shard-")
    assert _mode(folder) == 0o777 & ~umask
    assert make_temp_dir(tmp_path, prefix=".tmp-shard-") != folder
    for fsync in (False, True):
        atomic_write_bytes(tmp_path / f"f{fsync}.json", b"{}", fsync=fsync)
        assert _mode(tmp_path / f"f{fsync}.json") == 0o666 & ~umask
        assert (tmp_path / f"f{fsync}.json").read_bytes() == b"{}"
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["fFalse.json", "fTrue.json"]


def test_collected_shards_and_manifest_follow_the_umask(built_scenes_root, tmp_path, umask):
    """Shard folders were 0700 (tempfile.mkdtemp) and the manifest 0600 (mkstemp) whatever the umask."""
    from commnav.eval.collect import CollectOptions, collect

    out = tmp_path / "comm"
    task = {"max_episode_steps": 240, "episode_success_steps": 100}
    collect(
        CollectOptions(
            out=out,
            instances=40,
            chunk_size=40,
            val_houses=0,
            scenes_root=built_scenes_root,
            task=task,
            progress=False,
        )
    )
    shards = [p for p in (out / "shards").rglob("*") if p.is_dir()]
    assert shards and all(_mode(p) == 0o777 & ~umask for p in shards), [oct(_mode(p)) for p in shards]
    assert _mode(out / "manifest.json") == 0o666 & ~umask
