"""README "Your own house", run exactly as written: import two meshes made here with trimesh (a house
with a front door and a closed storeroom, one with a courtyard), evaluate on them, view an episode."""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from commnav_cli.main import app
from tests import house_meshes

ROOT = Path(__file__).resolve().parent.parent


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Your own house\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.split("  #")[0].strip() for line in block.splitlines() if line.strip()]


def _package_data() -> dict[str, str]:
    folder = ROOT / "tasks" / "data"
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_readme_own_house_commands_work_as_written(tmp_path, monkeypatch):
    commands = readme_commands()
    assert commands[0].startswith("python tests/house_meshes.py ")
    assert [c.split()[:3] for c in commands[1:-1]] == [
        ["commnav", "scenes", "build"],
        ["commnav", "scenes", "show"],
        ["commnav", "eval", "--policy"],
        ["commnav", "eval", "--policy"],
        ["commnav", "view", "episode"],
    ]
    assert commands[-1].startswith("rerun ")  # the viewer: not run here, its input is checked below
    monkeypatch.chdir(tmp_path)
    package_before = _package_data()
    argv = shlex.split(commands[0])
    made = subprocess.run([sys.executable, str(ROOT / argv[1]), *argv[2:]], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    runner = CliRunner()
    for command in commands[1:-1]:
        result = runner.invoke(app, shlex.split(command)[1:])
        assert result.exit_code == 0, f"{command}\n{result.output}\n{result.exception!r}"

    houses = tmp_path / "data" / "my_houses"
    assert sorted(p.name for p in houses.glob("import_*")) == ["import_my_flat", "import_my_patio"]
    flat = json.loads((houses / "import_my_flat" / "meta.json").read_text())
    # Inside only: the front door is closed, the yard is gone, the sealed storeroom is not navigable.
    assert 50.0 < flat["free_area"] < 70.0, flat["free_area"]
    assert 90.0 < flat["area"] < 97.0, flat["area"]
    episode_set = json.loads((houses / "episodes" / "episodes_import_h2_v1.json").read_text())
    assert episode_set["scenes"].keys() == {"import_my_flat", "import_my_patio"}
    sx0, sy0, sx1, sy1 = house_meshes.STOREROOM
    for ep in episode_set["episodes"]:
        for x, y, _ in [ep["robot_start"], *ep["human_starts"]]:
            assert house_meshes.inside_footprint(x, y), ep
            if ep["scene"] == "import_my_flat":
                assert not (sx0 < x < sx1 and sy0 < y < sy1), ep  # never in the closed storeroom

    both = json.loads((tmp_path / "runs" / "eval" / "my_houses" / "results.json").read_text())
    assert len(both["episodes"]) == 4 and {r["scene"] for r in both["episodes"]} == set(episode_set["scenes"])
    assert all(r["steps"] >= 1 and r["S_steps"] >= 0 for r in both["episodes"])
    patio = json.loads((tmp_path / "runs" / "eval" / "my_patio" / "results.json").read_text())
    assert len(patio["episodes"]) == 2 and {r["scene"] for r in patio["episodes"]} == {"import_my_patio"}
    assert (tmp_path / "runs" / "my_house.rrd").stat().st_size > 10_000
    assert _package_data() == package_before  # nothing written into the installed package
