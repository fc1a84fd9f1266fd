"""Communication state S, sighting, the query trigger and the message encoding (docs/TASK.md §5-6).

Pure numpy: anything that needs the simulator (line of sight) is passed in as a callable, so every
rule here can be unit-tested on scripted trajectories.

Frames: an agent's egocentric frame has its origin at the agent's ground position, +x along its
heading, +y to its left, +z up. World z is kept as is (the floor is z = 0). ``CommState`` stores
everything in WORLD coordinates and re-expresses it in the speaker's frame only when a message is
read, which is equivalent to re-expressing S every step (docs/TASK.md §5) but costs nothing per step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import facing_cos, to_egocentric, to_world, wrap_angle  # re-exported: comm's API

__all__ = [
    "FOV_EDGE_EPS",
    "MASK_NAMES",
    "CommState",
    "Message",
    "MessageLayout",
    "QueryTrigger",
    "apply_mask",
    "comm_error",
    "encode_message",
    "facing_cos",
    "geometric_estimate",
    "kept_path",
    "message_layout",
    "parse_mask",
    "path_keep",
    "to_egocentric",
    "to_world",
    "wrap_angle",
]

#: Numerical slack for the inclusive "within +-FOV" edge (cos of exactly 90 deg is 6e-17, not 0); public
#: for the crowd-only simulator (tasks.comm_sampled), which compiles the same rule.
FOV_EDGE_EPS = 1e-9


# --- the message ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Message:
    """One answer S of a speaker, all spatial fields in the speaker's frame at ``step``.

    x_h: 1 if the speaker has seen the target this episode, else 0. x_t: steps since the last
    sighting (0 while seeing it or if never seen). x_l (3,): target position at the last sighting.
    x_d (3,): target unit heading at the last sighting. x_p (path_length, 3): the speaker's own last
    positions, oldest first. x_l and x_d are zeros when x_h == 0. ``speaker_pose`` is the speaker's
    world (x, y, yaw) at ``step``. ``masked`` names the components zeroed by :func:`apply_mask`, so a
    verbaliser can leave them out rather than verbalise zeros. Arrays are read-only.
    """

    speaker: int
    step: int
    speaker_pose: tuple[float, float, float]
    x_h: int
    x_t: int
    x_l: np.ndarray
    x_d: np.ndarray
    x_p: np.ndarray
    masked: frozenset[str] = frozenset()

    def to_world(self, points_speaker) -> np.ndarray:
        """Speaker-frame points (..., 3) -> world, with the speaker pose at message time."""
        x, y, yaw = self.speaker_pose
        return to_world(points_speaker, (x, y), yaw)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# --- communication state S -------------------------------------------------------------------------
class CommState:
    """S = (x_h, x_t, x_l, x_d, x_p) for every human except the target (docs/TASK.md §5, paper Sec. III-B).

    Call :meth:`reset` at episode start and :meth:`update` once per env step after the humans moved.
    """

    def __init__(self, num_humans: int, target_index: int, cfg: TaskConfig):
        if num_humans < 1:
            raise ValueError(f"num_humans must be >= 1 (got {num_humans})")
        if not 0 <= target_index < num_humans:
            raise ValueError(f"target_index {target_index} out of range: use 0..{num_humans - 1}")
        if cfg.path_length < 1:
            raise ValueError(f"cfg.path_length must be >= 1 (got {cfg.path_length})")
        self.num_humans = num_humans
        self.target_index = target_index
        self.cfg = cfg
        self._speakers = tuple(i for i in range(num_humans) if i != target_index)
        self._range2 = cfg.sight_range**2
        self._cos_fov = math.cos(math.radians(cfg.sight_half_fov_deg))
        n, length = num_humans, cfg.path_length
        # Ring buffer of world positions; _head is the slot of the newest entry (shared by all rows), so
        # the speakers' current positions are _path[:, _head]. Per-step state is plain Python (lists of
        # floats): per-element numpy writes cost more than the rules themselves.
        self._path = np.zeros((n, length, 3))
        self._head = length - 1
        self._yaw = [0.0] * n
        self._loc = [[0.0, 0.0, 0.0]] * n  # last-seen target position, world
        self._dir = [[0.0, 0.0, 0.0]] * n  # last-seen target heading, world
        self._seen = [False] * n
        self._x_t = [0] * n
        self._step = 0
        self._ready = False

    @property
    def step(self) -> int:
        """Number of updates since the last reset."""
        return self._step

    def reset(self, positions, yaws) -> None:
        """Start an episode: nothing seen, every path padded with the start position."""
        pos, yaw = self._check(positions, yaws)
        self._path[:] = pos[:, None, :]
        self._head = self.cfg.path_length - 1
        self._yaw = yaw.tolist()
        self._loc = [[0.0, 0.0, 0.0]] * self.num_humans
        self._dir = [[0.0, 0.0, 0.0]] * self.num_humans
        self._seen = [False] * self.num_humans
        self._x_t = [0] * self.num_humans
        self._step = 0
        self._ready = True

    def update(self, positions, yaws, target_heading_world, line_of_sight: Callable[[int], bool]) -> None:
        """Advance one step with the humans' new world poses.

        ``line_of_sight(i)`` says whether the straight line from speaker i to the target is free of
        walls; it is only called for speakers whose range and FOV tests pass.
        """
        if not self._ready:
            raise RuntimeError("CommState.update called before reset: call reset(positions, yaws) first")
        pos, yaw = self._check(positions, yaws)
        self._head = (self._head + 1) % self.cfg.path_length
        self._path[:, self._head] = pos
        self._step += 1
        p = pos.tolist()
        self._yaw = yl = yaw.tolist()
        target = p[self.target_index]
        tx, ty = target[0], target[1]
        seen, x_t, range2, cos_fov = self._seen, self._x_t, self._range2, self._cos_fov
        heading = None
        for i in self._speakers:
            dx, dy = tx - p[i][0], ty - p[i][1]
            d2 = dx * dx + dy * dy
            if d2 <= range2:
                yi = yl[i]
                ahead = math.cos(yi) * dx + math.sin(yi) * dy
                if ahead >= math.sqrt(d2) * cos_fov - FOV_EDGE_EPS and line_of_sight(i):
                    if heading is None:  # a copy: the caller may reuse its array
                        heading = np.asarray(target_heading_world, dtype=np.float64).reshape(3).tolist()
                    seen[i] = True
                    x_t[i] = 0
                    self._loc[i] = target
                    self._dir[i] = heading
                    continue
            if seen[i]:
                x_t[i] += 1

    def has_seen(self, speaker: int) -> bool:
        return self._seen[self._speaker(speaker)]

    def message(self, speaker: int) -> Message:
        """The speaker's current S, expressed in its current frame."""
        i = self._speaker(speaker)
        if not self._ready:
            raise RuntimeError("CommState.message called before reset: call reset(positions, yaws) first")
        h = self._head
        origin = (float(self._path[i, h, 0]), float(self._path[i, h, 1]))
        yaw = self._yaw[i]
        path_world = np.concatenate((self._path[i, h + 1 :], self._path[i, : h + 1]))
        if self._seen[i]:
            x_l = to_egocentric(self._loc[i], origin, yaw)
            x_d = to_egocentric(self._dir[i], (0.0, 0.0), yaw)
        else:
            x_l, x_d = np.zeros(3), np.zeros(3)
        return Message(
            speaker=i,
            step=self._step,
            speaker_pose=(origin[0], origin[1], yaw),
            x_h=int(self._seen[i]),
            x_t=int(self._x_t[i]),
            x_l=_frozen(x_l),
            x_d=_frozen(x_d),
            x_p=_frozen(to_egocentric(path_world, origin, yaw)),
        )

    def _speaker(self, speaker: int) -> int:
        if speaker == self.target_index:
            raise ValueError(f"human {speaker} is the target: the target keeps no S and sends no message")
        if not 0 <= speaker < self.num_humans:
            raise ValueError(f"speaker {speaker} out of range: use 0..{self.num_humans - 1}")
        return speaker

    def _check(self, positions, yaws) -> tuple[np.ndarray, np.ndarray]:
        pos = np.asarray(positions, dtype=np.float64)
        yaw = np.asarray(yaws, dtype=np.float64)
        if pos.shape != (self.num_humans, 3) or yaw.shape != (self.num_humans,):
            raise ValueError(
                f"expected positions ({self.num_humans}, 3) and yaws ({self.num_humans},), got "
                f"{pos.shape} and {yaw.shape}: pass one row per human"
            )
        return pos, yaw


