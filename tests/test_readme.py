"""The README's code runs as written, from an empty folder, writing nothing outside temporary folders:
the walk-through block (between the `walkthrough:start` / `walkthrough:end` markers) with bash, and
every ```python block as a script of its own."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
VENV_BIN = Path(sys.executable).parent  # holds the `commnav` script of this install


#: A path into the checkout (tests/..., scenes/..., policies/ other than the shipped checkpoints' names).
REPO_PATH = re.compile(
    r"(?:^|\s)(?:\./)?(?:tests|scenes|tasks|eval|commnav|commnav_cli|docs|policies(?!/checkpoints/))/"
)


def walkthrough_block(text: str) -> str:
    """The one fenced bash block between the walk-through markers, exactly as the README shows it."""
    match = re.search(r"<!-- walkthrough:start -->\n```bash\n(.*?)```\n<!-- walkthrough:end -->", text, re.S)
    assert match, (
        "README.md has no ```bash block between <!-- walkthrough:start --> and <!-- walkthrough:end -->"
    )
    return match.group(1)


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


def sandbox_env(tmp_path: Path, scenes: Path) -> dict[str, str]:
    """The user's environment with HOME, the XDG folders and the scene folder moved into tmp_path."""
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    env = dict(os.environ)
    env.update(
        HOME=str(home),
        XDG_DATA_HOME=str(home / ".local" / "share"),
        XDG_CACHE_HOME=str(home / ".cache"),
        XDG_CONFIG_HOME=str(home / ".config"),
        MPLCONFIGDIR=str(home / ".config" / "matplotlib"),
        COMMNAV_SCENES=str(scenes),
        PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
        PYTHONPATH="",  # the installed commnav, not the checkout on a path
    )
    return env


def _untracked_in_checkout() -> set[str]:
    """Files git does not know in the checkout (caches are git-ignored); empty outside a git checkout."""
    done = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT, capture_output=True, text=True
    )
    return {line[3:] for line in done.stdout.splitlines() if line.startswith("??")}


def test_walkthrough_block_is_one_commnav_pipeline():
    commands = [
        line for line in walkthrough_block(README.read_text()).splitlines() if line.startswith("commnav")
    ]
    stages = [c.split()[1] for c in commands]
    # scenes -> collect -> pretrain-comm -> train -> finetune -> eval -> report -> view, in that order
    order = ["scenes", "collect", "pretrain-comm", "train", "finetune", "eval", "report", "view"]
    assert [s for i, s in enumerate(stages) if i == 0 or s != stages[i - 1]] == order, stages
    for line in walkthrough_block(README.read_text()).splitlines():
        # from any folder: no repository paths but the shipped checkpoint names
        paths = REPO_PATH.findall(line.split("#")[0])
        assert not paths, line


def test_python_blocks_exist_and_register_the_env_themselves():
    blocks = python_blocks(README.read_text())
    assert blocks, "README.md has no ```python block"
    assert any('gym.make("CommNav-v0"' in b for b in blocks)
    for block in blocks:
        assert "import commnav" in block or "from commnav" in block, block  # each one self-contained


def test_python_blocks_run_as_written_from_any_folder(tmp_path, built_scenes_root):
    work = tmp_path / "work"
    work.mkdir()
    env = sandbox_env(tmp_path, built_scenes_root)
    for i, block in enumerate(python_blocks(README.read_text())):
        script = work / f"readme_snippet_{i}.py"
        script.write_text(block)
        done = subprocess.run(
            [sys.executable, script.name], cwd=work, env=env, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, f"README python block {i}:\n{block}\n{done.stdout}\n{done.stderr}"
    # the scenes came from $COMMNAV_SCENES, not the user data folder
    assert not (tmp_path / "home" / ".local" / "share" / "commnav").exists()


@pytest.mark.slow
def test_walkthrough_runs_as_written(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    scenes = tmp_path / "scenes"
    script = work / "walkthrough.sh"
    script.write_text(walkthrough_block(README.read_text()))
    untracked_before = _untracked_in_checkout()
    done = subprocess.run(
        ["bash", "-e", "-o", "pipefail", script.name],
        cwd=work,
        env=sandbox_env(tmp_path, scenes),
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert done.returncode == 0, f"{done.stdout[-4000:]}\n{done.stderr[-4000:]}"

    assert sorted(p.name for p in scenes.iterdir() if p.is_dir()) == [
        "test_000",
        "test_001",
        "train_000",
        "train_001",
    ]
    manifest = json.loads((work / "data" / "comm" / "manifest.json").read_text())
    assert manifest["splits"] == {"train": 1000, "val": 1000}, manifest["splits"]
    assert (work / "runs" / "comm" / "best.pt").is_file()
    for run in ("ddppo", "comm"):
        assert (work / "runs" / "train" / run / "policy.pt").is_file()
    for run in ("comm", "comm-shipped", "explorer-comm"):
        results = json.loads((work / "runs" / "eval" / run / "results.json").read_text())
        assert len(results["episodes"]) == 4 and {r["scene"] for r in results["episodes"]} == {"test_000"}
    assert "ES" in (work / "runs" / "report" / "report.md").read_text()
    assert (work / "runs" / "episode.rrd").stat().st_size > 10_000
    # the scenes went to $COMMNAV_SCENES, not the user data folder; nothing went into the checkout
    assert not (tmp_path / "home" / ".local" / "share" / "commnav").exists()
    assert _untracked_in_checkout() <= untracked_before


#: Docs that the README links and that other work in progress adds; an entry goes once the file is in.
EXPECTED_ELSEWHERE = ()


def _anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but - and _ dropped, spaces -> -."""
    headings = re.findall(r"^#+ (.*)$", re.sub(r"```.*?```", "", markdown, flags=re.S), re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_relative_links_in_readme_and_docs_resolve():
    files = [README, *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs" / "bench").glob("*.md"))]
    broken = []
    for doc in files:
        prose = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for link in re.findall(r"\]\(([^)\s]+)\)", prose):
            if "://" in link:
                continue
            path, _, anchor = link.partition("#")
            target = (doc.parent / path).resolve() if path else doc
            if not target.exists():
                if target.relative_to(ROOT).as_posix() not in EXPECTED_ELSEWHERE:
                    broken.append(f"{doc.relative_to(ROOT)}: {link} (no such file)")
            elif anchor and target.suffix == ".md" and anchor not in _anchors(target.read_text()):
                broken.append(f"{doc.relative_to(ROOT)}: {link} (no such heading in {target.name})")
    assert not broken, "broken links:\n" + "\n".join(broken)
