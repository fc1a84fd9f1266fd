"""Running episodes: one episode on a built env + policy (`run_episode`), and the worker-process loop.

A worker builds its env and policy once and then runs many episodes. Everything a worker gets must
pickle under the spawn start method (module-level functions or functools.partial of them).
"""

from __future__ import annotations

import math
import re
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from commnav.policies.base import reset_policy as base_reset_policy
from commnav.tasks.metrics import EPISODE_METRIC_KEYS  # the keys info["episode_metrics"] must carry

#: Row fields that are timing, never compared or aggregated.
TIMING_FIELDS = ("wall_s",)


class EpisodeError(RuntimeError):
    """An episode failed; the message names it."""


@dataclass(frozen=True)
class Job:
    seed: int
    episode: dict
    reset_seed: int
    record_path: str | None = None

    @property
    def key(self) -> tuple[int, str]:
        return self.seed, self.episode["episode_id"]

    def describe(self) -> str:
        return f"episode {self.episode['episode_id']!r} (scene {self.episode['scene']!r}, seed {self.seed})"


def record_path(out_dir: Path, seed: int, episode_id: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", episode_id)
    return str(Path(out_dir) / "recordings" / f"seed{seed}_{safe}.rrd")


def _scalar(name: str, v):
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, bool):
        return int(v)
    if v is None:
        return math.nan
    if not isinstance(v, int | float):
        raise EpisodeError(f"episode_metrics[{name!r}] is {type(v).__name__}, not a number")
    return v


class RerunRecorder:
    """Records an episode with tasks.record.EpisodeRecorder (a CommNavEnv: reads env.unwrapped.world)."""

    def __init__(self, env, path: str):
        from commnav.tasks.record import EpisodeRecorder  # rerun is slow to import: only when recording

        u = env.unwrapped
        self.world = u.world
        self.rec = EpisodeRecorder(Path(path), u.task.scene, u.world.episode.episode_id)

    def log_step(self, step: int, obs, info: dict, reward: float) -> None:
        self.rec.log_step(step, self.world, obs, info, reward)

    def close(self) -> None:
        self.rec.close()


def reset_policy(policy, env, seed: int, map_view_factory=None) -> None:
    """The one policy reset protocol (policies/base.py reset_policy), with `map_view_factory(env)`."""
    base_reset_policy(policy, seed, None if map_view_factory is None else lambda: map_view_factory(env))


def run_episode(env, policy, job: Job, max_steps: int, recorder_factory=None, map_view_factory=None) -> dict:
    """Run one episode to its end; return the row (job keys + episode_metrics + return + wall time).

    `max_steps` is a guard: an env that never ends an episode is an error, not a hang. When the job has a
    record path, `recorder_factory(env, path)` (after reset) gets every step via `log_step(step, obs,
    info, reward)` and `close()` at the end; recording only observes, so the row is the same.
    The policy is reset with the job's reset seed (`reset_policy`).
    """
    t0 = time.perf_counter()
    obs, info = env.reset(seed=job.reset_seed, options={"episode": job.episode})
    reset_policy(policy, env, job.reset_seed, map_view_factory)
    recorder = None
    if job.record_path is not None and recorder_factory is not None:
        Path(job.record_path).parent.mkdir(parents=True, exist_ok=True)
        recorder = recorder_factory(env, job.record_path)
        recorder.log_step(0, obs, info, 0.0)
    total_reward = 0.0
    steps = 0
    while True:
        action = policy.act(obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        total_reward += float(reward)
        steps += 1
        if recorder is not None:
            recorder.log_step(steps, obs, info, float(reward))
        if terminated or truncated:
            break
        if steps >= max_steps:
            raise EpisodeError(
                f"the env did not end the episode after {steps} steps: it must truncate at max_episode_steps"
            )
    if recorder is not None:
        recorder.close()
    metrics = info.get("episode_metrics")
    if not isinstance(metrics, dict):
        raise EpisodeError("the env ended the episode without info['episode_metrics']")
    missing = [k for k in EPISODE_METRIC_KEYS if k not in metrics]
    if missing:
        raise EpisodeError(f"info['episode_metrics'] lacks {missing}")
    row = {
        "seed": job.seed,
        "episode_id": job.episode["episode_id"],
        "scene": job.episode["scene"],
        "reset_seed": job.reset_seed,
    }
    row.update({k: _scalar(k, v) for k, v in metrics.items()})
    row["env_steps"] = steps
    row["return"] = total_reward
    row["wall_s"] = time.perf_counter() - t0
    return row


def worker_main(
    index: int,
    env_factory,
    policy_factory,
    policy_name: str,
    env_config: dict,
    max_steps: int,
    recorder_factory,
    map_view_factory,
    policy_loaders: dict,
    conn,
) -> None:
    """Worker process: build once (the policy, then the env it asks for), then run each Job received on
    `conn` until a None; reply per job. `policy_loaders`: the parent's `policies.POLICY_LOADERS`.

    Replies: ("row", row) or ("error", traceback text). A failed build replies ("init_error", text).
    A Connection (not a Queue) because its send is synchronous: nothing is lost if the process dies.
    """
    from commnav.policies import POLICY_LOADERS

    POLICY_LOADERS.update(policy_loaders)  # checkpoint kinds the parent registered at run time
    env = None
    try:
        policy = policy_factory(policy_name, env_config)
        env = env_factory(env_config, policy)
    except BaseException:
        conn.send(("init_error", traceback.format_exc()))
        if env is not None:
            env.close()
        return
    try:
        while (job := conn.recv()) is not None:
            try:
                row = run_episode(env, policy, job, max_steps, recorder_factory, map_view_factory)
            except BaseException:
                conn.send(("error", traceback.format_exc()))
                return
            conn.send(("row", row))
    finally:
        close = getattr(env, "close", None)
        if close is not None:
            close()
