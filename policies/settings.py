"""One settings object per training run (:class:`TrainSettings`), its experiment file, and the resume rule.

``TrainSettings`` holds every setting of `commnav train` / `commnav finetune`: the policy and network, the
run's size (steps, envs, workers, humans), its one seed, the task constants, the DAgger and PPO options.
The run-level values own their copies inside ``DAggerArgs`` / ``PPOArgs`` (``bc_steps`` is
``dagger.steps``, ``ppo_steps`` is ``ppo.total_steps``, ``num_envs``, ``workers`` and ``seed`` are PPO's and
DAgger's): each is set in one place, and a sub-object that says otherwise is an error, never overwritten.

Sources (:func:`resolve_settings`): the defaults, an experiment file (``--config run.toml``: top-level run
keys, tables ``[net]``, ``[dagger]``, ``[ppo]``, ``[task]``), and the flags; one value given twice with two
values (a flag and the file, ``--num-envs`` and ``--ppo num_envs``) is an error naming both. The run folder
gets the resolved file, ``settings.toml``: ``commnav train --config RUN/settings.toml --out NEW`` runs the
same recipe again. ``--resume`` compares the new settings with that file and refuses any difference that
would change what is computed (:data:`RESUMABLE`). Reference: docs/TRAINING_SETTINGS.md.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from commnav import typed
from commnav.cores import resolve_workers
from commnav.fileio import atomic_write_bytes
from commnav.policies.dagger import TEACHER_CHOICES, DAggerArgs, dagger_flag
from commnav.policies.nets import POLICY_INPUTS, NetConfig
from commnav.policies.ppo import PPOArgs, ppo_flag
from commnav.tasks.comm import parse_mask
from commnav.tasks.config import TaskConfig
from commnav.typed import SettingError

__all__ = [
    "RESUMABLE",
    "SETTINGS_FILE",
    "SettingError",
    "TrainSettings",
    "read_settings_file",
    "resolve_settings",
    "resume_differences",
    "write_settings_file",
]

SETTINGS_FILE = "settings.toml"
#: The tables of an experiment file and the settings object each holds.
TABLES = {"net": NetConfig, "dagger": DAggerArgs, "ppo": PPOArgs, "task": TaskConfig}
#: Sub-object fields that are the run-level setting of the same meaning (set once, at the run level).
ALIASES = {
    "dagger.steps": "bc_steps",
    "dagger.seed": "seed",
    "ppo.total_steps": "ppo_steps",
    "ppo.num_envs": "num_envs",
    "ppo.workers": "workers",
    "ppo.seed": "seed",
}
#: Settings a --resume may change: they do not change what is computed (longer PPO, other worker
#: counts, logging, threads), by policies/ppo.py's PPOArgs.RESUMABLE_CHANGES.
RESUMABLE = frozenset(
    {"ppo_steps", "workers", "ppo.save_every", "ppo.log_window", "ppo.threads", "ppo.update_threads"}
)


@dataclass(frozen=True)
class TrainSettings:
    """Every setting of one training run (see the module doc). Build it with keywords; ``dagger`` and
    ``ppo`` are filled in from the run-level values."""

    policy: str = "ddppo"
    """ddppo | ddppo-int | sda (train); comm | comm-l too (finetune)."""
    bc_steps: int = 1_000_000
    """DAgger warm-start env steps over all ranks (0: pure PPO)."""
    ppo_steps: int = 0
    """PPO env steps after the warm start (0: DAgger only)."""
    num_envs: int = 4
    """Envs per rank (DAgger and PPO)."""
    workers: int = 2
    """Env worker processes per rank (0: one per usable CPU core)."""
    num_humans: int = 2
    """People in each episode."""
    seed: int = 0
    """The run's one seed: initial weights, DAgger's and PPO's sync points."""
    device: str = "cpu"
    """cpu | cuda."""
    scenes: str | None = None
    """Scene folder (default $COMMNAV_SCENES, else the user data folder)."""
    verbaliser: str | None = None
    """comm-l's voice (default precise)."""
    comm: str | None = None
    """The frozen COMM checkpoint of comm / comm-l (default: the shipped one)."""
    finetune_from: str | None = None
    """A trained policy checkpoint this run continues (`commnav finetune --from`)."""
    teacher: str | None = None
    """DAgger's scripted teacher (default: the policy's own, policies.dagger.TEACHERS)."""
    message_mask: str = ""
    """Message components zeroed in every training env ("x_h,x_t,x_l,x_d,x_p" masks the whole message: a
    masked-message twin); the student and the teacher both read the masked message."""
    task: dict = field(default_factory=dict)
    """Task constants (TaskConfig fields) that differ from the defaults."""
    net: NetConfig = field(default_factory=NetConfig)
    dagger: DAggerArgs | None = None
    ppo: PPOArgs | None = None

    def __post_init__(self) -> None:
        if self.policy not in POLICY_INPUTS:
            raise SettingError(
                f"unknown learned policy {self.policy!r}: choose one of {', '.join(POLICY_INPUTS)}"
            )
        if self.bc_steps < 0 or self.ppo_steps < 0 or self.bc_steps + self.ppo_steps == 0:
            raise SettingError("--bc-steps and --ppo-steps must be >= 0 and not both 0")
        if self.num_envs < 1:
            raise SettingError(f"--num-envs must be >= 1 (got {self.num_envs})")
        try:  # --workers 0: one per usable core, as in every command (recorded as the count it gave)
            object.__setattr__(self, "workers", resolve_workers(self.workers))
        except ValueError as exc:
            raise SettingError(str(exc)) from None
        if self.teacher is not None and self.teacher not in TEACHER_CHOICES:
            raise SettingError(
                f"unknown --teacher {self.teacher!r}: choose one of {', '.join(TEACHER_CHOICES)}"
            )
        try:
            parse_mask(self.message_mask)
        except ValueError as exc:
            raise SettingError(f"--message-mask: {exc}") from None
        if self.num_humans < 0:
            raise SettingError(f"--num-humans must be >= 0 (got {self.num_humans})")
        try:
            TaskConfig.from_overrides(**self.task)
        except (TypeError, ValueError) as exc:
            raise SettingError(f"bad task config: {str(exc).splitlines()[0]}") from None
        owned = {"steps": max(self.bc_steps, 1), "seed": self.seed}
        object.__setattr__(self, "dagger", _owned(self.dagger or DAggerArgs(**owned), owned, "dagger"))
        owned = {
            "total_steps": max(self.ppo_steps, 1),
            "num_envs": self.num_envs,
            "workers": self.workers,
            "seed": self.seed,
        }
        ppo = self.ppo
        if ppo is None and self.ppo_steps:
            ppo = _checked(PPOArgs, owned)
        if ppo is not None:
            ppo = _owned(ppo, owned, "ppo")
        object.__setattr__(self, "ppo", ppo)

    # --- flat view: what the experiment file holds and what --resume compares ---
    def flat(self) -> dict:
        """``{"policy": ..., "net.hidden": 128, "dagger.lr": ..., "task.sight_range": ...}`` (aliases
        left out: they are the run-level keys)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in TABLES}
        for table in ("net", "dagger", "ppo"):
            obj = getattr(self, table)
            if obj is None:
                continue
            for f in fields(obj):
                key = f"{table}.{f.name}"
                if key not in ALIASES:
                    out[key] = getattr(obj, f.name)
        for k, v in self.task.items():
            out[f"task.{k}"] = v
        return out


def _owned(obj, owned: dict, table: str):
    """``obj`` with the run-level values; a field set to another value than both them and its default
    (the caller set it explicitly) is a conflict."""
    defaults = {f.name: f.default for f in fields(obj)}
    for name, value in owned.items():
        mine = getattr(obj, name)
        if mine != value and mine != defaults[name]:
            run_key = ALIASES[f"{table}.{name}"]
            raise SettingError(
                f"{table}.{name}={mine!r} conflicts with {run_key}={value!r}: set {run_key} once "
                f"(--{run_key.replace('_', '-')})"
            )
    try:
        return replace(obj, **owned)
    except ValueError as exc:
        raise SettingError(str(exc).splitlines()[0]) from None


# --- sources ---------------------------------------------------------------------------------------------
def _types() -> dict[str, object]:
    top = {k: v for k, v in typed.field_types(TrainSettings).items() if k not in TABLES}
    out = dict(top)
    for table, cls in TABLES.items():
        for name, kind in typed.field_types(cls).items():
            out[f"{table}.{name}"] = kind
    return out


class _Given:
    """Values given so far, each with where it came from; one key given twice with two values is an
    error naming both places."""

    def __init__(self):
        self.values: dict[str, tuple[object, str]] = {}

    def add(self, key: str, value, where: str) -> None:
        key = ALIASES.get(key, key)
        if key in self.values and self.values[key][0] != value:
            first_value, first_where = self.values[key]
            raise SettingError(
                f"{where} conflicts with {first_where}: give {key} once (the same value twice is fine)"
            )
        self.values[key] = (value, where)


def file_values(path: Path | str) -> dict[str, object]:
    """An experiment file's settings as flat keys (``ppo.lr``), typed and checked key by key."""
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise SettingError(f"--config {path} is not a .toml experiment file: see docs/TRAINING_SETTINGS.md")
    if not path.is_file():
        raise SettingError(f"--config {path} not found: check the path")
    try:
        data = tomllib.loads(path.read_text())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SettingError(f"--config {path} does not parse ({exc}): fix its syntax") from None
    types = _types()
    out = {}
    for key, value in data.items():
        if key in TABLES:
            if not isinstance(value, dict):
                raise SettingError(f"{key} in {path.name} must be a table ([{key}]), not {value!r}")
            items = [(f"{key}.{k}", v) for k, v in value.items()]
        else:
            items = [(key, value)]
        for flat_key, v in items:
            if flat_key not in types:
                hint = (
                    " (task constants go under [task])" if flat_key in typed.field_types(TaskConfig) else ""
                )
                raise SettingError(
                    f"unknown training setting {flat_key!r} in {path.name}{hint}: the keys are in "
                    "docs/TRAINING_SETTINGS.md"
                )
            out[flat_key] = typed.from_value(types[flat_key], flat_key, v, f"in {path.name}")
    return out


