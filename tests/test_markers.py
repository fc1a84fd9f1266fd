"""The fast subset (docs/DEVELOPING.md): the `slow` marker is registered, every test tests/conftest.py
marks slow still exists, and `make test` still runs every test."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from tests.conftest import SLOW_FILES, SLOW_TESTS

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


def _test_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}


def test_slow_is_a_registered_marker():
    opts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert any(m.startswith("slow:") for m in opts["markers"])
    assert "--strict-markers" in opts["addopts"]  # a misspelt marker is an error, not a silent no-op


def test_every_slow_entry_names_an_existing_test():
    for file in SLOW_FILES:
        assert _test_functions(TESTS / file), file
    for file, names in SLOW_TESTS.items():
        missing = set(names) - _test_functions(TESTS / file)
        assert not missing, f"{file}: {sorted(missing)} marked slow but gone: update tests/conftest.py"


def test_make_test_runs_every_test():
    recipe = (ROOT / "Makefile").read_text().split("\ntest:", 1)[1].split("\n\n", 1)[0]
    pytest_args = [line.split("pytest", 1)[1].split() for line in recipe.splitlines() if "pytest" in line]
    assert pytest_args and not any("-m" in args or "-k" in args for args in pytest_args), recipe


def test_the_fast_subset_is_documented():
    text = (ROOT / "docs" / "DEVELOPING.md").read_text()
    assert 'pytest -m "not slow"' in text and "tests/conftest.py" in text
