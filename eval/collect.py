"""`commnav collect`: the communication dataset (format and reader: `tasks.comm_data`; docs/TASK.md §5).

Two ways to make instances:

- ``sampled``: the crowd-only simulator of `tasks.comm_sampled` per house (no robot, no sensors, no
  physics; the communication rules compiled with the env's arithmetic). Every ``every`` steps, every
  human's S about every other human taken as the target: N humans give N (N - 1) instances per sample,
  each equal to what the env's robot would have received (checked by `tasks.comm_data.replay_instance`).
- ``encounters``: the real `CommNavEnv` driven by a behaviour policy (``explorer`` or ``random``); each
  message the robot receives is an instance (the env's ``info["comm_instance"]``), as in the paper.

Splits: houses of one scene split (``train`` by default; ``test`` never) are divided by house into the
data's train and validation parts (``val_houses``: the last K houses in name order, K given or as a
fraction), so no house is in both.

Work is cut into chunks of ``chunk_size`` instances. A chunk's content depends only on (seed, data split,
chunk index): its episodes' seeds come from ``numpy.random.SeedSequence((seed, split, chunk, e))``, so
any number of workers, and a run resumed after a kill, give the same instances as one uninterrupted run.
Worker w of W takes the chunks c with c % W == w and writes one shard per chunk.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import queue
import shutil
import tempfile
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numba
import numpy as np

from commnav.cores import resolve_workers
from commnav.tasks import comm_data as cd
from commnav.tasks.comm_sampled import NO_ROBOT, CrowdOnly
from commnav.tasks.env_spec import COMM_INSTANCE

MODES = ("sampled", "encounters")
POLICIES = ("explorer", "random")
#: Default sampling interval (steps) in sampled mode: 0.5 s (a walking speaker moves ~0.5 m, 5 of its 100
#: path points are new). Denser than needed for variety, chosen for throughput (2.4 M instances in minutes).
DEFAULT_EVERY = 5
#: Instances per chunk (and shard): ~26 MB of x_p at path_length 100, a few seconds of one worker.
DEFAULT_CHUNK = 20_000
#: Default share of the scene split's houses held out for validation (4 of the 32 train houses).
DEFAULT_VAL_HOUSES = 0.125
_SPLIT_CODE = {"train": 0, "val": 1}
#: --xh0-share: a chunk that needs more episodes than this per instance gives up (a house where everybody
#: sees everybody at once has no x_h = 0 instance to give).
_MAX_EPISODES_PER_INSTANCE = 1


class CollectError(ValueError):
    """Bad collect options or an output folder that does not fit them (one line, with the fix)."""


@dataclass
class CollectOptions:
    out: Path
    mode: str = "sampled"
    instances: int = 100_000
    every: int = DEFAULT_EVERY
    split: str = "train"
    val_houses: float = DEFAULT_VAL_HOUSES
    policy: str = "explorer"
    seed: int = 0
    workers: int = 1
    #: None: DEFAULT_CHUNK, smaller when needed for every house to get a chunk (`resolve_chunk_size`).
    chunk_size: int | None = None
    scenes_root: Path | None = None
    task: dict = field(default_factory=dict)
    resume: bool = False
    progress: bool = True
    #: Sampled mode: the share of x_h = 0 instances in every chunk (None: as they come, ~3-6%).
    xh0_share: float | None = None

    def config(self, cfg) -> dict:
        """What the manifest records and a resume must match (workers and progress do not matter)."""
        extra = {} if self.xh0_share is None else {"xh0_share": float(self.xh0_share)}
        return {
            **extra,  # only when set: a dataset collected before the option resumes unchanged
            "mode": self.mode,
            "instances": int(self.instances),
            "every": int(self.every) if self.mode == "sampled" else None,
            "split": self.split,
            "val_houses": self.val_houses,
            "policy": self.policy if self.mode == "encounters" else None,
            "seed": int(self.seed),
            "chunk_size": int(self.chunk_size),
            "task": cfg.to_dict(),
        }


# --- seeds and plan --------------------------------------------------------------------------------------
def episode_seed(seed: int, split: str, chunk: int, e: int) -> int:
    """The seed of episode e of a chunk (stored as the instance's ``episode``; rebuilds the episode)."""
    state = np.random.SeedSequence((seed, _SPLIT_CODE[split], chunk, e)).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))  # fits int64


