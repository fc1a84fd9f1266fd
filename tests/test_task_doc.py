"""docs/TASK.md is the task's definition for users: keep it in step with the code it describes."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from tasks.comm import message_layout
from tasks.config import TaskConfig

ROOT = Path(__file__).resolve().parents[1]
TASK_MD = ROOT / "docs" / "TASK.md"


def _text() -> str:
    return TASK_MD.read_text(encoding="utf-8")


def test_every_task_config_field_is_documented():
    text = _text()
    missing = [
        f.name
        for f in dataclasses.fields(TaskConfig)
        if f.name != "extras" and f"`TaskConfig.{f.name}`" not in text and f"`{f.name}`" not in text
    ]
    assert not missing, f"TaskConfig fields missing from docs/TASK.md: {missing}"


def test_sections_are_numbered_in_order():
    numbers = [int(n) for n in re.findall(r"^## (\d+)\. ", _text(), flags=re.M)]
    assert numbers == list(range(1, 13)), numbers


def test_comm_layout_table_matches_message_layout():
    layout = message_layout(TaskConfig())
    rows = re.findall(r"^\| (\d+)(?:-(\d+))? \| `(\w+)` \|", _text(), flags=re.M)
    documented = {name: slice(int(a), int(b or a) + 1) for a, b, name in rows}
    assert documented == layout.slices
    assert f"{layout.dim} floats" in _text() or f"| {layout.dim} |" in _text()


def test_code_citations_point_at_existing_sections():
    sections = {int(n) for n in re.findall(r"^## (\d+)\. ", _text(), flags=re.M)}
    bad = []
    for path in sorted(ROOT.glob("*/*.py")):
        if ".venv" in path.parts:
            continue
        for n in re.findall(r"docs/TASK\.md §(\d+)", path.read_text(encoding="utf-8")):
            if int(n) not in sections:
                bad.append(f"{path.relative_to(ROOT)}: §{n}")
    assert not bad, f"citations of missing docs/TASK.md sections: {bad}"
