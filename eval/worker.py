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
from commnav.tasks.metrics import REQUIRED_METRIC_KEYS  # the keys info["episode_metrics"] must carry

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


class EpisodeRun:
    """One episode in progress on an env: reset with its job (and the policy reset, by `reset`), then
    `advance(step result)` per step until it returns True, then `row()`. Shared by the one-at-a-time
    loop (`run_episode`) and the batched one (`BatchedEpisodes`), so both write the same rows."""

    def __init__(self, env, job: Job, max_steps: int, reset, recorder_factory=None):
        self.env, self.job, self.max_steps = env, job, max_steps
        self.t0 = time.perf_counter()
        self.obs, self.info = env.reset(seed=job.reset_seed, options={"episode": job.episode})
        reset(job.reset_seed)
        self.recorder = None
        if job.record_path is not None and recorder_factory is not None:
            Path(job.record_path).parent.mkdir(parents=True, exist_ok=True)
            self.recorder = recorder_factory(env, job.record_path)
            self.recorder.log_step(0, self.obs, self.info, 0.0)
        self.total_reward = 0.0
        self.steps = 0

    def advance(self, step_result) -> bool:
        """Take one env.step result; True when the episode ended."""
        self.obs, reward, terminated, truncated, self.info = step_result
        self.total_reward += float(reward)
        self.steps += 1
        if self.recorder is not None:
            self.recorder.log_step(self.steps, self.obs, self.info, float(reward))
        if terminated or truncated:
            if self.recorder is not None:
                self.recorder.close()
            return True
        if self.steps >= self.max_steps:
            raise EpisodeError(
                f"the env did not end the episode after {self.steps} steps: it must truncate at "
                "max_episode_steps"
            )
        return False

    def row(self) -> dict:
        """The row of the ended episode (job keys + episode_metrics + return + wall time)."""
        metrics = self.info.get("episode_metrics")
        if not isinstance(metrics, dict):
            raise EpisodeError("the env ended the episode without info['episode_metrics']")
        missing = [k for k in REQUIRED_METRIC_KEYS if k not in metrics]
        if missing:
            raise EpisodeError(f"info['episode_metrics'] lacks {missing}")
        job = self.job
        row = {
            "seed": job.seed,
            "episode_id": job.episode["episode_id"],
            "scene": job.episode["scene"],
            "reset_seed": job.reset_seed,
        }
        row.update({k: _scalar(k, v) for k, v in metrics.items()})
        row["env_steps"] = self.steps
        row["return"] = self.total_reward
        row["wall_s"] = time.perf_counter() - self.t0
        return row


def run_episode(env, policy, job: Job, max_steps: int, recorder_factory=None, map_view_factory=None) -> dict:
    """Run one episode to its end; return the row (job keys + episode_metrics + return + wall time).

    `max_steps` is a guard: an env that never ends an episode is an error, not a hang. When the job has a
    record path, `recorder_factory(env, path)` (after reset) gets every step via `log_step(step, obs,
    info, reward)` and `close()` at the end; recording only observes, so the row is the same.
    The policy is reset with the job's reset seed (`reset_policy`).
    """
    run = EpisodeRun(
        env, job, max_steps, lambda seed: reset_policy(policy, env, seed, map_view_factory), recorder_factory
    )
    while not run.advance(env.step(policy.act(run.obs, run.info))):
        pass
    return run.row()


#: Episodes a worker runs at once for a policy with batched inference (`policy.batch(slots)`): its
#: network runs one forward pass over them per step (docs/BENCHMARKS.md "Evaluation speed").
BATCH_SLOTS = 8


def batch_slots(policy) -> int:
    """How many episodes at once a worker runs `policy` on: BATCH_SLOTS for a policy with `batch`, else 1."""
    return BATCH_SLOTS if callable(getattr(policy, "batch", None)) else 1


class SlotError(RuntimeError):
    """An episode of a batch failed: `job` says which, the cause is chained."""

    def __init__(self, job: Job, detail: str):
        super().__init__(detail)
        self.job = job


