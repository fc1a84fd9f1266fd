"""Rerun recordings of episodes (`.rrd`): open with `rerun episode.rrd`.

What a recording shows, on the "step" timeline:
- `world/house`: the collision boxes of the house (static), `world/robot`, `world/humans` (the
  target in green once identified, red otherwise), `world/paths/*`: every agent's path so far;
- `robot/depth` and `robot/detector`: the robot's depth image and humanoid mask;
- `dialogue`: each message as text (the utterance in language mode, the S summary otherwise);
- `metrics/*`: reward, geodesic distance to the target, found, found steps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

ROBOT_COLOR = (40, 110, 220)
TARGET_COLOR = (30, 170, 60)
BYSTANDER_COLOR = (210, 70, 60)
#: Paths grow every step; re-logging them every step would make a recording quadratic in its length.
PATH_LOG_EVERY = 10


class EpisodeRecorder:
    def __init__(self, path: Path, scene, episode_id: str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self.rec = rr.RecordingStream("commnav", recording_id=f"{scene.name}-{episode_id}")
        self.rec.save(str(self._tmp))
        boxes = scene.boxes
        self.rec.log(
            "world/house",
            rr.Boxes3D(
                centers=[b["pos"] for b in boxes],
                half_sizes=[b["size"] for b in boxes],
                colors=[(150, 150, 150) if b["kind"] == "wall" else (180, 140, 90) for b in boxes],
            ),
            static=True,
        )
        self.rec.log("dialogue", rr.TextLog(f"episode {episode_id} in {scene.name}"), static=True)
        self._paths: dict[str, list] = {}

    def log_step(self, step: int, world, obs: dict, info: dict, reward: float) -> None:
        rec = self.rec
        rec.set_time("step", sequence=step)
        robot = world.robot_pose
        humans = world.crowd.positions
        target = world.episode.target_index
        rec.log(
            "world/robot",
            rr.Points3D(
                [[robot[0], robot[1], 0.6]],
                radii=world.cfg.robot_radius,
                colors=[ROBOT_COLOR],
                labels=["robot"],
            ),
        )
        rec.log(
            "world/robot/heading",
            rr.Arrows3D(
                origins=[[robot[0], robot[1], 0.6]],
                vectors=[[0.6 * np.cos(robot[2]), 0.6 * np.sin(robot[2]), 0]],
            ),
        )
        colors = [TARGET_COLOR if k == target else BYSTANDER_COLOR for k in range(len(humans))]
        labels = [("target" if k == target else f"bystander {k}") for k in range(len(humans))]
        rec.log(
            "world/humans",
            rr.Points3D(
                np.c_[humans, np.full(len(humans), 0.9)],
                radii=world.cfg.human_radius,
                colors=colors,
                labels=labels,
            ),
        )
        self._append_path("robot", robot[:2])
        for k in range(len(humans)):
            self._append_path(f"human_{k}", humans[k])
        if step % PATH_LOG_EVERY == 0 or info.get("episode_metrics") is not None:
            rec.log(
                "world/paths",
                rr.LineStrips3D(
                    [np.c_[np.array(p), np.full(len(p), 0.05)] for p in self._paths.values()],
                    colors=[ROBOT_COLOR, *colors],
                ),
            )
        if "depth" in obs:
            rec.log("robot/depth", rr.DepthImage(obs["depth"][..., 0], meter=1.0))
            rec.log("robot/detector", rr.SegmentationImage(obs["detector"][..., 0]))
        if info.get("message_received"):
            msg = obs.get("comm")
            text = msg if isinstance(msg, str) else self._describe(world)
            rec.log("dialogue", rr.TextLog(text))
        if info.get("target_identified") and not getattr(self, "_identified_logged", False):
            rec.log("dialogue", rr.TextLog("target identified"))
            self._identified_logged = True
        rec.log("metrics/reward", rr.Scalars(float(reward)))
        rec.log(
            "metrics/geodesic", rr.Scalars(float(info["geodesic"]) if np.isfinite(info["geodesic"]) else 0.0)
        )
        rec.log("metrics/found", rr.Scalars(float(info["found"])))
        rec.log("metrics/found_steps", rr.Scalars(float(info.get("found_steps", 0))))

    def _append_path(self, key: str, xy) -> None:
        self._paths.setdefault(key, []).append([float(xy[0]), float(xy[1])])

    @staticmethod
    def _describe(world) -> str:
        m = world.last_message
        if m.x_h:
            return (
                f"human {m.speaker}: saw the target {m.x_t} steps ago at "
                f"({m.x_l[0]:.1f}, {m.x_l[1]:.1f}) m in my frame, heading ({m.x_d[0]:.2f}, {m.x_d[1]:.2f})"
            )
        return f"human {m.speaker}: I have not seen the target"

    def close(self) -> Path:
        self.rec.flush()
        self.rec.disconnect()
        self._tmp.replace(self.path)
        return self.path


def record_episode(
    env, policy, path: Path, episode: dict | None = None, seed: int = 0, map_view_factory=None
) -> dict:
    """Run one episode in `env` (a CommNavEnv) and write its recording to `path`.

    `policy` follows the policy protocol (policies/base.py): `reset(seed, map_view)` after the env reset,
    then `act(obs, info)`; map_view = `map_view_factory(env)` when the policy requires "map" (else None;
    a factory, as tasks sit below policies: eval.api.env_map_view).
    """
    options = {"episode": episode} if episode is not None else None
    obs, info = env.reset(seed=seed, options=options)
    wants_map = "map" in policy.requires and map_view_factory is not None
    policy.reset(seed, map_view_factory(env) if wants_map else None)
    world = env.unwrapped.world
    recorder = EpisodeRecorder(path, env.unwrapped.task.scene, world.episode.episode_id)
    step, done = 0, False
    recorder.log_step(0, world, obs, info, 0.0)
    while not done:
        action = policy.act(obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        step += 1
        recorder.log_step(step, world, obs, info, reward)
        done = terminated or truncated
    recorder.close()
    return info.get("episode_metrics", {})
