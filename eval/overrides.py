"""Task constants from the command line (`--set key=value`) and from a config file (`--config FILE`).

Any `TaskConfig` field can be changed; a value is typed by the field's annotation: `int`, `float`,
`bool` (true/false/yes/no/1/0), a tuple (`follow_band=1.0,2.0`) or a dict (JSON, `extras={"a": 1}`).
A config file is JSON (`.json`) or TOML (`.toml`) holding field names at the top level, e.g.
`sight_range = 4.0` / `follow_band = [1.0, 2.0]`. The file is read first, `--set` items after it
(a later item wins). Range checks are `TaskConfig.validate`'s; this module only parses and types.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from pathlib import Path

from commnav.tasks.config import TaskConfig

CONFIG_SUFFIXES = (".json", ".toml")
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


class OverrideError(ValueError):
    """A bad `--set` item or config file; the message names the key, the value and the fix."""


def field_types() -> dict[str, object]:
    """TaskConfig field name -> its resolved annotation (the module uses postponed annotations)."""
    hints = typing.get_type_hints(TaskConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(TaskConfig)}


def _unknown(key: str, where: str) -> OverrideError:
    return OverrideError(
        f"unknown task config key {key!r} ({where}): valid keys are {', '.join(sorted(field_types()))}"
    )


def _scalar(text: str, kind: type, key: str, where: str):
    text = text.strip()
    if kind is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise OverrideError(f"{key} ({where}) must be true or false, not {text!r}")
    try:
        value = kind(text)
    except ValueError:
        raise OverrideError(f"{key} ({where}) must be {_describe(kind)}, not {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise OverrideError(f"{key} ({where}) must be a finite number, not {text!r}")
    return value


def _describe(kind) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(kind, str(kind))


def _from_text(key: str, text: str, where: str):
    """A `--set` value (always a string) -> the field's type."""
    kind = field_types()[key]
    origin = typing.get_origin(kind)
    if origin is tuple:
        parts = text.strip().strip("()[]").split(",")
        args = typing.get_args(kind)
        if len(parts) != len(args):
            # The field's default as the example: a placeholder such as 1.0,1.0 can itself be invalid.
            default = getattr(TaskConfig(), key)
            example = ",".join(repr(float(v)) for v in default)
            raise OverrideError(
                f"{key} ({where}) takes {len(args)} comma-separated values "
                f"(e.g. {key}={example}), not {text!r}"
            )
        return tuple(_scalar(p, a, key, where) for p, a in zip(parts, args, strict=True))
    if kind is dict or origin is dict:
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise OverrideError(
                f'{key} ({where}) must be a JSON object (e.g. {key}={{"name": 1}}), not {text!r}'
            )
        return value
    return _scalar(text, kind, key, where)


def _from_value(key: str, value, where: str):
    """A config-file value (JSON/TOML typed) -> the field's type, strictly (no silent bool -> int)."""
    if isinstance(value, str):
        return _from_text(key, value, where)
    kind = field_types()[key]
    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise OverrideError(f"{key} ({where}) must be a list of {len(args)} values, not {value!r}")
        return tuple(
            _scalar(v, a, key, where) if isinstance(v, str) else _typed(key, v, a, where)
            for v, a in zip(value, args, strict=True)
        )
    if kind is dict or origin is dict:
        if not isinstance(value, dict):
            raise OverrideError(f"{key} ({where}) must be a table/object, not {value!r}")
        return value
    return _typed(key, value, kind, where)


def _typed(key: str, value, kind, where: str):
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif kind is float:
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    raise OverrideError(f"{key} ({where}) must be {_describe(kind)}, not {value!r}")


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