# --- query trigger -----------------------------------------------------------------------------------
class QueryTrigger:
    """Who answers the robot this step (docs/TASK.md §6): near, faced, visible, once per encounter.

    A human that answered is disarmed until the robot has been farther than
    ``cfg.reencounter_range`` from it. The env runs the same trigger on the target to identify it.
    """

    def __init__(self, num_humans: int, cfg: TaskConfig):
        if num_humans < 1:
            raise ValueError(f"num_humans must be >= 1 (got {num_humans})")
        self.num_humans = num_humans
        self.cfg = cfg
        self._armed = [True] * num_humans

    def reset(self) -> None:
        self._armed = [True] * self.num_humans

    def check(
        self, robot_xy, robot_yaw: float, human_positions, line_of_sight: Callable[[int], bool]
    ) -> list[int]:
        """Indices of humans that answer THIS step. ``human_positions`` is (N, 2) or (N, 3) world."""
        hp = np.asarray(human_positions, dtype=np.float64)
        if hp.ndim != 2 or hp.shape[0] != self.num_humans or hp.shape[1] < 2:
            raise ValueError(
                f"expected human_positions ({self.num_humans}, 2 or 3), got {hp.shape}: one row per human"
            )
        rx, ry = float(robot_xy[0]), float(robot_xy[1])
        c, s = math.cos(robot_yaw), math.sin(robot_yaw)
        cfg = self.cfg
        rearm, query_range, query_cos = cfg.reencounter_range, cfg.query_range, cfg.query_cos
        armed = self._armed
        answered = []
        for i, row in enumerate(hp.tolist()):
            dx, dy = row[0] - rx, row[1] - ry
            dist = math.hypot(dx, dy)
            if dist > rearm:
                armed[i] = True
            if not armed[i] or dist > query_range or dist == 0.0:
                continue
            if (c * dx + s * dy) / dist > query_cos and line_of_sight(i):
                armed[i] = False
                answered.append(i)
        return answered


