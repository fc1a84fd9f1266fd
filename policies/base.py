"""The policy interface every baseline (scripted or learned) implements.

A policy sees what the env returns (`obs`, `info`) and returns an action in [-1, 1]^2
(linear, angular). Each policy declares the env it needs in `env_spec` (tasks.env_spec.EnvSpec:
observation parts, comm mode, voice, privileged grants). Anything beyond the robot's own observations
is privileged and must be asked for there; an env built without a grant does not return its data:
- "target_pose": the observations `humans_history` and `target_pose` (every human's last poses, the
  target's pose);
- "map": the policy gets a `MapView` (the house's navigation grid, geodesic planner and the episode's
  start pose), i.e. privileged map knowledge a real robot would need to build itself;
- "comm_instance": `info["comm_instance"]` (each received message with the target's true position).
The evaluation harness reads `env_spec` from the policy **instance** (a learned policy reads it from its
checkpoint) and builds the env to match (tasks.env.make_env), so it treats every policy alike.
`obs_mode`, `comm_mode`, `verbaliser`, `requires` (the grants) and `privileged` (the "target_pose"
grant) read and set the spec's fields; a subclass that declares them as class attributes instead of
`env_spec` gets them folded into its `env_spec`.

One episode protocol for every policy: `reset(seed, map_view)` after the env's reset (the seed is the
episode's reset seed, for policies that draw random numbers; `map_view` is a `MapView` when `requires`
holds "map", else None), then `act(obs, info) -> (2,) action in [-1, 1]` each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from commnav.tasks.env_spec import EnvSpec, parse_privileged
from commnav.tasks.frames import to_world_xy, wrap_angle


@dataclass
class MapView:
    """Privileged map knowledge: what the 'map' requirement grants."""

    navgrid: object
    geodesic: object
    robot_start: np.ndarray  # world (x, y, yaw) of the episode's start pose

    @classmethod
    def from_env(cls, env) -> MapView:
        """The map view of a CommNav env's current episode (call after its reset)."""
        world = env.unwrapped.world
        return cls(world.scene.navgrid, world.geodesic, np.array(world.episode.robot_start))

    def robot_world_pose(self, gps_compass: np.ndarray) -> np.ndarray:
        """World pose from the gps_compass observation (pose relative to the start)."""
        dx, dy, dyaw = gps_compass
        return np.array([*to_world_xy(dx, dy, self.robot_start), wrap_angle(self.robot_start[2] + dyaw)])


#: The attributes a policy may declare instead of `env_spec` (folded into it, `Policy.__init_subclass__`).
SPEC_ATTRIBUTES = ("obs_mode", "comm_mode", "verbaliser", "requires", "privileged")


class _SpecView:
    """A Policy attribute that is a view of one EnvSpec field: reading gives `env_spec.<field>`, setting
    it replaces env_spec with the value applied (`_with_attributes`)."""

    def __init__(self, field: str, doc: str):
        self.field, self.__doc__ = field, doc

    def __set_name__(self, owner, name: str) -> None:
        self.attribute = name  # the SPEC_ATTRIBUTES name `_with_attributes` applies

    def __get__(self, policy, owner=None):
        return self if policy is None else getattr(policy.env_spec, self.field)

    def __set__(self, policy, value) -> None:
        policy.env_spec = _with_attributes(policy.env_spec, {self.attribute: value})


