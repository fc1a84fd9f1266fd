"""Task constants from the command line (`--set key=value`) and from a config file (`--config FILE`).

Any `TaskConfig` field can be changed; a value is typed by the field's annotation (commnav/typed.py, the
one KEY=VALUE parser of every settings object): `int`, `float`, `bool` (true/false/yes/no/1/0), a tuple
(`follow_band=1.0,2.0`) or a dict (JSON, `extras={"a": 1}`).
A config file is JSON (`.json`) or TOML (`.toml`) holding field names at the top level, e.g.
`sight_range = 4.0` / `follow_band = [1.0, 2.0]`. The file is read first, `--set` items after it
(a later item wins). Range checks are `TaskConfig.validate`'s; this module only parses and types.
"""

from __future__ import annotations

import json
import tomllib
import typing
from pathlib import Path

from commnav import typed
from commnav.tasks.config import TaskConfig
from commnav.typed import SettingError

CONFIG_SUFFIXES = (".json", ".toml")


#: The typed-settings error (commnav/typed.py), under the name this module had.
OverrideError = SettingError


def field_types() -> dict[str, object]:
    """TaskConfig field name -> its resolved annotation."""
    return typed.field_types(TaskConfig)


def _unknown(key: str, where: str) -> OverrideError:
    return OverrideError(
        f"unknown task config key {key!r} ({where}): valid keys are {', '.join(sorted(field_types()))}"
    )


def _from_text(key: str, text: str, where: str):
    """A `--set` value (always a string) -> the field's type."""
    return typed.from_text(field_types()[key], key, text, where, getattr(TaskConfig(), key))


def _from_value(key: str, value, where: str):
    """A config-file value (JSON/TOML typed) -> the field's type, strictly (no silent bool -> int)."""
    return typed.from_value(field_types()[key], key, value, where, getattr(TaskConfig(), key))


def parse_set_items(items: typing.Iterable[str]) -> dict:
    """`["sight_range=4", "follow_band=1.0,2.0"]` -> `{"sight_range": 4.0, "follow_band": (1.0, 2.0)}`."""
    out = {}
    types = field_types()
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise OverrideError(f"--set {item!r} is not key=value: write e.g. --set sight_range=4.0")
        if key not in types:
            raise _unknown(key, f"--set {item}")
        out[key] = _from_text(key, text, f"--set {item}")
    return out


def load_config_file(path: Path | str) -> dict:
    """Task overrides from a JSON or TOML file (field names at the top level)."""
    path = Path(path)
    if path.suffix.lower() not in CONFIG_SUFFIXES:
        raise OverrideError(f"config file {path} is not .json or .toml: write the task keys in one of those")
    if not path.is_file():
        raise OverrideError(f"config file {path} not found: check the path")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise OverrideError(f"config file {path} does not parse ({exc}): fix its syntax") from None
    if not isinstance(data, dict):
        raise OverrideError(f"config file {path} holds a {type(data).__name__}, not key/value pairs")
    types = field_types()
    out = {}
    for key, value in data.items():
        if key not in types:
            raise _unknown(key, f"in {path.name}")
        out[key] = _from_value(key, value, f"in {path.name}")
    return out


def task_overrides(config_file: Path | str | None = None, set_items: typing.Iterable[str] = ()) -> dict:
    """The config file's keys, then the `--set` items on top; checked by TaskConfig.from_overrides
    (unknown keys, and each field's range as TaskConfig.validate defines it)."""
    out = load_config_file(config_file) if config_file is not None else {}
    out.update(parse_set_items(set_items))
    try:
        TaskConfig.from_overrides(**out)
    except (TypeError, ValueError) as exc:
        raise OverrideError(f"bad task config: {str(exc).splitlines()[0]}") from None
    return out


def sampling_config(num_humans: int, config_file=None, set_items: typing.Iterable[str] = ()) -> TaskConfig:
    """The TaskConfig `commnav episodes build` samples with (`--set ignore_robot_prob=0.5` ...)."""
    overrides = task_overrides(config_file, set_items)
    if overrides.setdefault("num_humans", num_humans) != num_humans:
        raise OverrideError(
            f"--num-humans {num_humans} and num_humans={overrides['num_humans']} disagree: set it once"
        )
    return TaskConfig.from_overrides(**overrides)
