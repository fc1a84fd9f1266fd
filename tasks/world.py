"""The CommNav world: one compiled house with its robot, humans, communication and sensors.

`CommNavWorld` is the engine both front ends drive: the dm_control composer task
(`tasks.composer_task`) calls it from its hooks, the gymnasium env (`tasks.env`) calls the same
hooks. It holds no API concerns (spaces, modes, rewards); it only advances the state by one control
step and measures what `evaluate()` needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
from dm_control import mjcf

from commnav.scenes import config as scene_cfg
from commnav.scenes.geodesic import GeodesicService
from commnav.tasks import comm as comm_lib
from commnav.tasks import metrics as metrics_lib
from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle
from commnav.tasks.humans import HumanCrowd
from commnav.tasks.sensors import SENSOR_MASK, STRUCTURE_MASK

#: Slack (m) of the "no human can touch the robot this step" bound (`CommNavWorld._contact_reach`): the
#: robot moves at most max_linear_per_step (1/12 m) in a step; the rest is margin.
_REACH_SLACK = 0.5


@dataclass
class Episode:
    """Everything that fixes an episode (docs/TASK.md §2.4): every method is scored on identical episodes."""

    episode_id: str
    scene: str
    robot_start: tuple[float, float, float]  # x, y, yaw
    human_starts: list[tuple[float, float, float]]
    target_index: int
    ignore_robot: list[bool]
    human_seed: int
    extras: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict) -> Episode:
        missing = [
            k
            for k in (
                "episode_id",
                "scene",
                "robot_start",
                "human_starts",
                "target_index",
                "ignore_robot",
                "human_seed",
            )
            if k not in d
        ]
        if missing:
            raise ValueError(f"episode dict lacks {missing}: build episodes with `commnav episodes build`")
        return cls(
            episode_id=str(d["episode_id"]),
            scene=str(d["scene"]),
            robot_start=tuple(float(v) for v in d["robot_start"]),
            human_starts=[tuple(float(v) for v in h) for h in d["human_starts"]],
            target_index=int(d["target_index"]),
            ignore_robot=[bool(b) for b in d["ignore_robot"]],
            human_seed=int(d["human_seed"]),
            extras=dict(d.get("extras", {})),
        )

    def to_dict(self) -> dict:
        return {
            "episode_id": self.episode_id,
            "scene": self.scene,
            "robot_start": [round(v, 6) for v in self.robot_start],
            "human_starts": [[round(v, 6) for v in h] for h in self.human_starts],
            "target_index": self.target_index,
            "ignore_robot": list(self.ignore_robot),
            "human_seed": self.human_seed,
            "extras": self.extras,
        }


class CommNavWorld:
    """Simulation state of one house. Built once per compiled model, reset once per episode."""

    def __init__(
        self,
        physics: mjcf.Physics,
        scene,
        robot,
        humans,
        cfg: TaskConfig,
        geodesic: GeodesicService | None = None,
        comm_enabled: bool = True,
    ):
        self.physics = physics
        self.scene = scene
        self.cfg = cfg
        self.model: mujoco.MjModel = physics.model.ptr
        self.data: mujoco.MjData = physics.data.ptr
        self.num_humans = len(humans)
        #: comm_mode "none": bystanders do not answer (the target is still identified by the trigger).
        self.comm_enabled = comm_enabled
        self.geodesic = geodesic or GeodesicService(scene.navgrid)
        self.crowd = HumanCrowd(scene.navgrid, self.geodesic, scene.boxes, cfg)
        self._index_model(robot, humans)
        self.trigger = comm_lib.QueryTrigger(self.num_humans, cfg)
        self.comm: comm_lib.CommState | None = None
        self.episode: Episode | None = None

    # --- model indexing (once) ------------------------------------------------------------------
    def _index_model(self, robot, humans) -> None:
        m, p = self.model, self.physics
        joints = p.bind(robot.joints)
        self.qpos_adr = np.array(joints.qposadr, dtype=int).ravel()
        self.dof_adr = np.array(joints.dofadr, dtype=int).ravel()
        self.act_ids = np.array(p.bind(robot.actuators).element_id, dtype=int).ravel()
        self.robot_body = int(p.bind(robot.base_body).element_id)
        self.camera_name = robot.camera.full_identifier
        frames = [mjcf.get_attachment_frame(h.mjcf_model) for h in humans]
        # (PyMJCF's bind() cannot look up an attachment frame marked mocap: use the compiled names.)
        self.human_bodies = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f.full_identifier) for f in frames], dtype=int
        )
        self.human_mocap = np.array([m.body_mocapid[b] for b in self.human_bodies], dtype=int)
        robot_frame = int(p.bind(mjcf.get_attachment_frame(robot.mjcf_model)).element_id)
        # Map every body to the human (or robot) whose subtree holds it.
        owner = np.full(m.nbody, -1, dtype=int)
        for k, b in enumerate(self.human_bodies):
            owner[b] = k
        robot_bodies = np.zeros(m.nbody, dtype=bool)
        robot_bodies[robot_frame] = True
        for b in range(1, m.nbody):  # parents precede children in MuJoCo's body order
            parent = m.body_parentid[b]
            if owner[b] < 0 and owner[parent] >= 0:
                owner[b] = owner[parent]
            robot_bodies[b] |= robot_bodies[parent]
        self.geom_human = owner[m.geom_bodyid]  # -1 when the geom is not a human's
        self.geom_is_robot = robot_bodies[m.geom_bodyid]
        self.geom_is_structure = m.geom_group == scene_cfg.GROUP_STRUCTURE
        # The same tables as Python lists for `scan_contacts`, which runs up to 6 times a step while the
        # robot touches anything (a wall it drives along, the floor): a loop over the 1-4 contacts on
        # lists costs ~1 us, numpy's fancy indexing ~8 us.
        self._geom_is_robot_list = self.geom_is_robot.tolist()
        self._geom_human_list = self.geom_human.tolist()
        self._geom_is_structure_list = self.geom_is_structure.tolist()
        self.human_body_ids = [int(b) for b in self.human_bodies]
        self._ray_pnt, self._ray_vec = np.zeros(3), np.zeros(3)  # `_line_of_sight`'s mj_ray arguments
        self._ray_geom = np.zeros(1, dtype=np.int32)  # `target_in_view`'s hit geom
        self._half_fov = math.radians(self.cfg.depth_hfov_deg) / 2.0
        self._mocap_pos = np.zeros((len(humans), 3))
        self._mocap_quat = np.zeros((len(humans), 4))
        self._half_yaw = np.zeros(len(humans))
        # Per-step hot paths use plain ints and persistent views of MjData's buffers (they survive
        # mj_resetData): numpy fancy indexing costs more than the reads and writes themselves.
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._iqx, self._iqy, self._iqyaw = (int(i) for i in self.qpos_adr)
        self._ivx, self._ivy, self._ivyaw = (int(i) for i in self.dof_adr)
        self._iax, self._iay, self._iaw = (int(i) for i in self.act_ids)
        mocap = [int(i) for i in self.human_mocap]
        # Humans' mocap rows as a slice when contiguous (always, for bodies added in order).
        first = mocap[0] if mocap else 0
        self._mocap_rows = (
            slice(first, first + len(mocap))
            if mocap == list(range(first, first + len(mocap)))
            else self.human_mocap
        )
        # With a slice, persistent views of the humans' mocap rows (a plain copy each step, without
        # MjData's property lookups and a fancy-index assignment); else None (fancy indexing).
        contiguous = isinstance(self._mocap_rows, slice)
        self._mocap_pos_rows = d.mocap_pos[self._mocap_rows] if contiguous else None
        self._mocap_quat_rows = d.mocap_quat[self._mocap_rows] if contiguous else None
        self._substeps = self.cfg.physics_substeps
        self._physics_dt = float(self.model.opt.timestep)
        self._yaw_next = 0.0
        self._linear_scale = (float(self.cfg.max_linear_per_step), float(self.cfg.control_timestep))
        self._angular_scale = (float(self.cfg.max_angular_per_step), float(self.cfg.control_timestep))
        self._reach = self._contact_reach()
        self._humans_far: bool | None = None

    def _contact_reach(self) -> float:
        """A horizontal robot-human distance (m, from the robot's base body to a human's mocap position)
        beyond which no robot geom can touch that human's geoms during one control step.

        Each side's horizontal reach: the farthest corner of any colliding geom's bounding box
        (`geom_aabb`, which holds the geom) from its body's origin, plus the geom margin; the robot only
        yaws and the humans' mocap bodies only yaw, so these reaches hold at every pose (checked at two
        poses: a model where they do not gets `math.inf`, never skip). Contacts need the geometries
        within a margin, so none can exist beyond the two reaches plus `_REACH_SLACK` (the robot's
        motion within a step). Explicit contact pairs (own margins) also get `math.inf`."""
        m = self.model
        if m.npair:
            return math.inf
        collides = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        probe = mujoco.MjData(m)  # a scratch state: the episode's MjData is left alone
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)

        def reach(geoms, body) -> float:
            mujoco.mj_kinematics(m, probe)
            r = 0.0
            for g in geoms:
                if collides[g]:
                    box = m.geom_aabb[g]
                    corners = (
                        probe.geom_xpos[g] + (box[:3] + signs * box[3:]) @ probe.geom_xmat[g].reshape(3, 3).T
                    )
                    offset = float(np.hypot(*(corners[:, :2] - probe.xpos[body, :2]).T).max())
                    r = max(r, offset + float(m.geom_margin[g]))
            return r

        def both(pose: tuple[float, float, float]) -> float:
            probe.qpos[self.qpos_adr] = pose
            half = 0.5 * pose[2]
            probe.mocap_quat[self.human_mocap] = (math.cos(half), 0.0, 0.0, math.sin(half))
            robot = reach(np.flatnonzero(self.geom_is_robot), self.robot_body)
            humans = [
                reach(np.flatnonzero(self.geom_human == k), b) for k, b in enumerate(self.human_body_ids)
            ]
            return robot + max(humans, default=0.0)

        bound = both((0.0, 0.0, 0.0))
        if abs(both((1.7, -2.3, 1.1)) - bound) > 1e-9:
            return math.inf  # some geom does not turn rigidly about its body's vertical axis
        return bound + _REACH_SLACK

    def _no_human_in_reach(self) -> bool:
        """True when no human can touch the robot during this control step (see `_contact_reach`)."""
        far = self._humans_far
        if far is None:
            rx, ry = self.data.xpos[self.robot_body, :2].tolist()
            reach = self._reach
            far = self._humans_far = all(
                math.hypot(hx - rx, hy - ry) > reach for hx, hy in self.crowd.positions.tolist()
            )
        return far

    # --- state accessors ----------------------------------------------------------------------
    @property
    def robot_pose(self) -> np.ndarray:
        return np.array(self.robot_pose_tuple())

    def robot_pose_tuple(self) -> tuple[float, float, float]:
        """(x, y, yaw wrapped to [-pi, pi)) as floats: what `robot_pose` holds, without an array."""
        q = self._qpos
        return float(q[self._iqx]), float(q[self._iqy]), wrap_angle(float(q[self._iqyaw]))

    @property
    def robot_velocity(self) -> np.ndarray:
        return np.array([self._qvel[self._ivx], self._qvel[self._ivy]])

    @property
    def human_history(self) -> np.ndarray:
        """(N, privileged_history, 3) world poses (x, y, yaw), oldest first (a ring buffer inside)."""
        h = self._history_head
        return np.concatenate((self._history[:, h + 1 :], self._history[:, : h + 1]), axis=1)

    @property
    def human_positions(self) -> np.ndarray:
        return self.crowd.positions

    @property
    def target_xy(self) -> np.ndarray:
        return self.crowd.positions[self.episode.target_index]

    # --- episode lifecycle ----------------------------------------------------------------------
    def reset(self, episode: Episode) -> None:
        if len(episode.human_starts) != self.num_humans:
            raise ValueError(
                f"episode {episode.episode_id} has {len(episode.human_starts)} humans but the task was "
                f"built for {self.num_humans}: pass num_humans={len(episode.human_starts)}"
            )
        self.episode = episode
        m, d, cfg = self.model, self.data, self.cfg
        mujoco.mj_resetData(m, d)
        x, y, yaw = episode.robot_start
        d.qpos[self.qpos_adr] = (x, y, yaw)
        starts = np.array(episode.human_starts, dtype=float)
        self.crowd.reset(
            starts[:, :2],
            starts[:, 2],
            np.random.default_rng(episode.human_seed),
            np.array(episode.ignore_robot, dtype=bool),
        )
        self._write_mocap()
        mujoco.mj_forward(m, d)

        self.step_count = 0
        self.comm = comm_lib.CommState(self.num_humans, episode.target_index, cfg)
        self.comm.reset(self._human_xyz(), self.crowd.yaws)
        self.trigger.reset()
        self.identified = False
        self.last_message: comm_lib.Message | None = None
        self.last_message_step = -1
        self.last_message_robot_pose = None
        self.new_message = False
        self.new_queries = 0
        self.messages_received = 0
        self.prev_action = np.zeros(2, dtype=np.float32)
        self._command = (0.0, 0.0)
        self.wall_contact_prev = False
        self.step_wall_contact = False
        self.new_wall_collision = False
        self.collided_human = -1
        self.start_field = self.geodesic.distances_from(np.array([x, y]))
        self._start_xy = np.array([x, y])
        history = np.concatenate([starts[:, :2], starts[:, 2:3]], axis=1)
        self._history = np.repeat(history[:, None, :], cfg.privileged_history, axis=1)
        self._history_head = cfg.privileged_history - 1  # slot of the newest pose
        self.last_comm_error: float | None = None

    # --- one control step ------------------------------------------------------------------------
    # THE step path. `step()` is what the gymnasium env and the bench call; composer.Environment calls
    # the very same pieces through the task's hooks (before_step -> begin_step, before_substep /
    # physics.step() / after_substep -> one `substep`, after_step -> end_step), with its Physics set
    # to plain mj_step (`CommNavTask.after_compile` turns dm_control's legacy stepping off). So both
    # front ends run the same MuJoCo calls in the same order (tests/test_frontends.py checks it).
    def step(self, action: np.ndarray) -> None:
        """Advance one control step: the action, the humans, the physics, then everything after."""
        self.begin_step(action)
        self.run_physics()
        self.end_step()

    def begin_step(self, action: np.ndarray) -> None:
        """Take the action and move the humans (composer: `before_step`)."""
        self.apply_action(action)
        self.move_humans()

    def apply_action(self, action: np.ndarray) -> None:
        """Clip (linear, angular) to [-1, 1] and scale it to the base velocity held during the step."""
        a0, a1 = np.asarray(action, dtype=np.float64).reshape(2).tolist()
        # Same values as np.clip (NaN stays NaN), on plain floats.
        a0, a1 = min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError(f"action {action!r} is not finite: the policy produced NaN/inf")
        (lin, dt), (ang, _) = self._linear_scale, self._angular_scale
        self._command = (a0 * lin / dt, a1 * ang / dt)
        self.prev_action = np.array([a0, a1], dtype=np.float32)
        self.step_wall_contact = False
        self.collided_human = -1
        self._humans_far = None  # decided at the first contact scan that needs it

    def set_base_velocity(self) -> None:
        """Set the base's joint velocities to the command, in the world frame (composer: `before_substep`).

        Kinematic base, as Habitat's base-velocity action: a full command moves exactly 1/12 m or rad
        per control step from any previous velocity (docs/TASK.md §3; a velocity servo lagged: 0.048 m in
        the first step from rest). Setting qvel before every mj_step, rather than teleporting qpos, keeps
        MuJoCo's contact solver in the loop: with no contact nothing accelerates the planar joints (no
        gravity along them) and mj_step integrates the commanded velocity exactly; against a wall the
        frictionless contact (condim 1) removes only the normal part, so the robot stops and slides
        along it, and robot-human contacts are still detected. The heading is kinematic outright
        (`after_substep` rewrites it): the URDF's centre of mass is off the yaw axis, so a wall's push
        would otherwise turn the base (0.035 rad over 10 steps of sliding). The world-frame direction is
        redone every substep because the heading turns during the step (no lateral motion). The velocity
        actuators get the same targets, so they apply no force unless a contact slows the base (the
        motors then push, as a stalled base does). Turning on the spot shifts the base by ~4e-6 m per
        step: the URDF's centre of mass is 3.6 mm off the yaw axis (a bounded circle, not a drift).
        """
        v, w = self._command
        yaw = float(self._qpos[self._iqyaw])
        self._yaw_next = yaw + w * self._physics_dt  # what mj_step gives when nothing touches the base
        vx, vy = v * math.cos(yaw), v * math.sin(yaw)
        qvel, ctrl = self._qvel, self._ctrl
        qvel[self._ivx], qvel[self._ivy], qvel[self._ivyaw] = vx, vy, w
        ctrl[self._iax], ctrl[self._iay], ctrl[self._iaw] = vx, vy, w

    def move_humans(self) -> None:
        """ORCA step for the crowd, then teleport the mocap bodies (kinematic humans)."""
        x, y, _ = self.robot_pose_tuple()
        qvel = self._qvel  # the robot's velocity as the last step left it (ORCA sees current velocities)
        self.crowd.step((x, y), (float(qvel[self._ivx]), float(qvel[self._ivy])))
        self._write_mocap()

    def run_physics(self) -> None:
        """The physics substeps of one control step (composer.Environment runs the same loop).

        `set_base_velocity` and `after_substep` inlined, on local names (the loop runs 5 times a step;
        the method calls and attribute lookups cost about as much as the writes): the same arithmetic
        and the same MuJoCo calls in the same order, so both front ends stay bit-identical
        (tests/test_frontends.py)."""
        m, d, step = self.model, self.data, mujoco.mj_step
        v, w = self._command
        qpos, qvel, ctrl = self._qpos, self._qvel, self._ctrl
        iqyaw, ivx, ivy, ivyaw = self._iqyaw, self._ivx, self._ivy, self._ivyaw
        iax, iay, iaw = self._iax, self._iay, self._iaw
        turn = w * self._physics_dt
        cos, sin = math.cos, math.sin
        for _ in range(self._substeps):
            yaw = float(qpos[iqyaw])
            yaw_next = self._yaw_next = yaw + turn
            vx, vy = v * cos(yaw), v * sin(yaw)
            qvel[ivx], qvel[ivy], qvel[ivyaw] = vx, vy, w
            ctrl[iax], ctrl[iay], ctrl[iaw] = vx, vy, w
            step(m, d)
            if d.ncon:
                qpos[iqyaw] = yaw_next
                self.scan_contacts()

    def after_substep(self) -> None:
        """Hold the commanded heading and record the contacts mj_step found (composer: `after_substep`).

        mj_step leaves in `d.contact` the contacts of the state it started from; `end_step` adds those of
        the final state, so every state of the step is checked and no touch is missed."""
        if self.data.ncon:
            self._qpos[self._iqyaw] = self._yaw_next  # bit-identical to mj_step's own result without contact
            self.scan_contacts()

    def end_step(self) -> None:
        """Everything that follows the physics: communication, queries, bookkeeping (composer:
        `after_step`)."""
        # mj_step leaves body/camera poses at the start of its last substep: refresh them so rays and
        # cameras see where everything is now.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        # mj_step finds the contacts of the state it starts from, so those of the final state would show
        # only at the next step's first substep, after the humans moved (a graze could vanish): collide
        # the final state too (~4 us), so a touch counts in the step that made it.
        mujoco.mj_collision(self.model, self.data)
        if self.data.ncon:
            self.scan_contacts()
        self.step_count += 1
        self.new_wall_collision = self.step_wall_contact and not self.wall_contact_prev
        self.wall_contact_prev = self.step_wall_contact
        positions = self._human_xyz()
        yaws = self.crowd.yaws
        target = self.episode.target_index
        yaw_t = yaws[target]
        heading = (math.cos(yaw_t), math.sin(yaw_t), 0.0)
        eye = scene_cfg.HUMAN_EYE_HEIGHT
        rows = positions.tolist()
        tx, ty = rows[target][0], rows[target][1]
        los = self._line_of_sight

        def human_sees_target(k: int) -> bool:
            return los(rows[k][0], rows[k][1], eye, tx, ty, eye)

        self.comm.update(positions, yaws, heading, human_sees_target)
        self._handle_queries(positions, rows)
        h = self._history_head = (self._history_head + 1) % self._history.shape[1]
        self._history[:, h, :2] = self.crowd.positions
        self._history[:, h, 2] = yaws

    def _line_of_sight(self, ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> bool:
        """`tasks.sensors.line_of_sight(model, data, a, b)` (structure only) on plain floats: the same
        `mj_ray` on the same doubles, through two preallocated vectors instead of four new arrays."""
        vx, vy, vz = bx - ax, by - ay, bz - az
        if vx == 0.0 and vy == 0.0 and vz == 0.0:  # line_of_sight's `not vec.any()`
            return True
        a, v = self._ray_pnt, self._ray_vec
        a[0], a[1], a[2] = ax, ay, az
        v[0], v[1], v[2] = vx, vy, vz
        x = mujoco.mj_ray(self.model, self.data, a, v, STRUCTURE_MASK, 1, -1, None)
        return not 0.0 <= x < 1.0

    def _handle_queries(self, positions: np.ndarray, rows: list | None = None) -> None:
        x, y, yaw = self.robot_pose_tuple()
        cam = self.cfg.camera_height
        rows = positions.tolist() if rows is None else rows
        los = self._line_of_sight

        def robot_sees(k: int) -> bool:
            return los(x, y, cam, rows[k][0], rows[k][1], cam)

        self.new_message = False
        self.new_queries = 0
        for k in self.trigger.check((x, y), yaw, positions, robot_sees):
            if k == self.episode.target_index:
                self.identified = True
                continue
            self.new_queries += 1
            if not self.comm_enabled:
                continue
            self.last_message = self.comm.message(k)
            self.last_message_step = self.step_count
            self.last_message_robot_pose = np.array([x, y, yaw])
            self.messages_received += 1
            self.new_message = True
            est = comm_lib.geometric_estimate(
                self.last_message, self.cfg.walking_speed * self.cfg.control_timestep
            )
            if est is not None:
                sx, sy, syaw = self.last_message.speaker_pose
                world = comm_lib.to_world(np.asarray(est)[None], np.array([sx, sy]), syaw)[0]
                self.last_comm_error = comm_lib.comm_error(world[:2], self.target_xy)
            else:
                self.last_comm_error = None

    # --- measurements for evaluate() -------------------------------------------------------------
    def measure(self, oracle: bool = True) -> dict:
        """The per-step quantities that reward, termination and metrics read (docs/TASK.md §8-9).

        ``oracle=False`` skips the geodesic from the robot's start to the target (`oracle_distance` is
        then NaN): the task asks for it only until the oracle minimum is known.
        """
        x, y, yaw = self.robot_pose_tuple()
        tx, ty = self.target_xy.tolist()
        ox, oy = tx - x, ty - y
        in_view = self._target_in_view(x, y, yaw, tx, ty)
        euclid = float(np.hypot(ox, oy))
        facing = float((math.cos(yaw) * ox + math.sin(yaw) * oy) / max(euclid, 1e-9))
        geodesic = self.geodesic.distance((x, y), (tx, ty))
        oracle = self.start_field((tx, ty)) if oracle else math.nan
        return {
            "geodesic": float(geodesic),
            "euclidean": euclid,
            "facing_cos": facing,
            "found": metrics_lib.found(geodesic, facing, self.cfg),
            "collided_human": int(self.collided_human),
            "collided_target": bool(self.collided_human == self.episode.target_index),
            "wall_collision": bool(self.new_wall_collision),
            "message_received": bool(self.new_message),
            "target_identified": bool(self.identified),
            "oracle_distance": oracle,
            "comm_error": self.last_comm_error if self.new_message else None,
            # The episode log (docs/TASK.md §9).
            "target_in_view": in_view,
            "message_x_h": self.last_message.x_h if self.new_message else None,
            "queries": int(self.new_queries),
            "collision_motion": self.collision_motion(k) if (k := self.collided_human) >= 0 else None,
        }

    def target_in_view(self) -> bool:
        """The robot's camera sees the target: the "humans" observation's rule (`sensors.visible_humans`:
        within the depth camera's FOV and range, the ray to its torso unblocked)."""
        x, y, yaw = self.robot_pose_tuple()
        tx, ty = self.target_xy.tolist()
        return self._target_in_view(x, y, yaw, tx, ty)

    def _target_in_view(self, x: float, y: float, yaw: float, tx: float, ty: float) -> bool:
        """`sensors.visible_humans` for the target alone, on plain floats and preallocated mj_ray
        arguments (it runs every step): the same tests on the same doubles, the same mj_ray, and the
        hit geom's human from the world's geom table (the subtree `visible_humans` walks up)."""
        cfg = self.cfg
        ez = float(cfg.camera_height)
        dx, dy, dz = tx - x, ty - y, scene_cfg.HUMAN_TORSO_HEIGHT - ez
        if math.hypot(dx, dy) > cfg.depth_max_range:
            return False
        if abs(wrap_angle(math.atan2(dy, dx) - yaw)) > self._half_fov:
            return False
        if dx == 0.0 and dy == 0.0 and dz == 0.0:  # visible_humans' `not vec.any()`
            return False
        a, v, geom = self._ray_pnt, self._ray_vec, self._ray_geom
        a[0], a[1], a[2] = x, y, ez
        v[0], v[1], v[2] = dx, dy, dz
        hit = mujoco.mj_ray(self.model, self.data, a, v, SENSOR_MASK, 1, self.robot_body, geom)
        return hit >= 0 and self._geom_human_list[int(geom[0])] == self.episode.target_index

    def collision_motion(self, k: int) -> tuple:
        """(robot xy, robot velocity, human k's xy, its velocity) at the end of the step, world frame:
        the robot's own commanded velocity (a contact may have slowed the base), the human's ORCA one."""
        x, y, yaw = self.robot_pose_tuple()
        v = self._command[0]
        robot_velocity = (v * math.cos(yaw), v * math.sin(yaw))
        return (x, y), robot_velocity, self.crowd.positions[k].tolist(), self.crowd.velocities[k].tolist()

    def path_from_start(self, xy) -> np.ndarray:
        """Geodesic path from the robot's start to ``xy`` (the oracle minimum m follows it)."""
        return self.geodesic.path(self._start_xy, np.asarray(xy, dtype=np.float64))

    # --- helpers -------------------------------------------------------------------------------------
    def _human_xyz(self) -> np.ndarray:
        p = self.crowd.positions
        out = np.zeros((len(p), 3))
        out[:, :2] = p
        return out

    def _write_mocap(self) -> None:
        # Preallocated (N, 3) / (N, 4) buffers: this runs every step and numpy's stacking helpers cost
        # more than the writes themselves.
        pos, half, half_yaw = self._mocap_pos, self._mocap_quat, self._half_yaw
        pos[:, :2] = self.crowd.positions
        np.multiply(self.crowd.yaws, 0.5, out=half_yaw)
        np.cos(half_yaw, out=half[:, 0])
        np.sin(half_yaw, out=half[:, 3])
        if self._mocap_pos_rows is not None:
            self._mocap_pos_rows[...] = pos
            self._mocap_quat_rows[...] = half
            return
        d, rows = self.data, self._mocap_rows
        d.mocap_pos[rows] = pos
        d.mocap_quat[rows] = half

    def scan_contacts(self) -> None:
        """Record robot-human and robot-wall contacts of the current physics state."""
        d = self.data
        if d.ncon == 0:
            return
        # Nothing a scan could add: a wall contact is recorded and the human is (or no human can be) too.
        # The common case is the robot driving along a wall, in contact at every substep.
        if self.step_wall_contact and (self.collided_human >= 0 or self._no_human_in_reach()):
            return
        is_robot, human_of, is_structure = (
            self._geom_is_robot_list,
            self._geom_human_list,
            self._geom_is_structure_list,
        )
        for g0, g1 in d.contact.geom.tolist():  # (MjData.contact holds exactly the ncon contacts)
            if is_robot[g0]:
                other = g1
            elif is_robot[g1]:
                other = g0
            else:
                continue
            # The first human in contact order (as before), and only if none is recorded this step.
            if self.collided_human < 0 and human_of[other] >= 0:
                self.collided_human = human_of[other]
            if is_structure[other]:
                self.step_wall_contact = True
