"""`asker`: a scripted searcher that asks bystanders where the target went, and dodges people.

The `explorer` (policies/scripted.py) with three additions, each aimed at a measured cause of lost
episode success (docs/results/scripted-current/report.md; docs/EVALUATION.md, "Why episodes fail"):

- **Asking when lost** (the paper's selective querying; a query is standing near a person, facing it,
  docs/TASK.md §6): once the identified target has been out of view for `ASK_AFTER_LOST` steps, the
  robot walks up to a bystander it knows of (seen in the last `TRACK_MEMORY` steps) and faces it, unless
  it asked that bystander since it last left it (`reencounter_range`: the env would not answer again).
- **A belief of where the target is** (`TargetBelief`): the freshest sighting wins, the robot's own
  (last seen position carried along the tracked velocity) or a bystander's (x_l carried along x_d at
  walking speed for x_t <= `MESSAGE_MAX_AGE` steps, at most `MESSAGE_CARRY_MAX`, stopped at the first
  wall); a sighting's time is when it was made, so an old answer never replaces a newer one. While the
  target is lost the robot heads for the belief point, then sweeps around it (`SEARCH_RADIUS`: seen
  space too, the target moves).
- **Avoiding people by their velocities** (`threat`, `yield_to`, `keep_clear`): people are tracked from
  the `humans` rows (world positions differenced over steps: what a person tracker reports, no privileged
  history). A bystander whose straight walk comes within `DANGER_RADIUS` of the robot within `TTC_HORIZON`
  seconds makes the robot back straight away (drive on, from one behind) where that way is free; and the
  robot never drives towards a tracked person within `CLEARANCE` (the target excepted while followed).
  Most failed episodes end in a collision after the target was found.

`asker-masked` is the same policy with every message zeroed before it reads it (the env, the queries and
the answers are the same), so `asker` - `asker-masked` paired is the effect of the messages alone.
Grants: obs "state" (the person rows), comm "structured", privileged "map" only (no target pose, no
comm_instance).
"""

from __future__ import annotations

import math

import numpy as np

from commnav.policies.base import MapView, drive_towards, face_and_hold
from commnav.policies.scripted import ExplorerPolicy, avoid_bystanders, carry_along, nearest_free_point
from commnav.tasks.config import TaskConfig
from commnav.tasks.env_spec import COMM, GPS_COMPASS, HUMANS, TARGET_IDENTIFIED
from commnav.tasks.frames import rotate_from_frame, to_world_xy

#: Steps the identified target must be out of view before the robot goes to ask someone.
ASK_AFTER_LOST = 15
#: Distance (m) at which the robot holds in front of a bystander to ask (the trigger's range is 2 m).
ASK_DISTANCE = 1.3
#: A bystander counts as asked when closer than this (m) and within this cosine of the heading
#: (stricter than the trigger's 2 m / 0.5, so "asked" means the env's trigger fired).
ASKED_DISTANCE, ASKED_COS = 1.8, 0.6
#: A tracked person is remembered (for asking and avoiding) this many steps after it was last seen.
TRACK_MEMORY = 30
#: People out of view longer than this (steps) are no longer avoided (their predicted place drifts).
AVOID_MEMORY = 10
#: Smoothing of the tracked velocity (weight of the newest difference).
VELOCITY_SMOOTHING = 0.5
#: Time-to-collision rule: a person predicted within this centre distance (m: contact is at 0.55 m)...
DANGER_RADIUS = 0.62
#: ... within this horizon (s) ...
TTC_HORIZON = 2.5
#: ... and walking at least this fast (m/s) towards the robot is a threat.
THREAT_MIN_SPEED = 0.25
#: Centre distance (m) within which the robot never drives towards a person (contact is at 0.55 m).
CLEARANCE = 1.0
#: How far (m) along its heading the yielding robot checks for free space.
YIELD_LOOKAHEAD = 0.4
#: The own sighting is carried along the tracked velocity for at most this long (steps).
OWN_CARRY_MAX_STEPS = 30
#: Answers about a sighting older than this (steps) are ignored: the target has gone anywhere since.
MESSAGE_MAX_AGE = 100
#: A bystander's sighting is carried at most this far (m): people turn at their goals.
MESSAGE_CARRY_MAX = 2.5
#: Around a new belief point the sweep looks again at space within this radius (m), seen or not.
SEARCH_RADIUS = 3.0
#: A belief point is reached within this distance (m); then the sweep around it starts.
BELIEF_REACHED = 1.0


