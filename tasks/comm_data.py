"""The communication dataset (docs/COMM.md): one instance = a bystander's S and where the target really is.

Frames (docs/TASK.md §1): every spatial field of an instance is in the SPEAKER's egocentric frame at the
instance's step (origin at its ground position, +x its heading, +y its left, +z up; world z kept), exactly
what the robot would receive (`tasks.comm.CommState.message`); only ``speaker_pose`` / ``target_pose`` are
world (x, y, yaw).

Fields of N instances (``FIELDS``; P = ``TaskConfig.path_length``, recorded in the manifest config):

    x_h (N,) float32 0/1 | x_t (N,) float32 steps | x_l (N,3) | x_d (N,3) | x_p (N,P,3) oldest first
    target (N,3) float32   the target's TRUE position now, speaker frame (the regression target)
    house (N,) int32 index into manifest["houses"] | episode (N,) int64 the episode's seed
    step (N,) int32 | speaker (N,) int16 | target_id (N,) int16 which human is the target
    speaker_pose (N,3) float64 world | target_pose (N,3) float64 world

``target_id`` is not in the contract's first list: sampled mode takes every human in turn as the target of
one crowd simulation, so the replay needs to know which one (see /work/notes/COMM_DATA_CONTRACT.md).

Storage: numpy ``.npy`` files, one per field, in a shard directory ``shards/<split>/wWW_cCCCC/``
(`np.load(mmap_mode="r")`: zero-copy, no extra dependency, one file per field so a reader maps only the
fields it trains on). A shard is written to a temporary directory and renamed into place; then the
manifest (counts, config, houses, sha256 of every file) is rewritten atomically. The manifest is the
truth: a shard on disk but not in it is an interrupted write and is redone by ``--resume``. Shard entries
also count their x_h = 0 instances (``"xh0"``) and the manifest sums them per split (``"xh0"``), absent
in datasets written before the count.

Public API: `message_instance` (the one way to read an instance from a running world), `CommDataset` /
`CommDataError` (the reader), `write_shard` / `write_manifest` (the collector's writers) and
`replay_instance` (check a stored instance against the simulator).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np

from commnav.fileio import atomic_write_bytes, file_sha256, make_temp_dir
from commnav.tasks import comm as comm_lib

FORMAT = "commnav-comm-v1"
MANIFEST = "manifest.json"
SHARDS = "shards"
DATA_SPLITS = ("train", "val")

#: Field -> (dtype, shape after N; "P" = path_length). The order is the order of the shard files.
FIELDS: dict[str, tuple[type, tuple]] = {
    "x_h": (np.float32, ()),
    "x_t": (np.float32, ()),
    "x_l": (np.float32, (3,)),
    "x_d": (np.float32, (3,)),
    "x_p": (np.float32, ("P", 3)),
    "target": (np.float32, (3,)),
    "house": (np.int32, ()),
    "episode": (np.int64, ()),
    "step": (np.int32, ()),
    "speaker": (np.int16, ()),
    "target_id": (np.int16, ()),
    "speaker_pose": (np.float64, (3,)),
    "target_pose": (np.float64, (3,)),
}
#: The message S itself (what a COMM module reads).
S_FIELDS = ("x_h", "x_t", "x_l", "x_d", "x_p")


class CommDataError(ValueError):
    """A communication dataset that cannot be used as it is (missing, corrupt, truncated, other options)."""


def field_shape(name: str, path_length: int) -> tuple[int, ...]:
    return tuple(path_length if s == "P" else s for s in FIELDS[name][1])


def empty_arrays(n: int, path_length: int) -> dict[str, np.ndarray]:
    """Zeroed arrays for n instances, one per field."""
    return {k: np.zeros((n, *field_shape(k, path_length)), dtype=dt) for k, (dt, _) in FIELDS.items()}


# --- reading an instance from the simulator ---------------------------------------------------------
def message_instance(world, speaker: int) -> dict:
    """The instance of ``speaker`` now: its S as the robot would receive it (``world.comm.message``) and
    the target's true position in the speaker's frame, plus the bookkeeping to replay it.

    ``world`` is a `tasks.world.CommNavWorld` after reset/step (the gymnasium env's ``env.unwrapped.world``).
    Returns the ``FIELDS`` as numpy values of their dtypes (one instance: no leading N), except ``house``,
    which is the house NAME here (a dataset stores the index into its manifest's houses), and
    ``episode_id``, the episode's id string. The target (``world.episode.target_index``) keeps no S:
    asking for it raises ValueError.
    """
    msg = world.comm.message(speaker)
    target = int(world.episode.target_index)
    tx, ty = (float(v) for v in world.crowd.positions[target])
    tyaw = float(world.crowd.yaws[target])
    sx, sy, syaw = msg.speaker_pose
    # The target's position as a human position is held everywhere in the task: z = 0 (the floor).
    true = comm_lib.to_egocentric((tx, ty, 0.0), (sx, sy), syaw)
    return {
        "x_h": np.float32(msg.x_h),
        "x_t": np.float32(msg.x_t),
        "x_l": np.asarray(msg.x_l, dtype=np.float32),
        "x_d": np.asarray(msg.x_d, dtype=np.float32),
        "x_p": np.asarray(msg.x_p, dtype=np.float32),
        "target": true.astype(np.float32),
        "house": world.scene.name,
        "episode_id": world.episode.episode_id,
        "step": np.int32(msg.step),
        "speaker": np.int16(speaker),
        "target_id": np.int16(target),
        "speaker_pose": np.array([sx, sy, syaw], dtype=np.float64),
        "target_pose": np.array([tx, ty, tyaw], dtype=np.float64),
    }


# --- writing -------------------------------------------------------------------------------------------
def _save_npy(path: Path, a: np.ndarray) -> str:
    """np.save's bytes (format 1.0 header, C order), hashed while written (no second read); fsynced."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, np.lib.format.header_data_from_array_1_0(a))
    h = hashlib.sha256(head.getvalue())
    data = memoryview(a).cast("B")
    h.update(data)
    with open(path, "wb") as f:
        f.write(head.getvalue())
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return h.hexdigest()


def shard_name(split: str, worker: int, chunk: int) -> str:
    """``<split>/wWW_cCCCC``: the shard's directory under ``shards/`` and its name in the manifest."""
    return f"{split}/w{worker:02d}_c{chunk:04d}"


def write_shard(root: Path | str, split: str, worker: int, chunk: int, arrays: dict[str, np.ndarray]) -> dict:
    """Write one shard atomically (temp dir + rename) and return its manifest entry."""
    root = Path(root)
    name = shard_name(split, worker, chunk)
    final = root / SHARDS / name
    final.parent.mkdir(parents=True, exist_ok=True)
    n = len(arrays["x_h"])
    missing = [k for k in FIELDS if k not in arrays]
    if missing:
        raise ValueError(f"shard {name} lacks fields {missing}: build it with empty_arrays()")
    tmp = make_temp_dir(final.parent, prefix=f".tmp-{final.name}-")
    files = {}
    try:
        for k, (dt, _) in FIELDS.items():
            a = np.ascontiguousarray(arrays[k], dtype=dt)
            if len(a) != n:
                raise ValueError(f"shard {name}: field {k} has {len(a)} rows, x_h has {n}")
            files[f"{k}.npy"] = _save_npy(tmp / f"{k}.npy", a)
        if final.exists():  # a complete shard the manifest did not list (killed before the manifest write)
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    xh0 = int(np.count_nonzero(np.asarray(arrays["x_h"]) == 0))
    return {"name": name, "split": split, "chunk": int(chunk), "count": int(n), "xh0": xh0, "files": files}


def write_json_atomic(path: Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode(), fsync=True)


def write_manifest(root: Path | str, manifest: dict) -> None:
    """Rewrite the manifest atomically; ``splits`` (instances per split) follow the shards listed."""
    # Chunk order, not name order: the worker in a shard's name depends on --workers, the data must not.
    shards = sorted(manifest["shards"], key=lambda s: (DATA_SPLITS.index(s["split"]), s["chunk"]))
    manifest = {**manifest, "format": FORMAT, "shards": shards}
    manifest["splits"] = {s: sum(x["count"] for x in shards if x["split"] == s) for s in DATA_SPLITS}
    # x_h = 0 instances per split (the unseen-target case; shards written before this count carry none)
    if all("xh0" in x for x in shards):
        manifest["xh0"] = {s: sum(x["xh0"] for x in shards if x["split"] == s) for s in DATA_SPLITS}
    else:
        manifest.pop("xh0", None)
    write_json_atomic(Path(root) / MANIFEST, manifest)


# --- reading -------------------------------------------------------------------------------------------
def _npy_header(path: Path) -> tuple[tuple, np.dtype, int]:
    """(shape, dtype, data offset) of an .npy file, without reading its data."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read(f)
        if fortran:
            raise ValueError("Fortran-ordered array")
        return shape, dtype, f.tell()


class CommDataset:
    """Reader of a dataset written by `commnav collect` (``data/comm/<name>``).

    ``load(split)`` concatenates the split's shards into memory; ``iter_shards(split)`` yields each shard's
    fields memory-mapped (read-only) for streaming over data larger than memory. Every shard is checked
    against the manifest first (present, every file's size and shape; with ``verify`` its sha256): a
    missing, truncated or corrupt shard raises `CommDataError` naming it and the fix, never trains.
    """

    def __init__(self, root: Path | str):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise CommDataError(
                f"no {MANIFEST} in {self.root}: collect the dataset with `commnav collect --out {self.root}`"
            )
        try:
            self.manifest = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise CommDataError(
                f"{path} is unreadable ({type(exc).__name__}): rebuild it with `commnav collect --out "
                f"{self.root} --resume`"
            ) from None
        if self.manifest.get("format") != FORMAT:
            raise CommDataError(
                f"{path} has format {self.manifest.get('format')!r}, this reader reads {FORMAT!r}: "
                "collect the dataset again with this version"
            )
        self.path_length = int(self.manifest["config"]["task"]["path_length"])

    # --- description ---------------------------------------------------------------------------
    @property
    def houses(self) -> list[dict]:
        return self.manifest["houses"]

    def house_names(self) -> list[str]:
        return [h["name"] for h in self.houses]

    def count(self, split: str) -> int:
        return int(self.manifest["splits"].get(split, 0))

    def shards(self, split: str) -> list[dict]:
        self._check_split(split)
        return sorted((s for s in self.manifest["shards"] if s["split"] == split), key=lambda s: s["chunk"])

    def _check_split(self, split: str) -> None:
        if split not in DATA_SPLITS:
            raise ValueError(f"unknown split {split!r}: a communication dataset has {', '.join(DATA_SPLITS)}")

    # --- one shard ---------------------------------------------------------------------------
    def _fix(self) -> str:
        return f"run `commnav collect --out {self.root} --resume` with the same options to redo it"

    def check_shard(self, shard: dict, fields=None, verify: bool = True) -> None:
        """Raise CommDataError unless the shard's files are there, complete and (verify) unchanged."""
        folder = self.root / SHARDS / shard["name"]
        name = shard["name"]
        for k in fields or FIELDS:
            fname = f"{k}.npy"
            path = folder / fname
            if not path.is_file():
                raise CommDataError(f"shard {name} is missing {fname} ({path}): {self._bad_shard_fix(shard)}")
            try:
                shape, dtype, offset = _npy_header(path)
            except (OSError, ValueError) as exc:
                raise CommDataError(
                    f"shard {name}: {fname} has a corrupt header ({exc}): {self._bad_shard_fix(shard)}"
                ) from None
            expected = (shard["count"], *field_shape(k, self.path_length))
            if tuple(shape) != expected or dtype != np.dtype(FIELDS[k][0]):
                raise CommDataError(
                    f"shard {name}: {fname} holds {dtype}{list(shape)}, expected "
                    f"{np.dtype(FIELDS[k][0])}{list(expected)}: {self._bad_shard_fix(shard)}"
                )
            size = path.stat().st_size
            want = offset + int(np.prod(expected)) * dtype.itemsize
            if size != want:
                raise CommDataError(
                    f"shard {name}: {fname} is truncated or padded ({size} bytes, expected {want}): "
                    f"{self._bad_shard_fix(shard)}"
                )
            if verify and file_sha256(path) != shard["files"][fname]:
                raise CommDataError(
                    f"shard {name}: {fname} does not match its manifest checksum (corrupt): "
                    f"{self._bad_shard_fix(shard)}"
                )

    def _bad_shard_fix(self, shard: dict) -> str:
        return (
            f"delete {self.root / SHARDS / shard['name']} and run `commnav collect --out {self.root} "
            "--resume` with the same options to redo it"
        )

    def open_shard(self, shard: dict, fields=None, verify: bool = True) -> dict[str, np.ndarray]:
        """The shard's fields, memory-mapped read-only (checked first)."""
        fields = list(fields or FIELDS)
        self.check_shard(shard, fields, verify)
        folder = self.root / SHARDS / shard["name"]
        return {k: np.load(folder / f"{k}.npy", mmap_mode="r") for k in fields}

    def iter_shards(self, split: str, fields=None, verify: bool = True):
        for shard in self.shards(split):
            yield shard, self.open_shard(shard, fields, verify)

    # --- a whole split ---------------------------------------------------------------------------
    def load(
        self, split: str, fields=None, max_instances: int | None = None, verify: bool = True
    ) -> dict[str, np.ndarray]:
        """The split's instances (first ``max_instances``), field -> array, in shard order."""
        fields = list(fields or FIELDS)
        unknown = sorted(set(fields) - FIELDS.keys())
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}: a communication dataset has {list(FIELDS)}")
        shards = self.shards(split)
        total = sum(s["count"] for s in shards)
        n = total if max_instances is None else min(int(max_instances), total)
        out = {k: np.empty((n, *field_shape(k, self.path_length)), dtype=FIELDS[k][0]) for k in fields}
        at = 0
        for shard in shards:
            if at >= n:
                break
            arrays = self.open_shard(shard, fields, verify)
            take = min(shard["count"], n - at)
            for k in fields:
                out[k][at : at + take] = arrays[k][:take]
            at += take
        return out

    def instance(self, split: str, index: int, verify: bool = True) -> dict:
        """Row ``index`` of a split as one instance dict (numpy values; ``house`` as the house name)."""
        at = int(index)
        for shard in self.shards(split):
            if at < shard["count"]:
                arrays = self.open_shard(shard, verify=verify)
                row = {k: np.array(v[at]) for k, v in arrays.items()}
                row["house"] = self.houses[int(row["house"])]["name"]
                return row
            at -= shard["count"]
        raise IndexError(f"instance {index} out of range: split {split!r} has {self.count(split)}")


# --- replay ------------------------------------------------------------------------------------------------
def _diff(a, b) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def compare_instances(stored: dict, simulated: dict) -> dict[str, float]:
    """Max absolute difference per field (0.0 everywhere = the same instance)."""
    out = {}
    for k in FIELDS:
        if k == "house":
            out[k] = 0.0 if stored[k] == simulated[k] else math.inf
        elif k == "episode":
            continue
        else:
            out[k] = _diff(stored[k], simulated[k])
    return out


def sampled_episode(scene, geodesic, cfg, seed: int):
    """The episode of a sampled-mode instance (``episode`` = its seed): the task's own sampler, then nobody
    minds the robot (the crowd-only simulation has none)."""

    from commnav.tasks.episodes import sample_episode

    ep = sample_episode(
        scene, geodesic, cfg.num_humans, np.random.default_rng(seed), cfg, episode_id=str(seed)
    )
    return replace(ep, ignore_robot=[True] * cfg.num_humans)


def replay_sampled(manifest: dict, stored: dict, scenes_root=None) -> dict:
    """`message_instance` in the real env at a sampled-mode instance's step: the episode rebuilt from (house,
    seed) with the instance's target, the robot parked (every human ignores it, so the crowd is the crowd-only
    simulation's), stepped through the one step path (`CommNavWorld.step`)."""

    from dm_control import mjcf

    from commnav.scenes.catalog import default_scenes_root, load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.composer_task import CommNavTask
    from commnav.tasks.config import TaskConfig

    cfg = TaskConfig.from_overrides(**manifest["config"]["task"])
    scene = load_scene(Path(scenes_root or default_scenes_root()) / stored["house"])
    # The house compiled exactly as the gymnasium env does it (CommNavEnv._load_scene).
    task = CommNavTask(
        scene, cfg, obs_mode="state", comm_mode="structured", geodesic=GeodesicService(scene.navgrid)
    )
    physics = mjcf.Physics.from_mjcf_model(task.root_entity.mjcf_model)
    task.after_compile(physics, np.random.RandomState(0))
    world = task.world
    ep = sampled_episode(scene, world.geodesic, cfg, int(stored["episode"]))
    world.reset(replace(ep, target_index=int(stored["target_id"])))
    still = np.zeros(2)
    for _ in range(int(stored["step"])):
        world.step(still)  # an episode end (a human walking into the parked robot) does not matter here
    return {**message_instance(world, int(stored["speaker"])), "episode": np.int64(stored["episode"])}


def replay_instance(dataset: CommDataset, split: str, index: int, scenes_root=None) -> dict:
    """Re-run the simulator to a stored instance's step and compare it with `message_instance` there.

    Sampled mode (`replay_sampled`). Encounters-mode instances need their behaviour policy, which lives a
    layer above the task: replay them with `eval.collect.replay_instance` (same signature and result).
    Returns {"stored", "simulated", "diff" (max abs difference per field), "match" (all zero)}.
    """
    mode = dataset.manifest["config"]["mode"]
    if mode != "sampled":
        raise CommDataError(
            f"{dataset.root} holds {mode} instances: replay them with eval.collect.replay_instance "
            "(it drives the behaviour policy)"
        )
    stored = dataset.instance(split, index)
    return replay_result(stored, replay_sampled(dataset.manifest, stored, scenes_root))


def replay_result(stored: dict, simulated: dict) -> dict:
    diff = compare_instances(stored, simulated)
    return {
        "stored": stored,
        "simulated": simulated,
        "diff": diff,
        "match": all(v == 0.0 for v in diff.values()),
    }
