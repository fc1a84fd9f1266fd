"""Policy observations (docs/TASK.md §7), built from a `CommNavWorld` for one `EnvSpec` (tasks.env_spec:
the observation parts, comm mode and privileged grants, parsed once from the mode strings; it names the
keys).

One builder serves both front ends: the gymnasium env returns `build()`'s dict, the composer task
exposes each entry as a `Generic` observable. Modes are plain strings (ManiSkill style):
- obs_mode "depth": egocentric `depth` + aligned `detector` images (Habitat style);
- obs_mode "state": no images; `humans` lists what the robot sees of each human (a perfect detector);
- obs_mode "depth+state": both;
- obs_mode "scan": the 1-D scan of the same depth image instead of the images: `scan_depth` (W,), the
  nearest normalised depth per column, and `scan_detector` (W,), the detector class per column (max over
  the column: 0 none, 1 a human, 2 the identified target); "scan+state" adds `humans`;
  "depth+scan+state" has everything (recordings of a scan policy: it acts on the scan, the recording
  shows the images); "depth+scan" both without the rows;
- comm_mode "none" | "structured" (`comm`: the S vector, docs/TASK.md §5-6) | "language" (`comm`: an
  utterance).
Every mode also has `gps_compass`, `prev_action` and `target_identified`; the "target_pose" grant
(`privileged=True`) adds `humans_history` (every human's last 20 poses) and `target_pose` (for SDA and
oracles).
"""

from __future__ import annotations

import string

import gymnasium as gym
import numpy as np

from commnav.scenes import config as scene_cfg
from commnav.tasks import comm as comm_lib
from commnav.tasks.env_spec import (
    COMM,
    COMM_META,
    COMM_MODES,
    DEPTH,
    DETECTOR,
    GPS_COMPASS,
    HUMANS,
    HUMANS_HISTORY,
    OBS_MODES,
    PREV_ACTION,
    SCAN_DEPTH,
    SCAN_DETECTOR,
    TARGET_IDENTIFIED,
    TARGET_POSE,
    EnvSpec,
    resolve_env_spec,
)
from commnav.tasks.frames import relative_pose, relative_pose_floats, rotate_to_frame
from commnav.tasks.sensors import DEPTH_BACKENDS, make_depth_sensor, visible_humans
from commnav.tasks.verbalise import make_verbaliser, message_rng

__all__ = ["COMM_MODES", "OBS_MODES", "ObservationBuilder", "check_mode"]  # the modes: tasks.env_spec's
#: Longest utterance the language channel carries (characters).
MAX_UTTERANCE_CHARS = 512
UTTERANCE_CHARSET = string.printable
#: Per-human row of the "humans" observation: visible, dx, dy (robot frame), distance, is_target.
HUMAN_ROW = 5
#: comm_meta in language mode: valid, age, speaker pose relative to the robot (dx, dy, dyaw).
COMM_META_DIM = 5


def check_mode(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}: choose one of {', '.join(allowed)}")


