"""What one evaluation run is: `EvalSpec`, its validation, its identity hash and per-episode seeds.

The identity (`EvalSpec.identity()`) is everything that changes the numbers an episode produces: the
policy (and its checkpoint bytes when it is a file), the episode set, the seeds, the human settings,
the communication mode and mask, the resolved task config and the library versions. Execution
settings (`workers`, `record`) are left out so a run can be resumed with a different worker count.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from commnav.fileio import file_sha256
from commnav.tasks.comm import MASK_NAMES
from commnav.tasks.config import TaskConfig
from commnav.tasks.observations import COMM_MODES
from commnav.tasks.verbalise import check_env_verbaliser

#: Components of S that can be masked at test time (paper Table II), in the paper's row order.
PAPER_MASKS = tuple(MASK_NAMES)

_DEFAULT_TASK = TaskConfig()


class EvalConfigError(ValueError):
    """A bad evaluation input, found before any episode runs. The message names the problem and the fix."""


@dataclass
class EvalSpec:
    #: Policy name or checkpoint path, passed verbatim to `policy_factory`.
    policy: str
    #: Episode dicts; each has at least "episode_id" (str) and "scene" (house name).
    episodes: list[dict]
    #: Evaluation seeds: each re-runs every episode with env/policy RNG derived from (seed, episode_id).
    seeds: list[int] = field(default_factory=lambda: [0])
    num_humans: int = _DEFAULT_TASK.num_humans
    #: Multiplier on the humans' walking speed (TaskConfig.human_speed_scale; paper Table III "Speed").
    human_speed_scale: float = _DEFAULT_TASK.human_speed_scale
    comm_mode: str = "structured"
    #: Names of S components masked at test time (paper Table II).
    mask: list[str] = field(default_factory=list)
    #: Language mode's voice (tasks.verbalise.ENV_VERBALISERS); "" = the env's default (template).
    verbaliser: str = ""
    workers: int = 1
    #: Record the first K episodes (canonical order: seed, then episode) to rerun files.
    record: int = 0
    #: TaskConfig overrides (any field except num_humans / human_speed_scale, which have their own slots).
    task: dict = field(default_factory=dict)
    #: Row name in reports; defaults to the policy.
    label: str = ""
    #: Name/version of the episode set (recorded only).
    episode_set: str = ""
    #: Where `task` came from: {"config_file": path or None, "set": ["key=value", ...]} (recorded only:
    #: the same overrides from a file or from --set are the same run).
    task_sources: dict = field(default_factory=dict)
    #: A learned policy's checkpoint file ("" for none): its bytes (sha256) are part of the identity.
    checkpoint: str = ""
    #: Houses of the scene folder left out of the episode set, name -> why (recorded only: the episodes
    #: themselves are in the identity).
    skipped_houses: dict = field(default_factory=dict)

    # --- derived ---------------------------------------------------------------------------------
    @property
    def display_label(self) -> str:
        return self.label or self.policy

    def task_config(self) -> TaskConfig:
        """The resolved TaskConfig (overrides + this run's human settings)."""
        for key in ("num_humans", "human_speed_scale"):
            if key in self.task and self.task[key] != getattr(self, key):
                raise EvalConfigError(
                    f"task override {key}={self.task[key]!r} contradicts the "
                    f"run's {key}={getattr(self, key)!r}: "
                    f"set it once, through the run's {key}"
                )
        overrides = {**self.task, "num_humans": self.num_humans, "human_speed_scale": self.human_speed_scale}
        try:
            return TaskConfig.from_overrides(**overrides)
        except (TypeError, ValueError) as exc:
            raise EvalConfigError(f"bad task config: {exc}") from None

    def env_config(self) -> dict:
        """The dict handed to `env_factory`."""
        return {
            "task": self.task_config().to_dict(),
            "comm_mode": self.comm_mode,
            "mask": list(self.mask),
            "verbaliser": self.verbaliser,
            # The env opens only these houses (another house of the folder may not host an episode).
            "houses": sorted({ep["scene"] for ep in self.episodes}),
        }

    def jobs(self) -> list[tuple[int, dict]]:
        """Every (seed, episode) pair in canonical order: seed-major, then the episode set's order."""
        return [(s, ep) for s in self.seeds for ep in self.episodes]

    def to_dict(self) -> dict:
        """Everything recorded about the run (JSON-ready)."""
        return {
            "label": self.display_label,
            "policy": self.policy,
            "episode_set": self.episode_set,
            "num_episodes": len(self.episodes),
            "episodes_hash": _sha256_json(self.episodes),
            "seeds": list(self.seeds),
            "num_humans": self.num_humans,
            "human_speed_scale": self.human_speed_scale,
            "comm_mode": self.comm_mode,
            "mask": list(self.mask),
            # Only when chosen, so runs without one keep their config hash.
            **({"verbaliser": self.verbaliser} if self.verbaliser else {}),
            **({"checkpoint": self.checkpoint} if self.checkpoint else {}),
            **({"skipped_houses": dict(self.skipped_houses)} if self.skipped_houses else {}),
            "task_overrides": dict(self.task),
            "task_sources": dict(self.task_sources),
            "workers": self.workers,
            "record": self.record,
        }

    def identity(self, versions: dict) -> dict:
        """What must match for two runs' episode rows to be interchangeable (see module doc)."""
        # The checkpoint's path is left out, its bytes are in: a moved file resumes, a retrained one does not.
        ident = {
            k: v
            for k, v in self.to_dict().items()
            if k not in ("workers", "record", "label", "task_sources", "checkpoint", "skipped_houses")
        }
        ident["task"] = _jsonable(self.task_config().to_dict())
        ident["policy_checkpoint_sha256"] = _file_sha256(self.checkpoint or self.policy)
        ident["versions"] = dict(versions)
        return ident

    def config_hash(self, versions: dict) -> str:
        return _sha256_json(self.identity(versions))

    # --- validation ------------------------------------------------------------------------------
    def validate(
        self,
        known_masks: Iterable[str] = PAPER_MASKS,
        available_scenes: Iterable[str] | Callable[[], Iterable[str]] | None = None,
    ) -> None:
        """Raise EvalConfigError on the first bad input. Cheap: builds nothing."""
        if not isinstance(self.policy, str) or not self.policy:
            raise EvalConfigError("policy is empty: give a policy name or a checkpoint path")
        self._validate_seeds()
        self._validate_episodes()
        if self.comm_mode not in COMM_MODES:
            raise EvalConfigError(
                f"unknown comm_mode {self.comm_mode!r} (--comm-mode): choose one of {', '.join(COMM_MODES)}"
            )
        known = list(known_masks)
        unknown = [m for m in self.mask if m not in known]
        if unknown:
            raise EvalConfigError(f"unknown mask name(s) {unknown}: valid names are {known}")
        if len(set(self.mask)) != len(self.mask):
            raise EvalConfigError(f"mask {self.mask} repeats a name: list each component once")
        if self.mask and self.comm_mode == "none":
            raise EvalConfigError(
                f"--mask {','.join(self.mask)} given with --comm-mode none: masks apply to messages; "
                "pick a --comm-mode or drop --mask"
            )
        if self.verbaliser:
            if self.comm_mode != "language":
                raise EvalConfigError(
                    f"--verbaliser {self.verbaliser} given with --comm-mode {self.comm_mode}: verbalisers "
                    "speak only in --comm-mode language"
                )
            try:
                check_env_verbaliser(self.verbaliser)
            except ValueError as exc:
                raise EvalConfigError(str(exc)) from None
        if not isinstance(self.workers, int) or self.workers < 1:
            raise EvalConfigError(f"workers must be an integer >= 1 (got {self.workers!r})")
        if not isinstance(self.record, int) or self.record < 0:
            raise EvalConfigError(f"--record must be an integer >= 0 (got {self.record!r})")
        if not (
            isinstance(self.human_speed_scale, int | float)
            and self.human_speed_scale > 0
            and math.isfinite(self.human_speed_scale)
        ):
            raise EvalConfigError(
                f"human_speed_scale must be a positive number (got {self.human_speed_scale!r})"
            )
        self.task_config()
        if available_scenes is not None:
            self._validate_scenes(available_scenes)

    def _validate_seeds(self) -> None:
        if not self.seeds:
            raise EvalConfigError("no evaluation seeds: run at least one (--seeds 1, the default)")
        bad = [s for s in self.seeds if not isinstance(s, int) or isinstance(s, bool) or s < 0]
        if bad:
            raise EvalConfigError(f"evaluation seeds must be non-negative integers (bad: {bad})")
        if len(set(self.seeds)) != len(self.seeds):
            raise EvalConfigError(f"seeds {self.seeds} repeat a value: each seed once")

    def _validate_episodes(self) -> None:
        if not self.episodes:
            raise EvalConfigError("the episode set is empty: pass a non-empty list of episode dicts")
        seen: set[str] = set()
        for i, ep in enumerate(self.episodes):
            if not isinstance(ep, dict):
                raise EvalConfigError(
                    f"episode #{i} is a {type(ep).__name__}, not a dict: episodes are dicts"
                )
            for key in ("episode_id", "scene"):
                if not isinstance(ep.get(key), str) or not ep[key]:
                    raise EvalConfigError(
                        f"episode #{i} has no string {key!r}: every episode needs 'episode_id' and 'scene'"
                    )
            if ep["episode_id"] in seen:
                raise EvalConfigError(f"episode_id {ep['episode_id']!r} appears twice: ids must be unique")
            seen.add(ep["episode_id"])
        try:
            json.dumps(self.episodes, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise EvalConfigError(
                f"episodes are not JSON-serialisable ({exc}): use plain lists/numbers/str"
            ) from None

    def _validate_scenes(self, available_scenes) -> None:
        names = set(available_scenes() if callable(available_scenes) else available_scenes)
        missing = sorted({ep["scene"] for ep in self.episodes} - names)
        if missing:
            shown = ", ".join(missing[:5]) + (f" (+{len(missing) - 5} more)" if len(missing) > 5 else "")
            raise EvalConfigError(
                f"the episode set needs scene(s) {shown} that the scene root lacks: build them "
                "(`commnav scenes build`) or point to the scene root they were made for"
            )


def episode_seed(seed: int, episode_id: str) -> int:
    """The env/policy reset seed for one (evaluation seed, episode): stable across runs and platforms."""
    digest = hashlib.sha256(f"commnav-eval:{seed}:{episode_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def _jsonable(obj):
    return json.loads(json.dumps(obj, sort_keys=True))


def _sha256_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _file_sha256(path: str) -> str | None:
    """Checkpoint identity: a policy given as a file path is hashed so a retrained file is a new config."""
    p = Path(path)
    return file_sha256(p) if p.is_file() else None
