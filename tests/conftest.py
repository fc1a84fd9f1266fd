"""Shared pytest fixtures.

`built_scenes_root` (session): a folder holding two procedural houses, `train_000` and `test_000`
(`scenes.catalog.build_scenes(root, split="all", count=1, seed=0)`), each a complete house folder
(docs/DESIGN.md) with `manifest.json` at the root. Load one with
`scenes.catalog.load_scene(built_scenes_root / "train_000")`. Treat it as read-only: copy a house
(`shutil.copytree`) before changing anything in it. Building takes well under a second.
"""

from __future__ import annotations

from pathlib import Path

import pytest

#: The houses `built_scenes_root` holds.
BUILT_SCENE_NAMES = ("test_000", "train_000")


@pytest.fixture(scope="session")
def built_scenes_root(tmp_path_factory) -> Path:
    from scenes.catalog import build_scenes

    root = tmp_path_factory.mktemp("scenes")
    manifest = build_scenes(root, split="all", count=1, seed=0, workers=1, progress=False)
    assert sorted(h["name"] for h in manifest["houses"]) == list(BUILT_SCENE_NAMES)
    return root
