"""Which env a policy needs and what it may see: `EnvSpec`, one value parsed once (docs/DESIGN.md,
"EnvSpec and privileged access").

An `EnvSpec` holds the observation parts (`depth` images, the 1-D `scan`, the `state` person rows), the
comm mode, the privileged grants, the message mask and the bystanders' voice. Policies declare one
(`policies.base.Policy.env_spec`), the env is built from one (`tasks.env.make_env`), and callers that
need more than the policy reads add to it: the DAgger teacher adds the `state` rows, recordings add the
`depth` images, the collector asks for `comm_instance`. The observation keys are named here once.

Privileged grants (anything beyond the robot's own sensors and the bystanders' answers):
- "target_pose": observations `humans_history` (every human's last poses) and `target_pose`;
- "map": a `MapView` at reset (the house's navigation grid, geodesic planner, the start pose);
- "comm_instance": `info["comm_instance"]`, each received message with the target's true position.
An env built without a grant does not compute or return its data, so a policy that does not ask for it
cannot see it.

Not to be confused with gymnasium's registration `EnvSpec` (`env.spec`): the env holds this one as
`env.env_spec`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace

from commnav.tasks import comm as comm_lib
from commnav.tasks.verbalise import check_env_verbaliser

# --- observation keys ------------------------------------------------------------------------------------
DEPTH, DETECTOR = "depth", "detector"
SCAN_DEPTH, SCAN_DETECTOR = "scan_depth", "scan_detector"
HUMANS = "humans"
GPS_COMPASS, PREV_ACTION, TARGET_IDENTIFIED = "gps_compass", "prev_action", "target_identified"
COMM, COMM_META = "comm", "comm_meta"
HUMANS_HISTORY, TARGET_POSE = "humans_history", "target_pose"
#: Every mode has these.
BASE_KEYS = (GPS_COMPASS, PREV_ACTION, TARGET_IDENTIFIED)
#: Observation part -> its keys; parts in the order an obs_mode string names them.
PART_KEYS = {"depth": (DEPTH, DETECTOR), "scan": (SCAN_DEPTH, SCAN_DETECTOR), "state": (HUMANS,)}
OBS_PARTS = tuple(PART_KEYS)
#: The privileged observations ("target_pose" grant).
PRIVILEGED_OBS_KEYS = (HUMANS_HISTORY, TARGET_POSE)
#: The info key of the "comm_instance" grant.
COMM_INSTANCE = "comm_instance"

COMM_MODES = ("none", "structured", "language")
#: What each privileged grant gives (module doc).
PRIVILEGED = {
    "target_pose": "observations humans_history and target_pose",
    "map": "a MapView at reset",
    COMM_INSTANCE: "info['comm_instance'] (the received message with the target's true position)",
}
#: The env's default voice in comm_mode "language".
DEFAULT_VERBALISER = "template"


class EnvSpecError(ValueError):
    """An env spec that cannot be built: the message names the problem and the fix."""


#: Every obs_mode string: parts joined by "+" in OBS_PARTS order (any other order parses too).
OBS_MODES = ("depth", "state", "depth+state", "scan", "scan+state", "depth+scan+state", "depth+scan")


@dataclass(frozen=True)
class EnvSpec:
    """Observation parts, comm mode, privileged grants, message mask, voice (module doc). Frozen: derive
    new specs with `with_parts` / `with_privileged` / `with_comm`."""

    parts: frozenset[str] = frozenset({"depth"})
    comm_mode: str = "structured"
    privileged: frozenset[str] = frozenset()
    mask: frozenset[str] = frozenset()
    #: comm_mode "language": the bystanders' voice (None: DEFAULT_VERBALISER).
    verbaliser: str | None = None

    def __post_init__(self) -> None:
        for name in ("parts", "privileged", "mask"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise EnvSpecError(f"EnvSpec.{name}={value!r} is a string: parse strings with EnvSpec.parse")
            object.__setattr__(self, name, frozenset(value))
        unknown = sorted(self.parts - set(OBS_PARTS))
        if unknown or not self.parts:
            raise EnvSpecError(
                f"unknown obs_mode {'+'.join(sorted(self.parts)) or repr('')!r}: choose one of "
                f"{', '.join(OBS_MODES)}"
            )
        if self.comm_mode not in COMM_MODES:
            raise EnvSpecError(f"unknown comm_mode {self.comm_mode!r}: choose one of {', '.join(COMM_MODES)}")
        unknown = sorted(self.privileged - PRIVILEGED.keys())
        if unknown:
            raise EnvSpecError(
                f"unknown privileged grant(s) {unknown}: choose from {', '.join(PRIVILEGED)} (or True for "
                "target_pose)"
            )
        try:
            object.__setattr__(self, "mask", comm_lib.parse_mask(self.mask))
        except ValueError as exc:
            raise EnvSpecError(str(exc)) from None
        if self.verbaliser is not None:
            if self.comm_mode != "language":
                raise EnvSpecError(
                    f"verbaliser={self.verbaliser!r} given with comm_mode {self.comm_mode!r}: verbalisers "
                    "speak only in comm_mode='language'"
                )
            check_env_verbaliser(self.verbaliser)

    # --- parsing (the strings used on the command line, in checkpoints and results) --------------------
    @classmethod
    def parse(
        cls,
        obs_mode: str = "depth",
        comm_mode: str = "structured",
        privileged: bool | str | Iterable[str] = False,
        mask: str | Iterable[str] = "",
        verbaliser: str | None = None,
    ) -> EnvSpec:
        """From the option strings: obs_mode "depth+state", privileged True ("target_pose"), a grant name or
        names, mask "x_h,x_p20" (or names)."""
        if not isinstance(obs_mode, str):
            raise EnvSpecError(f"obs_mode must be a string such as 'depth+state' (got {obs_mode!r})")
        parts = obs_mode.split("+")
        if len(set(parts)) != len(parts) or any(p not in OBS_PARTS for p in parts):
            raise EnvSpecError(f"unknown obs_mode {obs_mode!r}: choose one of {', '.join(OBS_MODES)}")
        return cls(
            parts=frozenset(parts),
            comm_mode=comm_mode,
            privileged=parse_privileged(privileged),
            mask=frozenset(mask.split(",")) if isinstance(mask, str) else mask,  # checked in __post_init__
            verbaliser=verbaliser,
        )

    # --- what it says -------------------------------------------------------------------------------------
    @property
    def obs_mode(self) -> str:
        """The canonical obs_mode string ("depth+scan+state" order)."""
        return "+".join(p for p in OBS_PARTS if p in self.parts)

    def has(self, part: str) -> bool:
        """Whether the observation part ("depth", "scan", "state") is in."""
        if part not in OBS_PARTS:
            raise EnvSpecError(f"unknown observation part {part!r}: choose one of {', '.join(OBS_PARTS)}")
        return part in self.parts

    def grants(self, name: str) -> bool:
        """Whether the privileged grant `name` (PRIVILEGED) is given."""
        if name not in PRIVILEGED:
            raise EnvSpecError(f"unknown privileged grant {name!r}: choose one of {', '.join(PRIVILEGED)}")
        return name in self.privileged

    @property
    def privileged_obs(self) -> bool:
        """The privileged observations (humans_history, target_pose): the env's old `privileged=True`."""
        return "target_pose" in self.privileged

    @property
    def voice(self) -> str:
        """The verbaliser the env speaks with in language mode."""
        return self.verbaliser or DEFAULT_VERBALISER

    def observation_keys(self) -> tuple[str, ...]:
        """The keys of the env's observations, in the order the env returns them."""
        keys = [k for p in OBS_PARTS if p in self.parts for k in PART_KEYS[p]]
        keys += BASE_KEYS
        if self.comm_mode != "none":
            keys.append(COMM)
        if self.comm_mode == "language":
            keys.append(COMM_META)
        if self.privileged_obs:
            keys += PRIVILEGED_OBS_KEYS
        return tuple(keys)

    # --- derived specs --------------------------------------------------------------------------------------
    def with_parts(self, *parts: str) -> EnvSpec:
        """This spec with the observation `parts` added (the teacher's "state", a recording's "depth")."""
        return replace(self, parts=self.parts | frozenset(parts))

    def with_privileged(self, *grants: str) -> EnvSpec:
        """This spec with the privileged `grants` added (e.g. the collector's "comm_instance")."""
        return replace(self, privileged=self.privileged | frozenset(grants))

    def with_comm(self, comm_mode: str, mask: Iterable[str] = (), verbaliser: str | None = None) -> EnvSpec:
        """This spec with another comm mode, mask and voice (an evaluation's comm settings)."""
        return replace(self, comm_mode=comm_mode, mask=frozenset(mask), verbaliser=verbaliser)

    def to_dict(self) -> dict:
        """JSON form (lists sorted): what results and logs record."""
        return {
            "obs_mode": self.obs_mode,
            "comm_mode": self.comm_mode,
            "privileged": sorted(self.privileged),
            "mask": sorted(self.mask),
            "verbaliser": self.verbaliser,
        }


