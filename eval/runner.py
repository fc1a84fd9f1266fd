"""`run_evaluation`: run a policy on an episode set under several seeds, resumably, in parallel.

Order of work: validate the spec (cheap) -> check the out dir's identity -> build the policy, then the
env it asks for, in this process (an unknown policy fails here, before any episode) -> run the episodes
not yet in `episodes.jsonl` -> aggregate every row -> write results. Rows are kept in canonical order
(seed, then episode-set order) whatever order workers finish in, so the results do not depend on
`workers`. An out dir holding this run on fewer episodes (its first ones) is extended: those rows are
reused (eval/episode_log.py).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import pickle
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from pathlib import Path

from commnav.progress import progress_bar

from .aggregate import aggregate
from .episode_log import EpisodeLog, row_key
from .results_io import build_results, collect_versions, write_results
from .spec import PAPER_MASKS, EvalConfigError, EvalSpec, episode_seed
from .worker import (
    BatchedEpisodes,
    Job,
    RerunRecorder,
    SlotError,
    batch_slots,
    policy_batch,
    record_path,
    worker_main,
)


class EvalRunError(RuntimeError):
    """An episode (or a worker) failed during the run; finished episodes stay saved for a resume."""


def _episode_failed(job: Job | None, where: str, detail: str) -> EvalRunError:
    what = job.describe() if job is not None else "building the env/policy"
    last = detail.strip().splitlines()[-1] if detail.strip() else "unknown error"
    return EvalRunError(
        f"{what} failed{where}: {last} (finished episodes are saved; fix and rerun to resume)\n{detail}"
    )


# --- executors: both turn a list of Jobs into a stream of rows -------------------------------------
class InProcessExecutor:
    """workers=1: run in this process on the env built for validation (no spawn cost), and for a batched
    policy one more env per further slot (`worker.batch_slots`), built when first needed."""

    def __init__(
        self, env, policy, max_steps: int, recorder_factory=None, map_view_factory=None, new_env=None
    ):
        slots = batch_slots(policy) if new_env is not None else 1
        self.episodes = BatchedEpisodes(
            slots,
            new_env,
            policy_batch(policy, slots),
            max_steps,
            recorder_factory,
            map_view_factory,
            envs=[env],
        )

    def run(self, jobs: list[Job]) -> Iterator[dict]:
        todo = list(reversed(jobs))  # pop() from the end = canonical order
        try:
            while todo or self.episodes.running:
                while todo and self.episodes.free:
                    self.episodes.start(todo.pop())
                yield from self.episodes.step()
        except SlotError as exc:
            raise _episode_failed(exc.job, "", str(exc)) from exc.__cause__


class ProcessExecutor:
    """workers>1: spawned processes each build env/policy once; this process hands out Jobs, up to `slots`
    in flight per worker (worker.batch_slots: one, or a batch for a policy with batched inference).

    Handing out jobs (rather than a shared queue) means this process always knows which episodes each
    worker is on, so even a worker that dies without a word (segfault, OOM kill) is reported by episode.
    """

    def __init__(
        self,
        workers: int,
        env_factory,
        policy_factory,
        policy_name: str,
        env_config: dict,
        max_steps: int,
        recorder_factory=None,
        map_view_factory=None,
        slots: int = 1,
    ):
        self.workers, self.slots = workers, slots
        self.args = (
            env_factory,
            policy_factory,
            policy_name,
            env_config,
            max_steps,
            recorder_factory,
            map_view_factory,
        )

    def run(self, jobs: list[Job]) -> Iterator[dict]:
        if not jobs:
            return
        from commnav.policies import POLICY_LOADERS

        ctx = mp.get_context("spawn")
        loaders = dict(POLICY_LOADERS)  # spawned workers start from the shipped registry: add this run's
        todo = list(reversed(jobs))  # pop() from the end = canonical order
        conns, procs = {}, {}
        inflight: dict[int, list[Job]] = {}
        stopped: set[int] = set()

        def hand_out(i: int, limit: int) -> None:
            """Fill worker i up to `limit` jobs in flight; tell it to stop once nothing is left."""
            while todo and len(inflight[i]) < limit:
                inflight[i].append(todo.pop())
                conns[i].send(inflight[i][-1])
            if not todo and i not in stopped:
                stopped.add(i)
                conns[i].send(None)

        try:
            for i in range(min(self.workers, len(jobs))):
                parent, child = ctx.Pipe()
                procs[i] = ctx.Process(target=worker_main, args=(i, *self.args, loaders, child), daemon=True)
                procs[i].start()
                child.close()
                conns[i] = parent
                inflight[i] = []
            for limit in range(1, self.slots + 1):  # round robin: a short run still spreads over workers
                for i in conns:
                    hand_out(i, limit)
            while conns:
                ready = mp_connection.wait([*conns.values(), *(procs[i].sentinel for i in conns)])
                for i in [i for i in list(conns) if conns[i] in ready or procs[i].sentinel in ready]:
                    row = self._receive(i, conns[i], procs[i], inflight[i])
                    if row is None:  # the worker exited after its stop signal
                        conns.pop(i).close()
                        continue
                    key = row_key(row)
                    inflight[i] = [j for j in inflight[i] if j.key != key]
                    yield row
                    try:
                        hand_out(i, self.slots)
                    except OSError:
                        pass  # it died after its last row: the next wait sees its sentinel and names the job
        finally:
            for p in procs.values():
                if p.is_alive():
                    p.terminate()
            for p in procs.values():
                p.join(timeout=10)
            for c in conns.values():
                c.close()

    @staticmethod
    def _receive(i: int, conn, proc, inflight: list[Job]) -> dict | None:
        """The row worker i sent, None if it exited cleanly with no job, or raise naming the episode."""
        try:
            has_data = conn.poll()
            msg = conn.recv() if has_data else None
        except (EOFError, OSError):
            msg = None
        if msg is None:
            proc.join(timeout=10)
            if not inflight and proc.exitcode == 0:
                return None
            others = f" (or one of the {len(inflight)} episodes it ran at once)" if len(inflight) > 1 else ""
            raise _episode_failed(
                inflight[0] if inflight else None,
                f" in worker {i}",
                f"the worker process died (exit code {proc.exitcode}){others}",
            )
        kind, *payload = msg
        if kind == "row":
            return payload[0]
        if kind == "init_error":
            raise _episode_failed(None, f" in worker {i}", payload[0])
        key, detail = payload
        job = next((j for j in inflight if j.key == key), None)
        raise _episode_failed(job, f" in worker {i}", detail)


# --- progress ----------------------------------------------------------------------------------------
class RunProgress:
    """A rich bar: episodes done/total and running means of S, ES, CR (over every finished row)."""

    SHOWN = ("S", "ES", "CR")

    def __init__(self, enabled: bool, total: int, done_rows: Iterable[dict], label: str):
        self.enabled = enabled
        self.sums = dict.fromkeys(self.SHOWN, 0.0)
        self.count = 0
        for r in done_rows:
            self._add(r)
        self._bar = None
        if enabled:
            self._bar = progress_bar("[bold]{task.description}", "means")
            self._task = self._bar.add_task(label, total=total, completed=self.count, means=self._means())

    def _add(self, row: dict) -> None:
        self.count += 1
        for k in self.SHOWN:
            self.sums[k] += float(row.get(k) or 0.0)

    def _means(self) -> str:
        if not self.count:
            return ""
        return "  ".join(f"{k} {self.sums[k] / self.count:.3f}" for k in self.SHOWN)

    def advance(self, row: dict) -> None:
        self._add(row)
        if self._bar is not None:
            self._bar.update(self._task, advance=1, means=self._means())

    def print(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text)

    def __enter__(self):
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.stop()


# --- the run -----------------------------------------------------------------------------------------
def _check_picklable(**objs) -> None:
    for name, obj in objs.items():
        try:
            pickle.dumps(obj)
        except Exception as exc:
            raise EvalConfigError(
                f"{name} cannot be pickled ({exc}): with workers > 1 pass a module-level "
                "function or a functools.partial of one"
            ) from None


#: Errors of env/policy construction that mean bad input (a wrong name, a missing file); anything else
#: (a RuntimeError from torch, MuJoCo or a GL driver) is not re-labelled and keeps its traceback.
_INPUT_ERRORS = (ValueError, FileNotFoundError)


def _build(env_factory, policy_factory, spec: EvalSpec, env_config: dict):
    """The policy first, then the env that policy instance asks for (its obs/comm modes, privileges)."""
    try:
        policy = policy_factory(spec.policy, env_config)
    except _INPUT_ERRORS as exc:
        raise EvalConfigError(f"cannot make policy {spec.policy!r}: {exc}") from exc
    try:
        env = env_factory(env_config, policy)
    except _INPUT_ERRORS as exc:
        raise EvalConfigError(f"cannot make the env for this config: {type(exc).__name__}: {exc}") from exc
    return env, policy


def _close(env) -> None:
    close = getattr(env, "close", None)
    if close is not None:
        close()


def _run_pending(spec: EvalSpec, log: EpisodeLog, executor, all_jobs: list[Job], progress: bool):
    """Open the log, run the jobs it lacks, append each row durably; return (done, new rows, timing, bar)."""
    with log:
        done = log.open()
        wanted = {j.key for j in all_jobs}
        done = {k: r for k, r in done.items() if k in wanted}
        pending = [j for j in all_jobs if j.key not in done]
        new_rows: list[dict] = []
        t0 = time.perf_counter()
        with RunProgress(progress, len(all_jobs), done.values(), spec.display_label) as bar:
            for row in executor.run(pending):
                log.append(row)
                new_rows.append(row)
                bar.advance(row)
            wall = time.perf_counter() - t0
    steps = sum(int(r["env_steps"]) for r in new_rows)
    rate = bool(new_rows) and wall > 0
    timing = {
        "wall_s": wall,
        "workers": spec.workers,
        "episodes_run": len(new_rows),
        "episodes_resumed": len(done),
        "episodes_per_s": len(new_rows) / wall if rate else None,
        "env_steps_per_s": steps / wall if rate else None,
    }
    if new_rows:
        bar.print(
            f"{len(new_rows)} episodes in {wall:.1f} s: {timing['episodes_per_s']:.2f} episodes/s, "
            f"{timing['env_steps_per_s']:.0f} env steps/s ({spec.workers} worker(s)); {len(done)} resumed"
        )
    else:
        bar.print(f"all {len(done)} episodes were already done: nothing run")
    return done, new_rows, timing, bar


def _make_jobs(spec: EvalSpec, out_dir: Path) -> list[Job]:
    jobs = []
    for k, (s, ep) in enumerate(spec.jobs()):
        rec = record_path(out_dir, s, ep["episode_id"]) if k < spec.record else None
        jobs.append(Job(seed=s, episode=ep, reset_seed=episode_seed(s, ep["episode_id"]), record_path=rec))
    return jobs


def run_evaluation(
    spec: EvalSpec,
    out_dir: Path,
    env_factory: Callable,
    policy_factory: Callable,
    progress: bool = True,
    *,
    known_masks: Iterable[str] = PAPER_MASKS,
    available_scenes: Iterable[str] | Callable[[], Iterable[str]] | None = None,
    force: bool = False,
    recorder_factory: Callable | None = RerunRecorder,
    map_view_factory: Callable | None = None,
) -> dict:
    """Run `spec` into `out_dir` (resuming what is there) and return the results dict (= results.json).

    policy_factory(spec.policy, env_config) -> Policy (built first), env_factory(env_config, policy) ->
    gymnasium.Env (the env that policy instance needs). Each episode: env.reset, then the one policy
    reset `policy.reset(reset_seed, map_view)`, map_view = `map_view_factory(env)` for a policy whose
    `requires` holds "map" (else None).
    `known_masks`: valid mask names; `available_scenes`: names (or a callable listing them) in the scene
    root, checked against the episodes' scenes; `force`: discard a different run held in out_dir;
    `recorder_factory(env, path)`: records the first `spec.record` episodes (see worker.run_episode).
    Raises EvalConfigError on bad input (before any episode) and EvalRunError when an episode fails.
    """
    out_dir = Path(out_dir)
    spec.validate(known_masks=known_masks, available_scenes=available_scenes)
    task_cfg = spec.task_config()
    env_config = spec.env_config()
    versions = collect_versions()
    identity = spec.identity(versions)
    config_hash = spec.config_hash(versions)

    def prefix_hash(n: int) -> str | None:
        """The config hash of this run on its first n episodes (EpisodeLog.extends)."""
        if n >= len(spec.episodes):
            return None
        return replace(spec, episodes=spec.episodes[:n]).config_hash(versions)

    log = EpisodeLog(out_dir, config_hash, identity, force=force, prefix_hash=prefix_hash)
    log.check()
    if spec.record and recorder_factory is None:
        raise EvalConfigError(f"record={spec.record} but no recorder_factory: pass one or set record=0")
    if spec.workers > 1:
        _check_picklable(
            env_factory=env_factory,
            policy_factory=policy_factory,
            recorder_factory=recorder_factory,
            map_view_factory=map_view_factory,
        )

    t_build = time.perf_counter()
    env, policy = _build(env_factory, policy_factory, spec, env_config)
    build_s = time.perf_counter() - t_build
    all_jobs = _make_jobs(spec, out_dir)
    if spec.workers > 1:
        _close(env)  # built only to validate: each worker builds its own
        executor = ProcessExecutor(
            spec.workers,
            env_factory,
            policy_factory,
            spec.policy,
            env_config,
            task_cfg.max_episode_steps,
            recorder_factory,
            map_view_factory,
            slots=batch_slots(policy),
        )
    else:
        executor = InProcessExecutor(
            env,
            policy,
            task_cfg.max_episode_steps,
            recorder_factory,
            map_view_factory,
            new_env=lambda: env_factory(env_config, policy),
        )
    try:
        done, new_rows, timing, bar = _run_pending(spec, log, executor, all_jobs, progress)
    finally:
        if spec.workers == 1:
            executor.episodes.close()
    timing["build_s"] = build_s

    by_key = {**done, **{row_key(r): r for r in new_rows}}
    rows = [by_key[j.key] for j in all_jobs]
    config = {**spec.to_dict(), "config_hash": config_hash}
    provenance = getattr(policy, "provenance", None)
    if provenance:  # a learned policy: which file (path, sha256) and which recipe/config made the numbers
        config["checkpoint"] = provenance
    results = build_results(config, task_cfg.to_dict(), versions, rows, aggregate(rows), timing)
    paths = write_results(out_dir, results)
    if progress:
        bar.print(f"results: {paths['results']}  summary: {paths['summary']}")
    return results