# --- masks (paper Table II) ---------------------------------------------------------------------------
#: Mask name -> what it removes. x_pK keeps only the newest K path points.
MASK_NAMES: dict[str, str] = {
    "x_h": "zero x_h (have seen)",
    "x_t": "zero x_t (when)",
    "x_l": "zero x_l (last-seen location)",
    "x_d": "zero x_d (last-seen direction)",
    "x_p": "zero the whole path x_p",
    "x_p20": "keep only the newest 20 path points, zero the rest",
    "x_p50": "keep only the newest 50 path points, zero the rest",
}
_PATH_KEEP = {"x_p20": 20, "x_p50": 50}


def parse_mask(text: str | Iterable[str] | None) -> frozenset[str]:
    """``"x_h,x_p20"`` (or an iterable of names) -> frozenset; '' or None -> no mask."""
    if text is None:
        return frozenset()
    names = text.split(",") if isinstance(text, str) else list(text)
    out = frozenset(n.strip() for n in names if n.strip())
    unknown = sorted(out - MASK_NAMES.keys())
    if unknown:
        raise ValueError(f"unknown message mask name(s) {unknown}: valid names are {sorted(MASK_NAMES)}")
    return out


def path_keep(mask: frozenset[str], path_length: int) -> int:
    """How many of the newest path points survive ``mask`` (0 .. path_length)."""
    if "x_p" in mask:
        return 0
    keep = [_PATH_KEEP[n] for n in mask if n in _PATH_KEEP]
    return min([path_length, *keep])


def apply_mask(msg: Message, mask: frozenset[str]) -> Message:
    """A copy of ``msg`` with the masked components zeroed; ``masked`` records the names."""
    mask = parse_mask(mask)
    if not mask:
        return msg
    changes: dict = {"masked": msg.masked | mask}
    if "x_h" in mask:
        changes["x_h"] = 0
    if "x_t" in mask:
        changes["x_t"] = 0
    if "x_l" in mask:
        changes["x_l"] = _frozen(np.zeros(3))
    if "x_d" in mask:
        changes["x_d"] = _frozen(np.zeros(3))
    keep = path_keep(mask, len(msg.x_p))
    if keep < len(msg.x_p):
        x_p = np.zeros_like(msg.x_p)
        if keep:
            x_p[-keep:] = msg.x_p[-keep:]
        changes["x_p"] = _frozen(x_p)
    return dataclasses.replace(msg, **changes)


def kept_path(msg: Message) -> np.ndarray:
    """The path points that survived the message's mask (newest last); may be empty."""
    keep = path_keep(msg.masked, len(msg.x_p))
    return msg.x_p[len(msg.x_p) - keep :]


