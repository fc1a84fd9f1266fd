"""KEY=VALUE items and config-file values typed by a dataclass's field annotations: one parser for every
settings object (TaskConfig's `--set`, DAggerArgs' `--dagger`, PPOArgs' `--ppo`, experiment files).

A value is typed by the field's annotation: `int`, `float`, `bool` (true/false/yes/no/on/off/1/0), `str`,
`X | None` (`none` for None), a fixed tuple (`follow_band=1.0,2.0`), a variable tuple
(`info_keys=a,b`: comma-separated, never split into characters) or a dict (JSON, `extras={"a": 1}`).
Errors are one line naming the flag, the key and the fix (:class:`SettingError`, a ValueError).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import types
import typing

__all__ = ["SettingError", "field_types", "from_text", "from_value", "parse_items"]

_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


class SettingError(ValueError):
    """A bad KEY=VALUE item or config-file value; the message names the key, the value and the fix."""


@functools.cache
def field_types(cls: type) -> dict[str, object]:
    """Field name -> its resolved annotation (modules use postponed annotations)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _describe(kind) -> str:
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    return names.get(kind, str(kind))


def _optional(kind):
    """``X | None`` -> X, else None."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(kind)) == 2:
            return args[0]
    return None


def _scalar(text: str, kind, key: str, where: str):
    text = text.strip()
    if kind is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise SettingError(f"{key} ({where}) must be true or false, not {text!r}")
    if kind is str:
        return text
    try:
        value = kind(text)
    except ValueError:
        raise SettingError(f"{key} ({where}) must be {_describe(kind)}, not {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise SettingError(f"{key} ({where}) must be a finite number, not {text!r}")
    return value


def _typed(key: str, value, kind, where: str):
    """A typed (TOML/JSON) scalar -> ``kind``, strictly (no silent bool -> int)."""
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
    elif kind is str:
        if isinstance(value, str):
            return value
    raise SettingError(f"{key} ({where}) must be {_describe(kind)}, not {value!r}")


def from_text(kind, key: str, text: str, where: str, example=None):
    """A command-line value (always a string) -> ``kind``. ``example``: the field's default, shown when
    a fixed tuple has the wrong length."""
    inner = _optional(kind)
    if inner is not None:
        return None if text.strip().lower() == "none" else from_text(inner, key, text, where, example)
    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        stripped = text.strip().strip("()[]")
        parts = [p for p in stripped.split(",")] if stripped else []
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_scalar(p, args[0], key, where) for p in parts)
        if len(parts) != len(args):
            shown = ",".join(repr(v) for v in example) if example else ",".join("..." for _ in args)
            raise SettingError(
                f"{key} ({where}) takes {len(args)} comma-separated values (e.g. {key}={shown}), not {text!r}"
            )
        return tuple(_scalar(p, a, key, where) for p, a in zip(parts, args, strict=True))
    if kind is dict or origin is dict:
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise SettingError(
                f'{key} ({where}) must be a JSON object (e.g. {key}={{"name": 1}}), not {text!r}'
            )
        return value
    return _scalar(text, kind, key, where)


def from_value(kind, key: str, value, where: str, example=None):
    """A config-file value (JSON/TOML typed) -> ``kind``; a string is read as on the command line."""
    inner = _optional(kind)
    if inner is not None:
        return None if value is None else from_value(inner, key, value, where, example)
    if isinstance(value, str) and kind is not str:
        return from_text(kind, key, value, where, example)
    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        if len(args) == 2 and args[1] is Ellipsis:
            if not isinstance(value, list | tuple):
                raise SettingError(f"{key} ({where}) must be a list, not {value!r}")
            return tuple(_typed(key, v, args[0], where) for v in value)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise SettingError(f"{key} ({where}) must be a list of {len(args)} values, not {value!r}")
        return tuple(
            _scalar(v, a, key, where) if isinstance(v, str) else _typed(key, v, a, where)
            for v, a in zip(value, args, strict=True)
        )
    if kind is dict or origin is dict:
        if not isinstance(value, dict):
            raise SettingError(f"{key} ({where}) must be a table/object, not {value!r}")
        return value
    return _typed(key, value, kind, where)


def parse_items(cls: type, items: typing.Iterable[str], flag: str, what: str | None = None) -> dict:
    """``["lr=1e-3", "info_keys=a,b"]`` given to ``flag`` -> ``{"lr": 0.001, "info_keys": ("a", "b")}``,
    typed by ``cls``'s fields. ``what`` names the settings in the unknown-key error."""
    hints = field_types(cls)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise SettingError(f"{flag} {item!r} is not KEY=VALUE: write e.g. {flag} {next(iter(hints))}=...")
        if key not in hints:
            raise SettingError(
                f"unknown {what or cls.__name__} key {key!r} ({flag} {item}): valid keys are "
                f"{', '.join(sorted(hints))}"
            )
        example = defaults.get(key)
        out[key] = from_text(hints[key], key, text, f"{flag} {item}", example)
    return out