def chunk_house(houses: list[str], chunk: int) -> str:
    """A chunk's episodes all run in one house (a worker builds only the houses of its chunks): chunk c of a
    split uses its c % H-th house, so every house gets the same share."""
    return houses[chunk % len(houses)]


def check_options(opt: CollectOptions) -> None:
    if opt.mode not in MODES:
        raise CollectError(f"unknown --mode {opt.mode!r}: use sampled or encounters")
    if opt.mode == "encounters" and opt.policy not in POLICIES:
        raise CollectError(
            f"unknown --policy {opt.policy!r}: use explorer or random (learned checkpoints as behaviour "
            "policies come with the training issue)"
        )
    if opt.instances < 1:
        raise CollectError(f"--instances must be >= 1 (got {opt.instances})")
    if opt.every < 1:
        raise CollectError(f"--every must be >= 1 step (got {opt.every})")
    if opt.workers < 0:
        raise CollectError(f"--workers must be >= 0 (got {opt.workers}): 0 means one per CPU core")
    if opt.chunk_size is not None and opt.chunk_size < 1:
        raise CollectError(f"--chunk-size must be >= 1 (got {opt.chunk_size})")
    if opt.split == "test":
        raise CollectError(
            "--split test: test houses are never used for communication data; use train or val"
        )
    if opt.split not in ("train", "val"):
        raise CollectError(f"unknown --split {opt.split!r}: use train (default) or val")
    if opt.xh0_share is not None:
        if opt.mode != "sampled":
            raise CollectError(
                "--xh0-share works in sampled mode only (encounters mode keeps what the robot receives)"
            )
        if not 0.0 <= opt.xh0_share <= 1.0:
            raise CollectError(f"--xh0-share must be a fraction in [0, 1] (got {opt.xh0_share})")
    if not (opt.val_houses >= 0 and math.isfinite(opt.val_houses)):
        raise CollectError(
            f"--val-houses must be a count >= 0 or a fraction in (0, 1) (got {opt.val_houses})"
        )


def split_houses(names: list[str], split: str, val_houses: float) -> dict[str, list[str]]:
    """Data split -> house names: from scene split train, the last K (name order) go to validation."""
    names = sorted(names)
    if split == "val":
        return {"train": [], "val": names}
    if 0 < val_houses < 1:
        k = max(1, round(val_houses * len(names)))
    else:
        if val_houses != int(val_houses):
            raise CollectError(f"--val-houses {val_houses}: give a whole number of houses or a fraction < 1")
        k = int(val_houses)
    if k >= len(names):
        raise CollectError(
            f"--val-houses {val_houses} leaves no training house ({len(names)} houses in split {split}): "
            "hold out fewer"
        )
    return {"train": names[: len(names) - k], "val": names[len(names) - k :]}


def resolve_chunk_size(chunk_size: int | None, counts: dict[str, int], houses: dict[str, list[str]]) -> int:
    """The chunk size: as given, else DEFAULT_CHUNK or less, so that every house of a split gets a chunk (a
    chunk runs in one house: 7,000 instances in one 20,000-instance chunk would all come from one)."""
    if chunk_size is not None:
        return int(chunk_size)
    per_house = [math.ceil(counts[s] / len(houses[s])) for s in cd.DATA_SPLITS if houses[s] and counts[s]]
    return max(1, min([DEFAULT_CHUNK, *per_house]))


def plan_chunks(counts: dict[str, int], chunk_size: int) -> list[tuple[str, int, int]]:
    """(data split, chunk index, instances) for every chunk, train first."""
    out = []
    for split in cd.DATA_SPLITS:
        n = counts.get(split, 0)
        for c in range(math.ceil(n / chunk_size)):
            out.append((split, c, min(chunk_size, n - c * chunk_size)))
    return out


def split_counts(houses: dict[str, list[str]], instances: int) -> dict[str, int]:
    """Instances per data split, in proportion to its houses."""
    total = sum(len(v) for v in houses.values())
    n_val = round(instances * len(houses["val"]) / total) if houses["val"] else 0
    if houses["train"] and n_val >= instances:
        n_val = instances - 1
    return {"train": instances - n_val, "val": n_val}


