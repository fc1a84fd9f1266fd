"""docs/TASK.md is the task's definition for users: keep it in step with the code it describes."""

from __future__ import annotations

import dataclasses
import importlib
import math
import re
from pathlib import Path

from commnav.tasks.comm import message_layout
from commnav.tasks.config import TaskConfig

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


def _resolve(dotted: str):
    """The object a dotted name such as `tasks.metrics.OracleMinimum` names (ImportError/AttributeError).
    The docs name modules by their folder; they install under `commnav.`
    (tasks.metrics -> commnav.tasks.metrics)."""
    parts = ["commnav", *dotted.split(".")]
    for cut in range(len(parts), 1, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(dotted)


def test_every_named_code_object_exists():
    text = _text()
    names = set(re.findall(r"`((?:scenes|tasks|policies|eval)\.[A-Za-z_][\w.]*)`", text))
    bad = []
    for name in sorted(names):
        try:
            _resolve(name)
        except (ImportError, AttributeError):
            bad.append(name)
    fields = {f.name for f in dataclasses.fields(TaskConfig)}
    for attr in sorted(set(re.findall(r"`TaskConfig\.(\w+)`", text))):
        if attr not in fields and not hasattr(TaskConfig, attr):
            bad.append(f"TaskConfig.{attr}")
    assert len(names) > 20
    assert not bad, f"docs/TASK.md names code that does not exist: {bad}"


_NUMBER = re.compile(r"^(-?\d+(?:\.\d+)?)(?:/(\d+))?")


def _number(text: str) -> float | None:
    m = _NUMBER.match(text.strip().lstrip("("))
    if not m:
        return None
    return float(m.group(1)) / (float(m.group(2)) if m.group(2) else 1.0)


def test_table_values_match_the_defaults():
    """Rows `| TaskConfig.field[, field2] ... | value[, value2] unit |` state the code's defaults."""
    defaults = TaskConfig()
    checked, bad = 0, []
    for first, value in re.findall(r"^\| (`TaskConfig\.[^|]*) \| ([^|]*) \|", _text(), flags=re.M):
        names = re.findall(r"`(?:TaskConfig\.)?(\w+)`", first.split("(default")[0])
        names = [n for n in names if hasattr(defaults, n)]
        values = [value] if len(names) == 1 else value.split(", ")
        if len(values) != len(names):
            bad.append(f"{names}: cannot pair with {value!r}")
            continue
        for name, text in zip(names, values, strict=True):
            want = getattr(defaults, name)
            if isinstance(want, bool):
                ok = text.strip() == str(want)
            elif isinstance(want, tuple):
                inner = re.match(r"\s*\(([^)]*)\)", text)
                got = [float(v) for v in inner.group(1).split(",")] if inner else None
                ok = got == [float(v) for v in want]
            else:
                got = _number(text)
                ok = got is not None and math.isclose(got, float(want), rel_tol=2e-3, abs_tol=1e-9)
            if not ok:
                bad.append(f"{name}: documented {text!r}, default {want!r}")
            checked += 1
    assert checked >= 30, checked
    assert not bad, bad


def test_scene_constant_values_match():
    """Rows `| scenes.config.NAME[, NAME2] | value[, value2] unit |`: numbers and ranges (lo-hi) agree."""
    from commnav.scenes import config as scene_cfg

    checked, bad = 0, []
    for first, value in re.findall(r"^\| (`scenes\.config\.[^|]*) \| ([^|]*) \|", _text(), flags=re.M):
        names = [n for n in re.findall(r"`(?:scenes\.config\.)?(\w+)`", first) if hasattr(scene_cfg, n)]
        values = [value] if len(names) == 1 else value.split(", ")
        if len(values) != len(names):
            continue  # a row whose values are prose (several constants, one description)
        for name, text in zip(names, values, strict=True):
            want = getattr(scene_cfg, name)
            if isinstance(want, tuple) and len(want) == 2:
                m = re.match(r"\s*(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)", text)
                ok = bool(m) and [float(m.group(1)), float(m.group(2))] == [float(v) for v in want]
            elif isinstance(want, int | float) and not isinstance(want, bool):
                got = _number(text)
                ok = got is not None and math.isclose(got, float(want), rel_tol=2e-3)
            else:
                continue  # strings, dicts, height triples: described in words
            if not ok:
                bad.append(f"{name}: documented {text!r}, code {want!r}")
            checked += 1
    assert checked >= 15, checked
    assert not bad, bad


def test_metric_table_lists_every_episode_metric():
    from commnav.tasks.metrics import EPISODE_METRIC_KEYS

    text = _text()
    section = text[text.index("## 9. ") : text.index("## 10. ")]
    first_cells = re.findall(r"^\| (`[^|]*?)\|", section, flags=re.M)  # a row may name several fields
    documented = [k for cell in first_cells for k in re.findall(r"`(\w+)`", cell)]
    documented = [k for k in documented if k not in {f.name for f in dataclasses.fields(TaskConfig)}]
    assert sorted(documented) == sorted(EPISODE_METRIC_KEYS)
