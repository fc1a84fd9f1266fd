"""Code layout rules (README "What is where"): packages in layers, one home per shared helper.

Layers, top to bottom: commnav_cli -> commnav.eval -> commnav.policies -> commnav.tasks -> commnav.scenes
-> commnav (shared utilities). A module may import its own package and the ones below it, never one above
(lazy imports inside functions count too). The repository keeps the folders scenes/, tasks/, policies/,
eval/; pyproject.toml installs them under the one name `commnav` so a user's own eval.py or tasks/ cannot
shadow them.
"""

from __future__ import annotations

import ast
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Import names, bottom to top, and the repository folder each lives in.
LAYERS = ("commnav", "commnav.scenes", "commnav.tasks", "commnav.policies", "commnav.eval", "commnav_cli")
FOLDER = {
    "commnav": "commnav",
    "commnav.scenes": "scenes",
    "commnav.tasks": "tasks",
    "commnav.policies": "policies",
    "commnav.eval": "eval",
    "commnav_cli": "commnav_cli",
}
#: commnav/__init__.py imports commnav.tasks on purpose: that registers the gymnasium ids on `import commnav`.
REGISTRATION_IMPORT = ("commnav", "commnav.tasks")


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in a file, including those inside functions."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def _modules(package: str) -> dict[str, Path]:
    """Import name -> file of every module of a layer (commnav/ holds only the utilities: its sub-packages
    live in their own folders)."""
    folder = ROOT / FOLDER[package]
    out = {}
    for p in sorted(folder.rglob("*.py")):
        parts = p.relative_to(folder).with_suffix("").parts
        name = ".".join((package, *parts))
        out[name.removesuffix(".__init__")] = p
    return out


def _layer(module: str) -> str | None:
    """The layer an imported module belongs to (the longest matching prefix), None for third-party."""
    for package in reversed(LAYERS):
        if module == package or module.startswith(package + "."):
            return package
    return None


def test_no_package_imports_a_layer_above_it():
    upward = []
    for package in LAYERS:
        for name, path in _modules(package).items():
            for line, module in _imports(path):
                layer = _layer(module)
                if (name, module) == REGISTRATION_IMPORT:
                    continue
                if layer is not None and LAYERS.index(layer) > LAYERS.index(package):
                    upward.append(f"{name}:{line} imports {module}")
    assert not upward, upward


def test_no_module_imports_a_bare_folder_name():
    """`import tasks` / `from eval import ...` would work only from the repository root (and would pick up
    a user's own tasks/ or eval.py): everything imports through `commnav.`."""
    bare = []
    files = [p for package in LAYERS for p in _modules(package).values()]
    files += sorted((ROOT / "tests").rglob("*.py")) + sorted((ROOT / "docs").rglob("*.py"))
    for path in files:
        for line, module in _imports(path):
            if module.split(".")[0] in ("scenes", "tasks", "policies", "eval"):
                bare.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bare, bare


def test_tasks_modules_import_no_circle():
    """tasks/ imports form no cycle (there was composer_task -> episodes -> env -> composer_task)."""
    mods = _modules("commnav.tasks")
    graph = {}
    for name, path in mods.items():
        deps = set()
        for _, module in _imports(path):
            if module in mods:
                deps.add(module)
        graph[name] = deps - {name}
    state: dict[str, int] = {}  # 1 = on the DFS stack, 2 = done

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                raise AssertionError("import circle: " + " -> ".join([*stack, node, dep]))
            if dep in graph and dep not in state:
                visit(dep, [*stack, node])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])


def _defined_in(name: str) -> list[str]:
    found = []
    for package in LAYERS:
        for mod, path in _modules(package).items():
            for node in ast.parse(path.read_text()).body:
                if isinstance(node, ast.FunctionDef) and node.name == name:
                    found.append(mod)
    return found


@pytest.mark.parametrize(
    ("function", "home"),
    [
        ("atomic_write_bytes", "commnav.fileio"),
        ("default_scenes_root", "commnav.scenes.catalog"),
        ("list_scenes", "commnav.scenes.catalog"),
    ],
)
def test_shared_helpers_have_one_home(function, home):
    assert _defined_in(function) == [home]


def test_atomic_write_replaces_whole_files_and_leaves_no_temp(tmp_path):
    from commnav.fileio import atomic_write_bytes

    target = tmp_path / "a.json"
    atomic_write_bytes(target, b"one")
    atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two"
    with pytest.raises(IsADirectoryError):
        atomic_write_bytes(tmp_path, b"x")  # the rename fails: the temp file must not stay behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_env_and_catalog_list_the_same_houses(built_scenes_root, tmp_path):
    """One listing: houses are the folders on disk with their meta.json split, whatever manifest.json
    says (here it is stale: it names a deleted house and misses one) and whatever the folder is named."""
    from commnav.scenes.catalog import list_scenes
    from commnav.tasks.env import CommNavEnv

    root = tmp_path / "scenes"
    for name in ("train_000", "test_000"):
        shutil.copytree(built_scenes_root / name, root / name)
    (root / "manifest.json").write_text(
        json.dumps(
            {"houses": [{"name": "train_000", "split": "train"}, {"name": "test_999", "split": "test"}]}
        )
    )
    assert list_scenes(root, "test") == ["test_000"]
    assert list_scenes(root, "all") == list_scenes(root) == ["test_000", "train_000"]
    env = CommNavEnv(scenes_root=root, split="test", obs_mode="state")
    try:
        assert env._scene_names == list_scenes(root, "test")
    finally:
        env.close()


def test_standard_library_imports_sit_at_the_module_top():
    """An import inside a function needs a reason (start-up cost of a heavy library, a spawned worker,
    an import cycle); the standard library never is one, so its imports go to the module header."""
    import sys

    lazy = []
    for package in LAYERS:
        for name, path in _modules(package).items():
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                for sub in ast.walk(node):
                    if isinstance(sub, ast.Import):
                        mods = [a.name for a in sub.names]
                    elif isinstance(sub, ast.ImportFrom) and sub.level == 0 and sub.module:
                        mods = [sub.module]
                    else:
                        continue
                    lazy += [
                        f"{name}:{sub.lineno} {m}" for m in mods if m.split(".")[0] in sys.stdlib_module_names
                    ]
    assert not lazy, lazy