def resolve_settings(
    config: Path | str | None = None,
    flags: dict | None = None,
    *,
    set_items=(),
    dagger_items=(),
    ppo_items=(),
    defaults: dict | None = None,
    resume_run: Path | str | None = None,
) -> TrainSettings:
    """The run's settings from an experiment file, the flags that were given (flat key -> (flag, value):
    ``{"num_envs": ("--num-envs", 8), "dagger.lr": ("--bc-lr", 1e-3)}``, value None = not given) and the
    KEY=VALUE items of ``--set`` (task), ``--dagger`` and ``--ppo``. A key given twice with two values is
    a :class:`SettingError`. ``defaults``: flat keys that differ from TrainSettings' own defaults
    (finetune's policy is comm); anything given replaces them. ``resume_run``: a run folder being resumed
    without ``config``: its settings.toml is the defaults (`--resume` alone continues the run as it was;
    a flag that differs is then checked by :func:`resume_differences`)."""
    if resume_run is not None and config is None and (Path(resume_run) / SETTINGS_FILE).is_file():
        defaults = {**(defaults or {}), **file_values(Path(resume_run) / SETTINGS_FILE)}
    given = _Given()
    if config is not None:
        for key, value in file_values(config).items():
            given.add(key, value, f"{key} = {value!r} in {Path(config).name}")
    for key, (flag, value) in (flags or {}).items():
        if value is not None:
            given.add(key, value, f"{flag} {value}")
    for flag, cls, table, items in (
        ("--set", TaskConfig, "task", set_items),
        ("--dagger", DAggerArgs, "dagger", dagger_items),
        ("--ppo", PPOArgs, "ppo", ppo_items),
    ):
        for key, value in typed.parse_items(cls, items or (), flag, f"{table} option").items():
            given.add(f"{table}.{key}", value, f"{flag} {key}={value}")
    values = {k: v for k, (v, _) in given.values.items()}
    return build_settings({**(defaults or {}), **values})