# --- encounters mode ---------------------------------------------------------------------------------------
def make_behaviour_policy(name: str, cfg):
    from commnav.policies import make_policy

    if name not in POLICIES:
        raise CollectError(
            f"unknown --policy {name!r}: use explorer or random (checkpoints come with the training issue)"
        )
    return make_policy(name, cfg)


def encounter_env(cfg, scenes_root, houses: list[str], policy):
    """The behaviour policy's env, with the bystanders answering (comm_mode "structured", whatever the
    policy reads) and the collector's own grant: each received message as `info["comm_instance"]`."""
    from commnav.tasks.env import make_env  # dm_control: only encounters mode pays for it in a worker

    spec = policy.env_spec.with_comm("structured").with_privileged(COMM_INSTANCE)
    return make_env(spec, cfg, scenes_root=scenes_root, split="all", scene_names=houses, reward_mode="none")


def run_encounters(env, policy, house: str, seed: int, stop_step: int | None = None):
    """Drive episode ``seed`` in ``house`` with the policy; yield each received message's instance (the env's
    info["comm_instance"]). With ``stop_step``, stop after that step (replay)."""
    from commnav.policies.base import MapView
    from commnav.tasks.episodes import sample_episode

    u = env.unwrapped
    u._load_scene({"scene": house})  # noqa: SLF001 - compile (cached) the house to sample in it
    world = u.world
    ep = sample_episode(
        u.task.scene,
        world.geodesic,
        u.cfg.num_humans,
        np.random.default_rng(seed),
        u.cfg,
        episode_id=str(seed),
    )
    obs, info = env.reset(seed=seed % 2**31, options={"episode": ep})
    world = u.world
    policy.reset(seed % 2**31, MapView.from_env(env) if "map" in policy.requires else None)
    while True:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, info))
        instance = info.pop(COMM_INSTANCE, None)  # the collector's grant: not handed to the policy
        if instance is not None:
            yield instance
        if terminated or truncated or (stop_step is not None and world.step_count >= stop_step):
            return


class Encounters:
    def __init__(self, cfg, scenes_root, houses: list[str], policy_name: str):
        self.policy = make_behaviour_policy(policy_name, cfg)
        self.env = encounter_env(cfg, scenes_root, houses, self.policy)

    def run(self, seed: int, arrays: dict, at: int, limit: int, house: int, house_name: str) -> int:
        for inst in run_encounters(self.env, self.policy, house_name, seed):
            if at >= limit:
                break
            for k in cd.FIELDS:
                if k not in ("house", "episode"):
                    arrays[k][at] = inst[k]
            arrays["house"][at] = house
            arrays["episode"][at] = seed
            at += 1
        return at


# --- one chunk ----------------------------------------------------------------------------------------------
class ChunkMaker:
    """Builds chunks for one worker; houses (sims, envs) are built once, on first use."""

    def __init__(self, config: dict, house_index: dict[str, int], houses: dict[str, list[str]], scenes_root):
        from commnav.tasks.config import TaskConfig

        self.config = config
        self.cfg = TaskConfig.from_overrides(**config["task"])
        self.house_index, self.houses, self.scenes_root = house_index, houses, Path(scenes_root)
        self._sims: dict[str, CrowdOnly] = {}
        self._enc: Encounters | None = None

    def _sim(self, name: str) -> CrowdOnly:
        if name not in self._sims:
            from commnav.scenes.catalog import load_scene

            self._sims[name] = CrowdOnly(load_scene(self.scenes_root / name), self.cfg)
        return self._sims[name]

    def make(self, split: str, chunk: int, count: int, progress=None) -> dict[str, np.ndarray]:
        c = self.config
        arrays = cd.empty_arrays(count, self.cfg.path_length)
        name = chunk_house(self.houses[split], chunk)
        at, e = 0, 0
        quota = None
        if c.get("xh0_share") is not None:  # exact per chunk: x_h = 0 slots, x_h = 1 slots
            n0 = round(c["xh0_share"] * count)
            quota = np.array([n0, count - n0], dtype=np.int64)
        while at < count:
            seed = episode_seed(c["seed"], split, chunk, e)
            before = at
            if c["mode"] == "sampled":
                at = self._sim(name).run(seed, c["every"], arrays, at, count, self.house_index[name], quota)
            else:
                if self._enc is None:
                    self._enc = Encounters(self.cfg, self.scenes_root, [name], c["policy"])
                at = self._enc.run(seed, arrays, at, count, self.house_index[name], name)
            e += 1
            if progress is not None and at > before:
                progress(at - before)
            if quota is not None and e > _MAX_EPISODES_PER_INSTANCE * count + 1000:
                raise CollectError(
                    f"--xh0-share {c['xh0_share']}: {e} episodes in {name} gave {at} of {count} instances "
                    f"({int(quota[0])} x_h = 0 slots left): its bystanders meet at once; lower --xh0-share"
                )
            if c["mode"] == "encounters" and e > 1000 + 100 * count:
                raise CollectError(
                    f"policy {c['policy']!r} received {at} messages in {e} episodes: it meets nobody; "
                    "use another policy or --mode sampled"
                )
        return arrays