class BatchedEpisodes:
    """Up to `slots` episodes at once, one env per slot (built by `new_env()` when a slot is first used;
    `envs`: ones already built), a batched policy acting for all of them in one call per step.

    `batch`: what `policy.batch(slots)` returns: `slot(i)` (a Policy-like object for the one reset
    protocol: `requires`, `reset(seed, map_view)`) and `act({slot: (obs, info)}) -> {slot: action}`, each
    slot's action the one the policy alone would give in that episode. `start(job)` begins an episode in
    a free slot; `step()` steps every running episode once and returns the rows of those that ended.
    `close()` closes the envs."""

    def __init__(
        self,
        slots: int,
        new_env,
        batch,
        max_steps: int,
        recorder_factory=None,
        map_view_factory=None,
        envs=(),
    ):
        self.slots, self.new_env, self.batch, self.max_steps = slots, new_env, batch, max_steps
        self.recorder_factory, self.map_view_factory = recorder_factory, map_view_factory
        self.envs = list(envs)
        self.running: dict[int, EpisodeRun] = {}

    @property
    def free(self) -> int:
        return self.slots - len(self.running)

    @property
    def jobs(self) -> list[Job]:
        """The jobs in progress, in the order they started."""
        return [run.job for run in self.running.values()]

    def start(self, job: Job) -> None:
        slot = next(i for i in range(self.slots) if i not in self.running)
        try:
            if slot == len(self.envs):
                self.envs.append(self._another_env())
            env, policy = self.envs[slot], self.batch.slot(slot)
            self.running[slot] = EpisodeRun(
                env,
                job,
                self.max_steps,
                lambda seed: reset_policy(policy, env, seed, self.map_view_factory),
                self.recorder_factory,
            )
        except Exception as exc:
            raise SlotError(job, f"{type(exc).__name__}: {exc}") from exc

    def _another_env(self):
        """A new env for a further slot, sharing the first one's compiled houses where the env can
        (CommNavEnv.share_houses): otherwise every slot's env would compile every house."""
        env = self.new_env()
        share = getattr(getattr(env, "unwrapped", env), "share_houses", None)
        if share is not None and self.envs:
            share(getattr(self.envs[0], "unwrapped", self.envs[0]))
        return env

    def close(self) -> None:
        close_envs(self.envs)

    def step(self) -> list[dict]:
        if not self.running:
            return []
        try:
            actions = self.batch.act({s: (run.obs, run.info) for s, run in self.running.items()})
        except Exception as exc:
            raise SlotError(self.jobs[0], f"{type(exc).__name__}: {exc}") from exc
        rows = []
        for slot, run in list(self.running.items()):
            try:
                if run.advance(self.envs[slot].step(actions[slot])):
                    rows.append(run.row())
                    del self.running[slot]
            except Exception as exc:
                raise SlotError(run.job, f"{type(exc).__name__}: {exc}") from exc
        return rows


class SinglePolicy:
    """A policy without batched inference as a batch of one slot (BatchedEpisodes' `batch`)."""

    def __init__(self, policy):
        self.policy = policy

    def slot(self, i: int):
        return self.policy

    def act(self, batch: dict) -> dict:
        ((slot, (obs, info)),) = batch.items()
        return {slot: self.policy.act(obs, info)}


def policy_batch(policy, slots: int):
    """What BatchedEpisodes steps: `policy.batch(slots)` where it has one, else `SinglePolicy(policy)`."""
    return policy.batch(slots) if slots > 1 else SinglePolicy(policy)


def serve_jobs(conn, episodes: BatchedEpisodes) -> None:
    """The worker loop: keep the slots filled with Jobs from `conn` (None: no more), step, reply per row.
    Replies ("row", row), or ("error", job key, traceback text) and return."""
    stopped = False
    while True:
        # Block for a job only when nothing runs; else take what has arrived and step.
        while not stopped and episodes.free and (not episodes.running or conn.poll()):
            job = conn.recv()
            if job is None:
                stopped = True
                break
            try:
                episodes.start(job)
            except SlotError as exc:
                conn.send(("error", exc.job.key, traceback.format_exc()))
                return
        if not episodes.running:
            return
        try:
            rows = episodes.step()
        except SlotError as exc:
            conn.send(("error", exc.job.key, traceback.format_exc()))
            return
        for row in rows:
            conn.send(("row", row))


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
    """Worker process: build once (the policy, then the env it asks for, and one more per further slot:
    `batch_slots`), then run the Jobs received on `conn` until a None (`serve_jobs`), up to one per slot
    at once.
    `policy_loaders`: the parent's `policies.POLICY_LOADERS`.

    Replies: ("row", row) or ("error", job key, traceback text). A failed build replies ("init_error",
    text). A Connection (not a Queue) because its send is synchronous: nothing is lost if the process dies.
    """
    from commnav.policies import POLICY_LOADERS

    POLICY_LOADERS.update(policy_loaders)  # checkpoint kinds the parent registered at run time
    env = None
    try:
        policy = policy_factory(policy_name, env_config)
        env = env_factory(env_config, policy)
    except BaseException:
        conn.send(("init_error", traceback.format_exc()))
        close_envs([env] if env is not None else [])
        return
    slots = batch_slots(policy)
    episodes = BatchedEpisodes(
        slots,
        lambda: env_factory(env_config, policy),
        policy_batch(policy, slots),
        max_steps,
        recorder_factory,
        map_view_factory,
        envs=[env],
    )
    try:
        serve_jobs(conn, episodes)
    finally:
        episodes.close()


def close_envs(envs) -> None:
    for env in envs:
        close = getattr(env, "close", None)
        if close is not None:
            close()