class Policy:
    """Class attributes are defaults: the harness reads the instance's (a learned policy sets its own)."""

    #: The env this policy needs and the privileged grants it asks for (module doc).
    env_spec: EnvSpec = EnvSpec(parts=frozenset({"state"}))
    #: Where a learned policy came from (path, sha256, recipe, config; policies.load_policy sets it).
    provenance: dict | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        declared = {k: cls.__dict__[k] for k in SPEC_ATTRIBUTES if k in cls.__dict__}
        declared = {k: v for k, v in declared.items() if not isinstance(v, property | _SpecView)}
        if declared:  # e.g. `obs_mode = "depth"` in a subclass: the same as declaring it in env_spec
            spec = cls.env_spec
            for k in declared:
                delattr(cls, k)
            cls.env_spec = _with_attributes(spec, declared)

    # The spec's fields under the names policies have always declared (read and set through env_spec).
    obs_mode = _SpecView("obs_mode", "The observation parts, as an obs_mode string.")
    comm_mode = _SpecView("comm_mode", "The message mode the policy reads.")
    verbaliser = _SpecView(
        "verbaliser",
        "Language mode: the verbaliser the policy expects (None: the env's default voice).",
    )
    requires = _SpecView(
        "privileged",
        'The privileged grants ("target_pose", "map", "comm_instance") this policy asks for.',
    )
    privileged = _SpecView(
        "privileged_obs",
        'Whether the env is built with the privileged observations (the "target_pose" grant).',
    )

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        """Start an episode (the one reset protocol, module doc). Subclasses call this first.

        `seed` None (an env auto-reset without a seed, as in a vector env): a seeded policy carries on
        with its random stream."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise TypeError(
                f"{type(self).__name__}.reset(seed, map_view) got seed={seed!r}: pass the episode's reset "
                "seed (an int, or None) first, then the MapView (or None)"
            )
        if "map" in self.requires and map_view is None:
            raise ValueError(
                f"{type(self).__name__} requires 'map': pass reset(seed, MapView.from_env(env)), not None"
            )
        self.map_view = map_view

    def act(self, obs: dict, info: dict) -> np.ndarray:
        raise NotImplementedError


def _with_attributes(spec: EnvSpec, values: dict) -> EnvSpec:
    """`spec` with SPEC_ATTRIBUTES values: obs_mode, comm_mode, verbaliser replace the spec's; requires
    sets the grants; privileged (bool) adds or drops the "target_pose" grant."""
    obs_mode = values.get("obs_mode", spec.obs_mode)
    comm_mode = values.get("comm_mode", spec.comm_mode)
    verbaliser = values.get("verbaliser", spec.verbaliser)
    # A non-language policy keeps no voice (a comm mode set after the voice would otherwise refuse it).
    verbaliser = verbaliser if comm_mode == "language" else None
    grants = parse_privileged(values["requires"]) if "requires" in values else spec.privileged
    if "privileged" in values:
        grants = grants | {"target_pose"} if values["privileged"] else grants - {"target_pose"}
    return EnvSpec.parse(obs_mode, comm_mode, grants, spec.mask, verbaliser)


def drive_towards(robot_pose: np.ndarray, goal_xy: np.ndarray, slow_radius: float = 0.5) -> np.ndarray:
    """Turn-then-drive controller: (linear, angular) in [-1, 1] heading for a world point."""
    dx, dy = goal_xy[0] - robot_pose[0], goal_xy[1] - robot_pose[1]
    bearing = wrap_angle(math.atan2(dy, dx) - robot_pose[2])
    angular = float(np.clip(bearing / (1.0 / 12.0 * 2.0), -1.0, 1.0))
    dist = math.hypot(dx, dy)
    # Drive only when roughly facing the goal, so the robot does not sweep arcs into walls.
    linear = max(0.0, math.cos(bearing)) ** 4 * min(1.0, dist / slow_radius)
    return np.array([linear, angular], dtype=np.float32)


#: Proportional gain (per metre of distance error) of the follow controller.
FOLLOW_GAIN = 3.0


def face_and_hold(rel_xy: np.ndarray, hold_distance: float, tolerance: float = 0.25) -> np.ndarray:
    """Keep a point (robot frame) straight ahead at `hold_distance`: the follow controller."""
    dist = math.hypot(rel_xy[0], rel_xy[1])
    bearing = math.atan2(rel_xy[1], rel_xy[0])
    angular = float(np.clip(bearing / (1.0 / 12.0 * 2.0), -1.0, 1.0))
    error = dist - hold_distance
    # High gain: the target walks at the robot's top speed, so any lag costs the band.
    linear = 0.0 if abs(error) < tolerance else float(np.clip(FOLLOW_GAIN * error, -1.0, 1.0))
    if linear > 0:
        linear *= max(0.0, math.cos(bearing))
    return np.array([linear, angular], dtype=np.float32)


class RandomPolicy(Policy):
    """Uniform random commands: a sanity floor."""

    def __init__(self, seed: int = 0):
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        super().reset(seed, map_view)
        if seed is not None:
            self._rng = np.random.default_rng(seed)  # each episode's draws follow from its reset seed

    def act(self, obs: dict, info: dict) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=2).astype(np.float32)


class StillPolicy(Policy):
    """Never moves: the other sanity floor (finds the target only if it walks into the band)."""

    def act(self, obs: dict, info: dict) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)


def reset_policy(policy, seed: int | None, map_view=None) -> None:
    """The one policy reset protocol, used by eval, collect and the DAgger teacher alike:
    `policy.reset(seed, map_view)` after the env's reset, with the map only for a policy whose `requires`
    holds "map". `map_view`: a MapView, or a function of no arguments that builds one (built only then)."""
    view = None
    if "map" in getattr(policy, "requires", ()) and map_view is not None:
        view = map_view() if callable(map_view) else map_view
    policy.reset(seed, view)