def parse_privileged(value: bool | str | Iterable[str] | None) -> frozenset[str]:
    """privileged=True/False (the env's old flag: the privileged observations) or grant name(s)."""
    if value is None or value is False:
        return frozenset()
    if value is True:
        return frozenset({"target_pose"})
    if isinstance(value, str):
        return frozenset(n.strip() for n in value.split(",") if n.strip())
    return frozenset(value)


def resolve_env_spec(
    env_spec: EnvSpec | None = None, default_comm_mode: str = "structured", **options
) -> EnvSpec:
    """The spec of a constructor that takes either `env_spec` or the option strings (obs_mode, comm_mode,
    privileged, mask, verbaliser; None = not given) of EnvSpec.parse: one or the other, never both."""
    given = {k: v for k, v in options.items() if v is not None}
    if env_spec is not None:
        if given:
            raise EnvSpecError(
                f"env_spec given with {', '.join(sorted(given))}: give one, e.g. put them in the spec "
                "(EnvSpec.parse(...) or env_spec.with_parts(...))"
            )
        if not isinstance(env_spec, EnvSpec):
            raise EnvSpecError(f"env_spec must be a tasks.env_spec.EnvSpec (got {type(env_spec).__name__})")
        return env_spec
    given.setdefault("comm_mode", default_comm_mode)
    return EnvSpec.parse(**given)


__all__ = [
    "BASE_KEYS",
    "COMM",
    "COMM_INSTANCE",
    "COMM_META",
    "COMM_MODES",
    "DEPTH",
    "DETECTOR",
    "GPS_COMPASS",
    "HUMANS",
    "HUMANS_HISTORY",
    "OBS_MODES",
    "OBS_PARTS",
    "PART_KEYS",
    "PREV_ACTION",
    "PRIVILEGED",
    "PRIVILEGED_OBS_KEYS",
    "SCAN_DEPTH",
    "SCAN_DETECTOR",
    "TARGET_IDENTIFIED",
    "TARGET_POSE",
    "EnvSpec",
    "EnvSpecError",
    "parse_privileged",
    "resolve_env_spec",
]