def build_settings(flat: dict) -> TrainSettings:
    """TrainSettings from flat keys (defaults for the rest)."""
    top = {k: v for k, v in flat.items() if "." not in k}
    tables: dict[str, dict] = {t: {} for t in TABLES}
    for k, v in flat.items():
        if "." in k:
            table, name = k.split(".", 1)
            tables[table][name] = v
    run_ppo = top.get("ppo_steps", TrainSettings.ppo_steps)
    if tables["ppo"] and not run_ppo:
        raise SettingError(
            f"PPO options ({', '.join(sorted(tables['ppo']))}) given with --ppo-steps 0: set --ppo-steps "
            "or drop them"
        )
    try:
        net = NetConfig(**tables["net"])
        dagger = _sub(DAggerArgs, tables["dagger"], top, {"steps": "bc_steps", "seed": "seed"})
        ppo = None
        if run_ppo:
            ppo = _sub(
                PPOArgs,
                tables["ppo"],
                top,
                {"total_steps": "ppo_steps", "num_envs": "num_envs", "workers": "workers", "seed": "seed"},
            )
    except SettingError:
        raise
    except ValueError as exc:
        raise SettingError(str(exc).splitlines()[0]) from None
    return TrainSettings(**top, task=dict(tables["task"]), net=net, dagger=dagger, ppo=ppo)


