"""The policy interface every baseline (scripted or learned) implements.

A policy sees what the env returns (`obs`, `info`) and returns an action in [-1, 1]^2
(linear, angular). Anything beyond the robot's own observations is privileged and must be asked for
in `requires`:
- "target_pose": the env is built with `privileged=True` (every human's last poses, the target pose);
- "map": the policy gets a `MapView` (the house's navigation grid, geodesic planner and the episode's
  start pose), i.e. privileged map knowledge a real robot would need to build itself.
The evaluation harness reads `requires` / `obs_mode` / `comm_mode` / `privileged` from the policy
**instance** (a learned policy reads them from its checkpoint) and builds the env to match, so it treats
every policy alike.

One episode protocol for every policy: `reset(seed, map_view)` after the env's reset (the seed is the
episode's reset seed, for policies that draw random numbers; `map_view` is a `MapView` when `requires`
holds "map", else None), then `act(obs, info) -> (2,) action in [-1, 1]` each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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


class Policy:
    """Class attributes are defaults: the harness reads the instance's (a learned policy sets its own)."""

    #: Privileged inputs this policy needs ("target_pose", "map").
    requires: frozenset[str] = frozenset()
    #: Observation and communication modes the env must be built with.
    obs_mode: str = "state"
    comm_mode: str = "structured"
    #: Language mode: the verbaliser the policy expects (None: the env's default voice).
    verbaliser: str | None = None
    #: Where a learned policy came from (path, sha256, recipe, config; policies.load_policy sets it).
    provenance: dict | None = None

    @property
    def privileged(self) -> bool:
        """Whether the env is built with privileged=True (every human's poses, the target pose): by
        default when `requires` holds "target_pose"; a learned policy sets it from its checkpoint."""
        return getattr(self, "_privileged", "target_pose" in self.requires)

    @privileged.setter
    def privileged(self, value: bool) -> None:
        self._privileged = bool(value)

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