class PersonTracker:
    """World position and velocity of each person (row index of `humans`) from consecutive sightings."""

    def __init__(self, n: int, dt: float):
        self.dt = dt
        self.pos = np.zeros((n, 2))
        self.vel = np.zeros((n, 2))
        self.last_seen = np.full(n, -(10**9), dtype=np.int64)

    def update(self, step: int, rows: np.ndarray, robot: np.ndarray) -> None:
        for k in range(len(rows)):
            if rows[k, 0] <= 0:
                continue
            xy = to_world_xy(rows[k, 1], rows[k, 2], robot)
            gap = step - self.last_seen[k]
            if 1 <= gap <= 3:
                v = (xy - self.pos[k]) / (gap * self.dt)
                self.vel[k] = VELOCITY_SMOOTHING * v + (1 - VELOCITY_SMOOTHING) * self.vel[k]
            elif gap > 3:
                self.vel[k] = 0.0
            self.pos[k] = xy
            self.last_seen[k] = step

    def known(self, step: int) -> list[int]:
        """People seen within TRACK_MEMORY steps."""
        return [k for k in range(len(self.pos)) if step - self.last_seen[k] <= TRACK_MEMORY]

    def predicted(self, k: int, step: int) -> np.ndarray:
        """Where person k is now if it kept walking straight since it was last seen."""
        return self.pos[k] + self.vel[k] * (step - self.last_seen[k]) * self.dt


class TargetBelief:
    """Where the target is believed to be: the freshest sighting (world xy, step it was made) wins."""

    def __init__(self):
        self.point: np.ndarray | None = None
        self.seen_step = -(10**9)
        self.from_message = False
        self.reached = False

    def offer(self, point: np.ndarray, seen_step: int, from_message: bool) -> bool:
        """Take `point` if its sighting is at least as new as the held one; True when taken."""
        if seen_step < self.seen_step:
            return False
        moved = self.point is None or float(np.hypot(*(np.asarray(point) - self.point))) > BELIEF_REACHED
        self.point = np.asarray(point, dtype=np.float64)
        self.seen_step = seen_step
        self.from_message = from_message
        if moved:
            self.reached = False
        return True


def threat(rel: np.ndarray, vel: np.ndarray) -> bool:
    """Does a person at `rel` (world offset from the robot) walking at `vel` (world, m/s) come within
    DANGER_RADIUS of the (still) robot within TTC_HORIZON? Only people walking towards it count."""
    speed2 = float(vel @ vel)
    closing = -float(rel @ vel)  # > 0: walking towards the robot
    if speed2 < THREAT_MIN_SPEED**2 or closing <= 0:
        return False
    t_min = min(closing / speed2, TTC_HORIZON)
    closest = rel + vel * t_min
    return float(np.hypot(*closest)) < DANGER_RADIUS


def keep_clear(action: np.ndarray, robot: np.ndarray, people: list[np.ndarray]) -> np.ndarray:
    """No driving into a person (world xy, tracked: also just out of view) within CLEARANCE ahead or
    behind: the robot must not be the one that closes the gap."""
    action = np.array(action, dtype=np.float32)
    for xy in people:
        dx, dy = xy[0] - robot[0], xy[1] - robot[1]
        fwd = math.cos(robot[2]) * dx + math.sin(robot[2]) * dy
        dist = math.hypot(dx, dy)
        if dist >= CLEARANCE or abs(fwd) < 0.3 * dist:  # far, or beside the robot: driving does not close it
            continue
        if fwd > 0:
            action[0] = min(action[0], 0.0)
        else:
            action[0] = max(action[0], 0.0)
    return action


def yield_to(robot: np.ndarray, rel: np.ndarray, navgrid) -> np.ndarray | None:
    """Back straight away from a threatening person ahead (drive on, away, from one behind); None when
    that way is blocked."""
    heading = np.array([math.cos(robot[2]), math.sin(robot[2])])
    sign = -1.0 if float(heading @ rel) > 0 else 1.0
    ahead = robot[:2] + sign * heading * YIELD_LOOKAHEAD
    if not bool(navgrid.is_free(ahead[None])[0]):
        return None  # boxed in: standing still would only wait for the contact
    return np.array([sign, 0.0], dtype=np.float32)