# --- observation encoding -------------------------------------------------------------------------------
class MessageLayout:
    """Fixed float32 layout of an encoded message (the ``comm`` observation).

    [valid, age, x_h, x_t, x_l(3), x_d(3), x_p(path_length*3, oldest first, row-major),
    speaker pose relative to the robot (dx, dy in the robot frame, dyaw in [-pi, pi))].
    age and x_t are raw step counts; distances in metres. Slices are attributes by name.
    The size depends on ``TaskConfig.path_length``: build it with :func:`message_layout` (cfg).
    """

    def __init__(self, path_length: int):
        if isinstance(path_length, bool) or not isinstance(path_length, int | np.integer) or path_length < 1:
            raise ValueError(f"path_length must be a whole number >= 1 (got {path_length!r})")
        self.path_length = int(path_length)
        sizes = [("valid", 1), ("age", 1), ("x_h", 1), ("x_t", 1), ("x_l", 3), ("x_d", 3)]
        sizes += [("x_p", 3 * self.path_length), ("speaker_pose", 3)]
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in sizes:
            self.slices[name] = slice(start, start + size)
            start += size
        self.dim = start

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]

    def check(self, vector) -> None:
        """Raise a clear error when an encoded message was built for another path_length."""
        n = int(np.shape(vector)[-1])
        if n != self.dim:
            other = (n - (self.dim - 3 * self.path_length)) / 3
            raise ValueError(
                f"comm vector has {n} entries but this layout (path_length {self.path_length}) has "
                f"{self.dim}"
                + (f"; it was encoded with path_length {int(other)}" if other == int(other) else "")
                + ": build the policy with the env's TaskConfig"
            )


def message_layout(cfg: TaskConfig | int) -> MessageLayout:
    """The message layout of a config (or a path length). The task, the policies and the tests all
    build it from the config in use, so the layout always follows ``cfg.path_length``."""
    return _layout(int(cfg if isinstance(cfg, int) else cfg.path_length))


@functools.lru_cache(maxsize=16)
def _layout(path_length: int) -> MessageLayout:
    return MessageLayout(path_length)


def encode_message(
    msg: Message | None,
    robot_pose,
    age_steps: int,
    mask: frozenset[str] = frozenset(),
    *,
    layout: MessageLayout,
) -> np.ndarray:
    """Encode a message for the policy (layout: :class:`MessageLayout`); None -> the zero placeholder.

    ``robot_pose`` = the robot's world (x, y, yaw) when it received the message (the env keeps it with
    the message), so the speaker pose block is "relative to the robot at the moment it spoke".
    """
    out = np.zeros(layout.dim, dtype=np.float32)
    if msg is None:
        return out
    if len(msg.x_p) != layout.path_length:
        raise ValueError(
            f"message path has {len(msg.x_p)} points but the layout expects {layout.path_length}: "
            "pass layout=message_layout(cfg) for the cfg that built the message"
        )
    msg = apply_mask(msg, mask)
    out[layout["valid"]] = 1.0
    out[layout["age"]] = age_steps
    out[layout["x_h"]] = msg.x_h
    out[layout["x_t"]] = msg.x_t
    out[layout["x_l"]] = msg.x_l
    out[layout["x_d"]] = msg.x_d
    out[layout["x_p"]] = msg.x_p.reshape(-1)
    sx, sy, syaw = msg.speaker_pose
    rx, ry, ryaw = (float(v) for v in robot_pose)
    rel = to_egocentric((sx, sy, 0.0), (rx, ry), ryaw)
    out[layout["speaker_pose"]] = (rel[0], rel[1], wrap_angle(syaw - ryaw))
    return out


# --- geometric estimate and its error -------------------------------------------------------------------
def geometric_estimate(msg: Message, walking_speed_per_step: float) -> np.ndarray | None:
    """Target's current position in the speaker frame by dead reckoning; None if x_h == 0.

    The last-seen location carried forward along the seen (unit) direction for x_t steps at
    ``walking_speed_per_step`` metres per step (cfg.walking_speed * cfg.control_timestep). A zero
    direction (masked) leaves the last-seen location. The walk is not bounded by walls or turns.
    """
    if not msg.x_h:
        return None
    d = np.asarray(msg.x_d, dtype=np.float64)
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        return np.array(msg.x_l, dtype=np.float64)
    return msg.x_l + d * (walking_speed_per_step * msg.x_t / norm)


def comm_error(estimate_world_xy, true_target_xy) -> float:
    """Ground-plane (xy) distance between an estimate and the true target position, metres."""
    return math.hypot(
        float(estimate_world_xy[0]) - float(true_target_xy[0]),
        float(estimate_world_xy[1]) - float(true_target_xy[1]),
    )