def _sub(cls, values: dict, top: dict, owned: dict):
    """A DAggerArgs / PPOArgs with the run-level values it shares already in place (its checks see
    the run's num_envs, not its own default)."""
    defaults = {f.name: f.default for f in fields(TrainSettings)}
    run = {name: top.get(run_key, defaults[run_key]) for name, run_key in owned.items()}
    if "total_steps" in run:
        run["total_steps"] = max(run["total_steps"], 1)
    if "steps" in run:
        run["steps"] = max(run["steps"], 1)
    return _checked(cls, {**values, **run})


def _checked(cls, values: dict):
    try:
        return cls(**values)
    except ValueError as exc:
        raise SettingError(str(exc).splitlines()[0]) from None


# --- the run folder's settings.toml -------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} to TOML")


def settings_toml(settings: TrainSettings) -> str:
    """The experiment file of ``settings`` (None values are left out: None is every such default)."""
    flat = settings.flat()
    lines = ["# CommNav training settings (docs/TRAINING_SETTINGS.md): commnav train --config THIS --out DIR"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in flat.items() if "." not in k and v is not None]
    for table in TABLES:
        rows = [
            (k.split(".", 1)[1], v) for k, v in flat.items() if k.startswith(f"{table}.") and v is not None
        ]
        if rows:
            lines += ["", f"[{table}]", *(f"{k} = {_toml_value(v)}" for k, v in rows)]
    return "\n".join(lines) + "\n"


def write_settings_file(run_dir: Path | str, settings: TrainSettings) -> Path:
    path = Path(run_dir) / SETTINGS_FILE
    atomic_write_bytes(path, settings_toml(settings).encode())
    return path


def read_settings_file(run_dir: Path | str) -> TrainSettings | None:
    """The settings a run folder recorded, or None for a run older than settings.toml."""
    path = Path(run_dir) / SETTINGS_FILE
    return build_settings(file_values(path)) if path.is_file() else None


def flag_of(key: str) -> str:
    """How a flat key is given on the command line: `num_envs` -> `--num-envs`, `ppo.lr` -> `--ppo lr`."""
    table, _, name = key.rpartition(".")
    if table == "dagger":
        return dagger_flag(name)
    if table == "ppo":
        return ppo_flag(name)
    if table == "task":
        return f"--set {name}"
    return {"finetune_from": "--from"}.get(name, f"--{name.replace('_', '-')}")


def resume_differences(saved: TrainSettings, new: TrainSettings) -> list[str]:
    """``["--num-envs 4 -> 8", "--ppo lr 0.00025 -> 0.001"]``: what a --resume may not change."""
    a, b = saved.flat(), new.flat()
    out = []
    for key in sorted(set(a) | set(b)):
        if key in RESUMABLE or a.get(key) == b.get(key):
            continue
        out.append(f"{flag_of(key)} {a.get(key)!r} -> {b.get(key)!r}")
    return out


def to_dict(settings: TrainSettings) -> dict:
    """Plain data (checkpoints record it)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.flat().items()}