class AskerPolicy(ExplorerPolicy):
    """Module doc. The explorer's sweep, identification and following, plus asking, the belief and
    evasion."""

    env_spec = ExplorerPolicy.env_spec.with_comm("structured")
    uses_messages = True
    #: The masked twin zeroes every message before reading it.
    masks_messages = False

    def __init__(self, cfg: TaskConfig | None = None):
        super().__init__(cfg)
        self.dt = self.cfg.control_timestep
        self.walk_per_step = self.cfg.walking_speed * self.cfg.control_timestep

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        super().reset(seed, map_view)
        self.step = 0
        self.tracker: PersonTracker | None = None
        self.belief = TargetBelief()
        self.lost_steps = 0
        self.asked: set[int] = set()

    # --- per-step bookkeeping --------------------------------------------------------------------------
    def _message(self, obs: dict) -> np.ndarray | None:
        msg = obs.get(COMM)
        if msg is None:
            return None
        return np.zeros_like(msg) if self.masks_messages else msg

    def _update_asked(self, rows: np.ndarray, robot: np.ndarray) -> None:
        """Who the trigger has fired for since the robot last left them (docs/TASK.md §6)."""
        for k in range(len(rows)):
            if k == self.target_index:
                continue
            if (
                rows[k, 0] > 0
                and rows[k, 3] < ASKED_DISTANCE
                and rows[k, 1] / max(rows[k, 3], 1e-6) > ASKED_COS
            ):
                self.asked.add(k)
            elif k in self.asked and self.tracker is not None:
                far = np.hypot(*(self.tracker.predicted(k, self.step) - robot[:2]))
                if far > self.cfg.reencounter_range + 0.3:
                    self.asked.discard(k)

    def _read_answer(self, msg: np.ndarray, robot: np.ndarray) -> None:
        """A new answer with x_h = 1 is a sighting x_t steps old: offer its carried position."""
        L = self.layout
        L.check(msg)
        if msg[L["valid"]][0] < 1 or int(msg[L["age"]][0]) != 0:
            return
        sx, sy, syaw = msg[L["speaker_pose"]]
        speaker = np.array([*to_world_xy(sx, sy, robot), robot[2] + syaw])
        x_t = float(msg[L["x_t"]][0])
        if msg[L["x_h"]][0] < 1 or x_t > MESSAGE_MAX_AGE:
            return
        seen_at = self._snap(to_world_xy(*msg[L["x_l"]][:2], speaker))
        heading = np.array(rotate_from_frame(*msg[L["x_d"]][:2], speaker[2]))
        carry = min(x_t * self.walk_per_step, MESSAGE_CARRY_MAX)
        f64 = np.float64
        point = carry_along(self.map_view.navgrid, np.asarray(seen_at, f64), heading, carry, dtype=f64)
        if self.belief.offer(point, self.step - int(x_t), from_message=True):
            self._search_around(self.belief.point)

    # --- the decision list ----------------------------------------------------------------------------
    def act(self, obs: dict, info: dict) -> np.ndarray:
        self.step += 1
        robot = self.map_view.robot_world_pose(obs[GPS_COMPASS])
        rows = obs[HUMANS]
        if self.tracker is None:
            self.tracker = PersonTracker(len(rows), self.dt)
        self.tracker.update(self.step, rows, robot)
        self.seen.update(robot)
        visible = [k for k in range(len(rows)) if rows[k, 0] > 0]
        if obs[TARGET_IDENTIFIED][0] > 0 and self.target_index is None:
            marked = [k for k in visible if rows[k, 4] > 0]
            if marked:
                self.target_index = marked[0]
        self._mark_checked(rows, visible)
        self._update_asked(rows, robot)
        msg = self._message(obs)
        if msg is not None:
            self._read_answer(msg, robot)
        action = self._navigate(rows, visible, robot)
        return self._safe(action, visible, robot)

    def _navigate(self, rows: np.ndarray, visible: list[int], robot: np.ndarray) -> np.ndarray:
        others = [rows[k, 1:3] for k in visible if k != self.target_index]
        target_seen = self.target_index is not None and self.target_index in visible
        if target_seen:  # follow; the sighting is the freshest belief there is
            self.lost_steps = 0
            rel = rows[self.target_index, 1:3]
            self.belief.offer(to_world_xy(*rel, robot), self.step, from_message=False)
            return avoid_bystanders(face_and_hold(rel, self.follow_distance, self.follow_tolerance), others)
        if self.target_index is not None:
            self.lost_steps += 1
            if self.lost_steps == 1:  # just lost: carry the own sighting along the tracked velocity
                self._carry_own_sighting(robot)
        unchecked = [k for k in visible if k not in self.checked and k != self.target_index]
        if unchecked and self.target_index is None:  # walk up to a person to identify / ask
            k = min(unchecked, key=lambda i: rows[i, 3])
            return self._approach(rows[k, 1:3], rows[k, 3], robot)
        ask = self._whom_to_ask()
        if ask is not None:
            if ask in visible:
                return self._approach(rows[ask, 1:3], rows[ask, 3], robot)
            self.follower.set_goal(self._snap(self.tracker.predicted(ask, self.step)), robot, tolerance=0.5)
            return avoid_bystanders(self.follower.action(robot), others)
        belief = self.belief
        if (
            belief.point is not None
            and not belief.reached
            and (self.target_index is not None or belief.from_message)
        ):
            if np.hypot(*(belief.point - robot[:2])) < BELIEF_REACHED:
                belief.reached = True  # looked there: sweep around it
            elif np.hypot(*(belief.point - robot[:2])) < self.cfg.depth_max_range and (
                self.map_view.navgrid.segment_free(robot[:2], belief.point)
            ):  # in straight sight: turn to look there first (the camera sees 5 m), then drive
                return avoid_bystanders(drive_towards(robot, belief.point), others)
            else:
                self.follower.set_goal(belief.point, robot)
                return avoid_bystanders(self.follower.action(robot), others)
        goal = self.search_goal(robot)
        if goal is None:
            return avoid_bystanders(
                drive_towards(robot, nearest_free_point(self.map_view.navgrid, robot)), others
            )
        self.follower.set_goal(goal, robot, tolerance=0.6)
        return avoid_bystanders(self.follower.action(robot), others)

    def _approach(self, rel: np.ndarray, dist: float, robot: np.ndarray) -> np.ndarray:
        if dist < ASK_DISTANCE + 1.0:
            return face_and_hold(rel, ASK_DISTANCE)
        self.follower.set_goal(to_world_xy(*rel, robot), robot, tolerance=0.5)
        return self.follower.action(robot)

    def _whom_to_ask(self) -> int | None:
        """A known, not yet asked bystander, once the identified target is lost long enough."""
        if self.target_index is None or self.lost_steps < ASK_AFTER_LOST:
            return None
        if self.belief.from_message and self.belief.seen_step > self.step - self.lost_steps:
            return None  # an answer about the target since it was lost: go and look there first
        candidates = [
            k for k in self.tracker.known(self.step) if k != self.target_index and k not in self.asked
        ]
        if not candidates:
            return None
        return min(candidates, key=lambda k: self.step - self.tracker.last_seen[k])

    def _carry_own_sighting(self, robot: np.ndarray) -> None:
        k = self.target_index
        if self.tracker is None or self.step - self.tracker.last_seen[k] > 3:
            return
        vel = self.tracker.vel[k]
        speed = float(np.hypot(*vel))
        start = np.asarray(self._snap(self.tracker.pos[k]), dtype=np.float64)
        point = carry_along(
            self.map_view.navgrid, start, vel, speed * self.dt * OWN_CARRY_MAX_STEPS, dtype=np.float64
        )
        self.belief.offer(point, int(self.tracker.last_seen[k]), from_message=False)
        self.belief.reached = False
        self._search_around(self.belief.point)

    def _search_around(self, point: np.ndarray) -> None:
        """The target moves: space seen before is worth a new look near where it is believed to be, so
        the sweep (anchored there) covers it again before going farther."""
        cells = self.seen.cells
        self.seen.seen[np.hypot(cells[:, 0] - point[0], cells[:, 1] - point[1]) < SEARCH_RADIUS] = False
        self.anchor = np.asarray(point, dtype=np.float64)

    def _safe(self, action: np.ndarray, visible: list[int], robot: np.ndarray) -> np.ndarray:
        """Override the action with an evasive step when a tracked person is about to walk into the robot."""
        worst = None
        for k in self.tracker.known(self.step):
            if k == self.target_index or self.step - self.tracker.last_seen[k] > AVOID_MEMORY:
                continue
            rel = self.tracker.predicted(k, self.step) - robot[:2]
            vel = self.tracker.vel[k]
            if threat(rel, vel):
                d = float(np.hypot(*rel))
                if worst is None or d < worst[0]:
                    worst = (d, rel, vel)
        if worst is not None:
            escape = yield_to(robot, worst[1], self.map_view.navgrid)
            action = action if escape is None else escape
        followed = self.target_index if self.target_index in visible else None
        step = self.step
        recent = [k for k in self.tracker.known(step) if step - self.tracker.last_seen[k] <= AVOID_MEMORY]
        near = [self.tracker.predicted(k, step) for k in recent if k != followed]
        return keep_clear(action, robot, near)


class AskerMaskedPolicy(AskerPolicy):
    """`asker` with every message zeroed before it is read (module doc): its masked-message twin."""

    masks_messages = True