def _worker(
    w: int, config: dict, house_index, houses, scenes_root, chunks, root: str, q, parent: int
) -> None:
    """Worker process: make, write and report each of its chunks; stop when the parent is gone."""
    try:
        maker = ChunkMaker(config, house_index, houses, scenes_root)
        with _ShardWriter(root, w, lambda entry: q.put(("shard", entry))) as writer:
            for split, chunk, count in chunks:
                if os.getppid() != parent:
                    return  # the collector was killed: leave the rest to --resume
                arrays = maker.make(split, chunk, count, progress=lambda n: q.put(("progress", n)))
                if os.getppid() != parent:
                    return
                writer.submit(split, chunk, arrays)
        q.put(("done", time.process_time()))  # this worker's CPU seconds (the rate on a busy machine)
    except BaseException:  # noqa: BLE001 - reported by the parent, which stops the run
        q.put(("error", traceback.format_exc()))


class _ShardWriter:
    """Writes each finished chunk's shard in a background thread while the next chunk is simulated (the
    write is mostly fsync and sha256, both outside the GIL); one write in flight. ``done(entry)`` is
    called, in chunk order, once a shard is on disk; leaving the block waits for the last write."""

    def __init__(self, root, worker: int, done):
        self.root, self.worker, self.done = root, worker, done
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="shard-writer")
        self.pending = None

    def _finish(self) -> None:
        if self.pending is not None:
            entry, self.pending = self.pending.result(), None  # a failed write raises here
            self.done(entry)

    def submit(self, split: str, chunk: int, arrays: dict) -> None:
        self._finish()
        self.pending = self.pool.submit(cd.write_shard, self.root, split, self.worker, chunk, arrays)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        try:
            if exc_type is None:
                self._finish()
        finally:
            self.pool.shutdown(wait=True)
        return False


# --- the run ------------------------------------------------------------------------------------------------
class _Progress:
    def __init__(self, enabled: bool, total: int, done: int):
        self.enabled, self.total, self.done = enabled, total, done
        self.t0, self.new = time.perf_counter(), 0
        self.bar = None

    def __enter__(self):
        if self.enabled:
            from commnav.progress import progress_bar

            self.bar = progress_bar("[bold]instances", "rate", elapsed=False)
            self.bar.start()
            self.task = self.bar.add_task("", total=self.total, completed=self.done, rate="")
        return self

    def advance(self, n: int) -> None:
        self.new += n
        if self.bar is not None:
            rate = self.new / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.update(self.task, advance=n, rate=f"{rate:,.0f} inst/s")

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.stop()
        return False


def _prepare(opt: CollectOptions):
    from commnav.scenes.catalog import default_scenes_root, list_scenes
    from commnav.tasks.config import TaskConfig

    check_options(opt)
    scenes_root = Path(opt.scenes_root or default_scenes_root())
    cfg = TaskConfig.from_overrides(**opt.task)
    cfg.validate()
    if opt.mode == "sampled" and cfg.num_humans < 2:
        raise CollectError(
            f"sampled mode needs num_humans >= 2 (got {cfg.num_humans}): a bystander talks about another "
            "human; raise num_humans"
        )
    scenes = {s.name: s for s in list_scenes(scenes_root, opt.split, load=True)}
    if not scenes:
        raise CollectError(f"no {opt.split} houses in {scenes_root}: run `commnav scenes build`")
    houses = split_houses(list(scenes), opt.split, opt.val_houses)
    listed = [(n, s) for s in cd.DATA_SPLITS for n in houses[s]]
    manifest_houses = [{"name": n, "split": s, "content_hash": scenes[n].content_hash} for n, s in listed]
    house_index = {h["name"]: i for i, h in enumerate(manifest_houses)}
    return scenes_root, cfg, houses, manifest_houses, house_index


