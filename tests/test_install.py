"""The installed package, as a researcher's own project sees it: a wheel in a new venv, used from a folder
that has its own `eval.py` and `tasks/` (most research projects do). Everything CommNav installs lives
under `commnav` / `commnav_cli`, so neither shadows it, and nothing depends on the repository's folder.

The new venv takes CommNav from the wheel and its dependencies from this environment by path (a `.pth`
line: the editable install's import hook is not loaded through it), so the test downloads nothing."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _readme_gym_snippet() -> str:
    """The README's first Python block that makes an env with gymnasium."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(encoding="utf-8"), flags=re.S)
    snippets = [b for b in blocks if "gym.make(" in b]
    assert snippets, "README.md has no ```python block with gym.make(...)"
    return snippets[0]


def _run(cmd: list, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=900, **kw)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp, ROOT])
    (wheel,) = tmp.glob("commnav-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.startswith("commnav-")}
    assert tops == {"commnav", "commnav_cli"}, f"the wheel installs top-level names {sorted(tops)}"
    assert any(n.startswith("commnav/policies/checkpoints/") and n.endswith(".pt") for n in names)
    assert any(n.startswith("commnav/tasks/data/episodes_test") for n in names)

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", venv])
    py = venv / "bin" / "python"
    site = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(site) / "commnav_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel])
    return venv


@pytest.mark.slow
def test_wheel_works_from_a_project_with_its_own_eval_and_tasks(wheel_venv, tmp_path):
    project = tmp_path / "my_project"
    (project / "tasks").mkdir(parents=True)
    (project / "eval.py").write_text("raise SystemExit('the project eval.py was imported')\n")
    (project / "tasks" / "__init__.py").write_text("raise SystemExit('the project tasks/ was imported')\n")
    (project / "scenes.py").write_text("raise SystemExit('the project scenes.py was imported')\n")
    env = {
        **os.environ,
        "HOME": str(tmp_path / "home"),  # houses go to the default user data folder under it
        "XDG_DATA_HOME": "",
        "PYTHONPATH": "",
        "OMP_NUM_THREADS": "1",
    }
    env.pop("COMMNAV_SCENES", None)
    bin_dir = wheel_venv / "bin"
    _run([bin_dir / "commnav", "scenes", "build", "--workers", "1"], cwd=project, env=env)
    user_scenes = tmp_path / "home" / ".local" / "share" / "commnav" / "scenes"
    assert (user_scenes / "test_000" / "meta.json").is_file()

    where = _run(
        [bin_dir / "python", "-c", "import commnav.eval as e; print(e.__file__)"],
        cwd=project,
        env=env,
    ).stdout
    assert str(ROOT) not in where and str(wheel_venv) in where, where

    (project / "snippet.py").write_text(_readme_gym_snippet())
    _run([bin_dir / "python", "snippet.py"], cwd=project, env=env)

    out = project / "runs" / "explorer"
    _run(
        [bin_dir / "commnav", "eval", "--policy", "explorer", "--episodes", "2", "--workers", "1"]
        + ["--out", out],
        cwd=project,
        env=env,
    )
    assert (out / "results.json").is_file()
    # A shipped checkpoint named the way the docs name it, from outside the repository.
    learned = project / "runs" / "ddppo"
    _run(
        [bin_dir / "commnav", "eval", "--policy", "policies/checkpoints/ddppo.pt", "--episodes", "1"]
        + ["--workers", "1", "--out", learned],
        cwd=project,
        env=env,
    )
    assert (learned / "results.json").is_file()


def test_the_editable_install_exposes_only_the_namespace_too(tmp_path):
    """`make setup`'s editable install behaves like the wheel: from any folder `import commnav.tasks` works
    and the repository's folder names are not importable on their own."""
    code = (
        "import importlib.util, commnav.tasks, commnav.eval\n"
        "print(sorted(n for n in ('scenes', 'tasks', 'policies', 'eval') if importlib.util.find_spec(n)))\n"
    )
    env = {**os.environ, "PYTHONPATH": ""}
    out = _run([sys.executable, "-c", code], cwd=tmp_path, env=env).stdout.strip()
    assert out == "[]", f"top-level names importable outside the repository: {out}"