class ObservationBuilder:
    """The observations of one `EnvSpec` (tasks.env_spec); the option strings (obs_mode, comm_mode,
    privileged, mask, verbaliser) parse into one where no spec is given."""

    def __init__(
        self,
        world,
        env_spec: EnvSpec | None = None,
        depth_backend: str = DEPTH_BACKENDS[0],
        **options,
    ):
        spec = resolve_env_spec(env_spec, **options)
        check_mode("depth_backend", depth_backend, DEPTH_BACKENDS)
        self.world = world
        self.env_spec = spec
        self.obs_mode, self.comm_mode, self.mask = spec.obs_mode, spec.comm_mode, spec.mask
        self.privileged = spec.privileged_obs
        cfg = world.cfg
        self.wants_depth = spec.has("depth")
        self.wants_scan = spec.has("scan")
        self.wants_state = spec.has("state")
        self.depth = None
        if self.wants_depth or self.wants_scan:
            self.depth = make_depth_sensor(
                depth_backend,
                world.model,
                camera=world.camera_name,
                width=cfg.depth_width,
                height=cfg.depth_height,
                hfov_deg=cfg.depth_hfov_deg,
                max_range=cfg.depth_max_range,
                human_body_ids=world.human_body_ids,
                exclude_body=world.robot_body,
            )
        self.verbaliser = None
        if spec.comm_mode == "language":
            self.verbaliser = make_verbaliser(spec.voice, cfg=cfg)
        # (message, utterance): keyed on the message object itself, not on its step, which repeats
        # across episodes (a new episode's message at the same step must not reuse the old sentence).
        self._utterance_cache: tuple = (None, "")
        # The encoded message changes only in its age between messages: (message, encoding).
        self._comm_cache: tuple = (None, None)
        self.message_layout = comm_lib.message_layout(cfg)
        self._comm_age = self.message_layout["age"].start

    # --- spaces ---------------------------------------------------------------------------------
    def observation_space(self) -> gym.spaces.Dict:
        cfg, n = self.world.cfg, self.world.num_humans
        f32 = np.float32
        spaces: dict[str, gym.Space] = {}
        if self.wants_depth:
            shape = (cfg.depth_height, cfg.depth_width, 1)
            spaces[DEPTH] = gym.spaces.Box(0.0, 1.0, shape, f32)
            spaces[DETECTOR] = gym.spaces.Box(0, 2, shape, np.uint8)
        if self.wants_scan:
            spaces[SCAN_DEPTH] = gym.spaces.Box(0.0, 1.0, (cfg.depth_width,), f32)
            spaces[SCAN_DETECTOR] = gym.spaces.Box(0, 2, (cfg.depth_width,), np.uint8)
        if self.wants_state:
            spaces[HUMANS] = gym.spaces.Box(-np.inf, np.inf, (n, HUMAN_ROW), f32)
        spaces[GPS_COMPASS] = gym.spaces.Box(-np.inf, np.inf, (3,), f32)
        spaces[PREV_ACTION] = gym.spaces.Box(-1.0, 1.0, (2,), f32)
        spaces[TARGET_IDENTIFIED] = gym.spaces.Box(0.0, 1.0, (1,), f32)
        if self.comm_mode == "structured":
            spaces[COMM] = gym.spaces.Box(-np.inf, np.inf, (self.message_layout.dim,), f32)
        elif self.comm_mode == "language":
            spaces[COMM] = gym.spaces.Text(MAX_UTTERANCE_CHARS, min_length=0, charset=UTTERANCE_CHARSET)
            spaces[COMM_META] = gym.spaces.Box(-np.inf, np.inf, (COMM_META_DIM,), f32)
        if self.privileged:
            spaces[HUMANS_HISTORY] = gym.spaces.Box(-np.inf, np.inf, (n, cfg.privileged_history, 3), f32)
            spaces[TARGET_POSE] = gym.spaces.Box(-np.inf, np.inf, (3,), f32)
        return gym.spaces.Dict(spaces)

    # --- values -----------------------------------------------------------------------------------
    def build(self) -> dict:
        w = self.world
        pose = w.robot_pose_tuple()
        obs: dict = {}
        if self.wants_depth:
            target = w.episode.target_index if w.identified else None
            depth, detector = self.depth(w.data, target_index=target)
            obs[DEPTH] = depth[..., None]
            obs[DETECTOR] = detector[..., None]
        if self.wants_scan:
            target = w.episode.target_index if w.identified else None
            scan_depth, scan_detector = self.depth.scan(w.data, target_index=target)
            obs[SCAN_DEPTH] = scan_depth.copy()  # the sensor's buffers; callers may keep observations
            obs[SCAN_DETECTOR] = scan_detector.copy()
        if self.wants_state:
            obs[HUMANS] = self._humans_rows(pose)
        start = tuple(float(v) for v in w.episode.robot_start)
        obs[GPS_COMPASS] = np.array(relative_pose_floats(pose, start), dtype=np.float32)
        obs[PREV_ACTION] = w.prev_action.astype(np.float32)
        obs[TARGET_IDENTIFIED] = np.array([float(w.identified)], dtype=np.float32)
        if self.comm_mode != "none":
            self._add_comm(obs, pose)
        if self.privileged:
            robot = np.array(pose)
            obs[HUMANS_HISTORY] = relative_pose(w.human_history, robot).astype(np.float32)
            tgt = w.episode.target_index
            obs[TARGET_POSE] = relative_pose(w.human_history[tgt, -1], robot).astype(np.float32)
        return obs

    def _humans_rows(self, robot: tuple[float, float, float]) -> np.ndarray:
        w, cfg = self.world, self.world.cfg
        pos = w.crowd.positions
        x, y, yaw = robot
        xyz = np.empty((len(pos), 3))
        xyz[:, :2] = pos
        xyz[:, 2] = scene_cfg.HUMAN_TORSO_HEIGHT
        eye = np.array([x, y, cfg.camera_height])
        seen = visible_humans(
            w.model,
            w.data,
            eye,
            yaw,
            xyz,
            cfg.depth_hfov_deg,
            cfg.depth_max_range,
            w.robot_body,
            w.human_body_ids,
        )
        rows = np.zeros((len(pos), HUMAN_ROW), dtype=np.float32)
        rows[:, 0] = seen
        # Plain floats for the few seen humans: relative_pose's operations, without its arrays.
        for k in np.flatnonzero(seen).tolist():
            hx, hy = pos[k].tolist()
            rx, ry = rotate_to_frame(hx - x, hy - y, yaw)
            rows[k, 1:4] = (rx, ry, np.hypot(rx, ry))
        if w.identified:
            rows[w.episode.target_index, 4] = float(seen[w.episode.target_index])
        return rows

    def _add_comm(self, obs: dict, robot: tuple[float, float, float]) -> None:
        w = self.world
        msg = w.last_message
        age = w.step_count - w.last_message_step if msg is not None else 0
        robot_at_message = w.last_message_robot_pose if msg is not None else np.array(robot)
        if self.comm_mode == "structured":
            cached_msg, encoded = self._comm_cache
            if msg is None or msg is not cached_msg:
                encoded = comm_lib.encode_message(
                    msg, robot_at_message, age, self.mask, layout=self.message_layout
                )
                self._comm_cache = (msg, encoded)
            # Only the age moves between messages (the speaker pose block is relative to the robot
            # at reception); a fresh copy each step, since callers may keep observations.
            out = encoded.copy()
            if msg is not None:
                out[self._comm_age] = age
            obs[COMM] = out
            return
        obs[COMM] = self._utterance(msg)
        meta = np.zeros(COMM_META_DIM, dtype=np.float32)
        if msg is not None:
            speaker = np.asarray(msg.speaker_pose, dtype=np.float64)
            meta[0], meta[1] = 1.0, age
            meta[2:] = relative_pose(speaker, np.asarray(robot_at_message, dtype=np.float64))
        obs[COMM_META] = meta

    def _utterance(self, msg) -> str:
        if msg is None:
            return ""
        if self._utterance_cache[0] is not msg:  # verbalise once per message, not once per step
            masked = comm_lib.apply_mask(msg, self.mask)
            # Phrasing seeded by the message itself: the same episode says the same sentences.
            text = self.verbaliser(masked, message_rng(masked))
            self._utterance_cache = (msg, text[:MAX_UTTERANCE_CHARS])
        return self._utterance_cache[1]

    def close(self) -> None:
        if self.depth is not None and hasattr(self.depth, "close"):
            self.depth.close()