def _versions() -> dict:
    import numpy

    from commnav.scenes import config as scene_cfg

    return {"numpy": numpy.__version__, "numba": numba.__version__, "generator": scene_cfg.GENERATOR_VERSION}


def collect(opt: CollectOptions) -> dict:
    """Run (or resume) a collection into ``opt.out``; returns the manifest plus ``wall_s`` and ``rate``."""
    scenes_root, cfg, houses, manifest_houses, house_index = _prepare(opt)
    root = Path(opt.out)
    counts = split_counts(houses, opt.instances)
    opt = replace(opt, chunk_size=resolve_chunk_size(opt.chunk_size, counts, houses))
    config = json.loads(json.dumps(opt.config(cfg)))  # as the manifest holds it (tuples -> lists)
    chunks = plan_chunks(counts, opt.chunk_size)
    manifest = {"format": cd.FORMAT, "config": config, "versions": _versions(), "houses": manifest_houses}
    done_shards: list[dict] = []
    if (root / cd.MANIFEST).exists():
        if not opt.resume:
            raise CollectError(
                f"{root} already holds a dataset: pass --resume to continue it or choose another --out"
            )
        old = cd.CommDataset(root).manifest
        if old["config"] != config or old["houses"] != manifest_houses:
            diff = sorted(k for k in config if old["config"].get(k) != config[k])
            raise CollectError(
                f"{root} was collected with other options ({', '.join(diff) or 'houses'} differ): "
                "resume with "
                "the same options, or choose another --out"
            )
        done_shards = list(old["shards"])
    elif root.exists() and any(root.iterdir()) and not opt.resume:
        raise CollectError(f"{root} exists and is not a communication dataset: choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    # Leftovers of an interrupted run: temp dirs and shards the manifest does not list are redone.
    listed = {s["name"] for s in done_shards}
    for d in (root / cd.SHARDS).glob("*/*") if (root / cd.SHARDS).is_dir() else []:
        if f"{d.parent.name}/{d.name}" not in listed:
            shutil.rmtree(d, ignore_errors=True)
    have = {(s["split"], s["chunk"]) for s in done_shards}
    todo = [c for c in chunks if (c[0], c[1]) not in have]
    manifest["shards"] = done_shards
    cd.write_manifest(root, manifest)
    done = sum(s["count"] for s in done_shards)
    total = sum(c[2] for c in chunks)
    workers = max(1, min(resolve_workers(opt.workers), len(todo)))
    t0, cpu0 = time.perf_counter(), time.process_time()
    cpu = [0.0]
    with _Progress(opt.progress, total, done) as bar:
        if workers == 1:
            maker = ChunkMaker(config, house_index, houses, scenes_root)

            def listed(entry):
                manifest["shards"].append(entry)
                cd.write_manifest(root, manifest)

            with _ShardWriter(root, 0, listed) as writer:
                for split, chunk, count in todo:
                    writer.submit(split, chunk, maker.make(split, chunk, count, progress=bar.advance))
            cpu[0] = time.process_time() - cpu0
        else:
            cpu[0] = _run_workers(
                workers, todo, config, house_index, houses, scenes_root, root, manifest, bar
            )
    wall = time.perf_counter() - t0
    made = total - done
    manifest = cd.CommDataset(root).manifest
    return {
        **manifest,
        "wall_s": wall,
        "rate": made / wall if wall > 0 else 0.0,
        "made": made,
        # CPU seconds of the work (the workers' own): on a shared machine, instances per CPU-second times
        # the cores is what the same run gets on idle cores.
        "cpu_s": cpu[0],
        "cpu_rate": made / cpu[0] if cpu[0] > 0 else 0.0,
    }


def _worker_of(chunk: tuple[str, int, int], houses: dict[str, list[str]], workers: int) -> int:
    """Worker of a chunk: by its house, so each worker builds about H / W houses."""
    split, c, _ = chunk
    names = [h for s in cd.DATA_SPLITS for h in houses[s]]
    return names.index(chunk_house(houses[split], c)) % workers


def _run_workers(workers, todo, config, house_index, houses, scenes_root, root, manifest, bar) -> float:
    """Run the chunks in worker processes; returns the CPU seconds they used."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = []
    for w in range(workers):
        mine = [c for c in todo if _worker_of(c, houses, workers) == w]
        p = ctx.Process(
            target=_worker,
            args=(w, config, house_index, houses, str(scenes_root), mine, str(root), q, os.getpid()),
            daemon=True,
        )
        p.start()
        procs.append(p)
    finished, cpu = 0, 0.0
    try:
        while finished < workers:
            try:
                kind, payload = q.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"a collect worker died (exit code {dead[0].exitcode})") from None
                continue
            if kind == "progress":
                bar.advance(payload)
            elif kind == "shard":
                manifest["shards"].append(payload)
                cd.write_manifest(root, manifest)
            elif kind == "done":
                finished += 1
                cpu += payload
            else:
                raise RuntimeError(f"a collect worker failed:\n{payload}")
    finally:
        for p in procs:
            if p.is_alive() and finished < workers:
                p.terminate()
            p.join(timeout=10)
    return cpu


# --- replay -------------------------------------------------------------------------------------------------
def replay_in_env(manifest: dict, stored: dict, scenes_root=None) -> dict:
    """`message_instance` in the env at a stored instance's step, in either mode."""
    from commnav.scenes.catalog import default_scenes_root
    from commnav.tasks.config import TaskConfig

    config = manifest["config"]
    if config["mode"] == "sampled":
        return cd.replay_sampled(manifest, stored, scenes_root)
    cfg = TaskConfig.from_overrides(**config["task"])
    house, seed, step, speaker = (
        stored["house"],
        int(stored["episode"]),
        int(stored["step"]),
        int(stored["speaker"]),
    )
    policy = make_behaviour_policy(config["policy"], cfg)
    env = encounter_env(cfg, Path(scenes_root or default_scenes_root()), [house], policy)
    try:
        out = None
        for inst in run_encounters(env, policy, house, seed, stop_step=step):
            if int(inst["step"]) == step and int(inst["speaker"]) == speaker:
                out = inst
        if out is None:
            raise cd.CommDataError(
                f"replay of episode {seed} in {house}: no message from {speaker} at step {step}"
            )
    finally:
        env.close()
    return {**out, "episode": np.int64(seed)}


def replay_instance(dataset: cd.CommDataset, split: str, index: int, scenes_root=None) -> dict:
    """`tasks.comm_data.replay_instance` for both modes (encounters: the behaviour policy drives again)."""
    stored = dataset.instance(split, index)
    return cd.replay_result(stored, replay_in_env(dataset.manifest, stored, scenes_root))


# --- language subset ----------------------------------------------------------------------------------------
#: Default training rows of a language subset: the paper's 7,000 verbalised instances.
DEFAULT_LANGUAGE_INSTANCES = 7000


def language_counts(counts: dict[str, int], n: int | None, n_val: int | None = None) -> dict[str, int]:
    """Rows of a language subset per data split: ``n`` train rows and ``n_val`` validation rows (None:
    as many as ``n``; ``n`` None: every instance), each capped at the split's size."""
    for flag, v in (("--verbalise-instances", n), ("--verbalise-val", n_val)):
        if v is not None and v < 0:
            raise CollectError(f"{flag} must be >= 0 (got {v})")
    want = {"train": n, "val": n if n_val is None else n_val}
    return {s: counts.get(s, 0) if want[s] is None else min(int(want[s]), counts.get(s, 0)) for s in want}


def write_language(
    root: Path,
    name: str,
    seed: int = 0,
    n: int | None = None,
    verbaliser_kwargs: dict | None = None,
    n_val: int | None = None,
) -> list[Path]:
    """language/<name>.jsonl (train) and language/<name>.val.jsonl: ``n`` seeded train instances and
    ``n_val`` validation ones (`language_counts`), verbalised by `tasks.verbalise.verbalise_split` (the
    contract's rows; resumable). Only the subset is phrased, never the whole dataset."""
    from commnav.tasks.config import TaskConfig
    from commnav.tasks.verbalise import make_verbaliser, verbalise_split

    ds = cd.CommDataset(root)
    cfg = TaskConfig.from_overrides(**ds.manifest["config"]["task"])
    rows = language_counts({s: ds.count(s) for s in cd.DATA_SPLITS}, n, n_val)
    v = make_verbaliser(name, cfg=cfg, **(verbaliser_kwargs or {}))
    paths = []
    for split in cd.DATA_SPLITS:
        if rows[split] == 0:
            continue
        out = Path(root) / "language" / (f"{name}.jsonl" if split == "train" else f"{name}.{split}.jsonl")
        verbalise_split(ds, split, v, rows[split], seed, out)
        paths.append(out)
    return paths


# --- bench --------------------------------------------------------------------------------------------------
def bench_collect(
    instances: int = 200_000,
    workers: int | None = None,
    every: int = DEFAULT_EVERY,
    scenes_root=None,
    out=None,
) -> dict:
    """Sampled-mode instances/s (all workers, wall clock incl. start-up and writing) and a one-process
    profile of where an instance's time goes."""

    from commnav.scenes.catalog import default_scenes_root, list_scenes
    from commnav.tasks.config import TaskConfig

    workers = workers or os.cpu_count() or 1
    scenes_root = Path(scenes_root or default_scenes_root())
    # Profile: one house, one episode, phase by phase (same process; JIT already loaded).
    cfg = TaskConfig()
    scene = list_scenes(scenes_root, "train", load=True)[0]
    sim = CrowdOnly(scene, cfg)
    arrays = cd.empty_arrays(cfg.max_episode_steps * cfg.num_humans**2 // every + 8, cfg.path_length)
    sim.run(1, every, arrays, 0, len(arrays["x_h"]), 0)  # JIT load / warm-up
    t0 = time.perf_counter()
    n = sim.run(2, every, arrays, 0, len(arrays["x_h"]), 0)
    t_episode = time.perf_counter() - t0
    sim.crowd.reset(
        sim.crowd.positions.copy(),
        sim.crowd.yaws.copy(),
        np.random.default_rng(0),
        np.ones(cfg.num_humans, bool),
    )
    t0 = time.perf_counter()
    for _ in range(cfg.max_episode_steps):
        sim.crowd.step(NO_ROBOT, (0.0, 0.0))
    t_crowd = time.perf_counter() - t0
    # A full chunk's shard (the episode's rows repeated): fsync and checksums included.
    big = {k: np.resize(v[:n], (DEFAULT_CHUNK, *v.shape[1:])) for k, v in arrays.items()}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        cd.write_shard(tmp, "train", 0, 0, big)
    t_write = (time.perf_counter() - t0) * n / DEFAULT_CHUNK
    steps = cfg.max_episode_steps
    print(
        f"one process, {scene.name}, {cfg.num_humans} humans, every {every}: "
        f"episode {t_episode * 1e3:.0f} ms "
        f"-> {n} instances ({n / t_episode:,.0f} inst/s); crowd step {t_crowd / steps * 1e6:.1f} us "
        f"({t_crowd / t_episode:.0%}), comm rules + emit {(t_episode - t_crowd) / steps * 1e6:.1f} us/step; "
        f"shard write {t_write / n * 1e6:.2f} us/instance"
    )
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(out) if out else Path(tmp) / "bench"
        res = collect(
            CollectOptions(
                out=target,
                instances=instances,
                every=every,
                workers=workers,
                scenes_root=scenes_root,
                progress=False,
            )
        )
    print(
        f"collect --mode sampled --instances {instances} --every {every} --workers {workers}: "
        f"{res['wall_s']:.1f} s wall, {res['rate']:,.0f} instances/s (goal >= 20,000); "
        f"{res['cpu_rate']:,.0f} instances per CPU-second ({res['cpu_s']:.1f} CPU s in the workers, "
        f"incl. start-up), i.e. ~{res['cpu_rate'] * workers:,.0f} instances/s on {workers} idle cores; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    return {**{k: res[k] for k in ("rate", "wall_s", "cpu_s", "cpu_rate")}, "profile_rate": n / t_episode}


__all__ = [
    "CollectError",
    "CollectOptions",
    "bench_collect",
    "collect",
    "replay_in_env",
    "replay_instance",
    "write_language",
]
