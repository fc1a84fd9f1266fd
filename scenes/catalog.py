"""The house catalogue: build the splits (`build_scenes`, what `commnav scenes build` runs), load one
house (`load_scene`), list them (`list_scenes`) and show one (`show_scene`).

Houses live in `<root>/<name>/` (docs/DESIGN.md); `<root>/manifest.json` lists them. Generated houses
are `train_000`, `test_011`, ... with seed SPLIT_SEED_BASE[split] + base_seed * 1000 + index (houses
past the first 1000 of a split: `house_seed`), so splits never share a seed; imported meshes become
`import_<stem>` (split "import"). A house already built with the same inputs (same generator version
and seed, or the same source file, scale and up axis) and an intact content hash is skipped, so an
interrupted build resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from commnav.cores import resolve_workers
from commnav.fileio import atomic_write_bytes
from commnav.scenes.builder import HOUSE_FILES, build_house, content_hash, json_bytes
from commnav.scenes.config import (
    DEFAULT_SPLIT_COUNTS,
    GENERATOR_VERSION,
    IMPORTER_VERSION,
    MAX_OUTER_DOOR_WIDTH,
    SCENES_ENV_VAR,
    SPLIT_SEED_BASE,
    USER_SCENES_SUBDIR,
)
from commnav.scenes.importer import SceneError, SceneWarning, check_floorplan_path, load_floorplan_mesh
from commnav.scenes.navgrid import NavGrid

SPLITS = tuple(DEFAULT_SPLIT_COUNTS)
#: What split="all" builds (val only when asked for).
ALL_SPLITS = ("train", "test")
IMPORT_SPLIT = "import"
MANIFEST = "manifest.json"
_MANIFEST_FORMAT = 1
#: Seeds of consecutive base seeds stay apart by this much: the first 1000 houses of a split.
_SEEDS_PER_BASE = 1000
#: Houses past the first _SEEDS_PER_BASE of a split take their seeds from a second range above every
#: first-range seed, one block per split and base seed, so (split, base seed, index) -> seed stays
#: one-to-one and the first 1000 keep theirs (docs/SCENES.md "Building many houses").
_LARGE_SEED_START = 10**12
_LARGE_SEEDS_PER_SPLIT = 10**11
_MAX_HOUSES_PER_SPLIT = 10**6
_MAX_LARGE_BASE_SEED = _LARGE_SEEDS_PER_SPLIT // _MAX_HOUSES_PER_SPLIT - 1


@dataclass
class SceneAsset:
    """A built house, loaded: paths, meta.json, the navigation and occupancy grids, collision boxes."""

    name: str
    folder: Path
    xml_path: Path  # scene.xml (house + robot + humans)
    house_xml_path: Path  # house.xml (arena only)
    meta: dict
    navgrid: NavGrid
    occupancy: NavGrid
    boxes: list[dict] = field(default_factory=list)

    @property
    def split(self) -> str:
        return self.meta["split"]

    @property
    def seed(self) -> int | None:
        return self.meta.get("seed")

    @property
    def spawn(self) -> dict:
        return self.meta["spawn"]

    @property
    def content_hash(self) -> str:
        return self.meta["content_hash"]


def default_scenes_root() -> Path:
    """Where houses live unless told: $COMMNAV_SCENES, else the user data folder
    ($XDG_DATA_HOME/commnav/scenes, default ~/.local/share/commnav/scenes): the same from any folder, so a
    script or notebook anywhere finds what `commnav scenes build` wrote."""
    if os.environ.get(SCENES_ENV_VAR):
        return Path(os.environ[SCENES_ENV_VAR]).expanduser()
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home).expanduser() / USER_SCENES_SUBDIR


def missing_scenes_hint(root: Path | str) -> str:
    """The one-line error for a scene folder that does not exist: where CommNav looked and how to fix it."""
    return (
        f"scene folder {root} not found: run `commnav scenes build` (it writes {default_scenes_root()}), "
        f"or point ${SCENES_ENV_VAR} / --scenes at a folder of built houses"
    )


# --- building --------------------------------------------------------------------------------------
def house_seed(split: str, index: int, base_seed: int = 0) -> int:
    """Seed of house `index` of `split` (disjoint ranges per split): SPLIT_SEED_BASE[split] + base_seed *
    1000 + index for the first 1000 houses, a second range above those for the rest (module constants)."""
    if split not in SPLIT_SEED_BASE:
        raise ValueError(f"unknown split '{split}': use one of {', '.join(SPLIT_SEED_BASE)}")
    if not 0 <= index < _MAX_HOUSES_PER_SPLIT:
        raise ValueError(
            f"house index {index} out of range: a split holds at most {_MAX_HOUSES_PER_SPLIT:,} houses"
        )
    if index < _SEEDS_PER_BASE:
        return SPLIT_SEED_BASE[split] + base_seed * _SEEDS_PER_BASE + index
    if not 0 <= base_seed <= _MAX_LARGE_BASE_SEED:
        raise ValueError(
            f"--seed {base_seed} is too large for a split of more than {_SEEDS_PER_BASE} houses: use a base "
            f"seed of at most {_MAX_LARGE_BASE_SEED}"
        )
    rank = list(SPLIT_SEED_BASE).index(split)
    return _LARGE_SEED_START + rank * _LARGE_SEEDS_PER_SPLIT + base_seed * _MAX_HOUSES_PER_SPLIT + index


def build_scenes(
    out: Path | str | None = None,
    split: str = "all",
    count: int | None = None,
    seed: int = 0,
    from_mesh: list[Path] | None = None,
    scale: float = 1.0,
    up_axis: str = "auto",
    force: bool = False,
    workers: int = 0,
    strict: bool = False,
    progress: bool = True,
    max_door_width: float | None = None,
) -> dict:
    """Build houses into `out` (default: `default_scenes_root()`) and (re)write `out/manifest.json`;
    returns the manifest.

    split: "all" (train + test), "train", "val" or "test"; count: houses per split (default
    DEFAULT_SPLIT_COUNTS); seed: base seed. from_mesh: import these floorplan meshes instead (with
    `scale`, `up_axis` "auto"|"y"|"z", `max_door_width` the widest outer opening closed as a door,
    default MAX_OUTER_DOOR_WIDTH m, and `strict` failing on disconnected free space or on floor
    inside the building's outline left outdoors). force: rebuild houses that are already valid.
    workers: processes (0 = all cores).
    The returned dict also holds "built" and "skipped" (names), which are not written to disk.
    A build in which every house fails leaves no folder it created behind.
    """
    out = Path(out) if out is not None else default_scenes_root()
    workers = resolve_workers(workers)
    if max_door_width is not None and not from_mesh:
        raise ValueError("--max-door-width applies to imported meshes only: pass --from-mesh too")
    door = MAX_OUTER_DOOR_WIDTH if max_door_width is None else float(max_door_width)
    if not (door > 0 and door < float("inf")):
        raise ValueError(
            f"--max-door-width must be a positive number of metres (got {max_door_width}): e.g. "
            f"--max-door-width {MAX_OUTER_DOOR_WIDTH:g} (the default)"
        )
    jobs = (
        _import_jobs(from_mesh, scale, up_axis, strict, door)
        if from_mesh
        else _generated_jobs(split, count, seed)
    )
    created = _missing_folders(out)
    out.mkdir(parents=True, exist_ok=True)
    for job in jobs:
        job.update(out=str(out), force=bool(force))

    n_proc = min(len(jobs), workers)
    started = time.perf_counter()
    results: list[dict] = []
    manifest: dict = {}
    # A house that fails does not stop the others, and manifest.json always lists what is on disk:
    # it is written in `finally`, even when a worker dies of something unexpected.
    try:
        with _progress_bar(progress, len(jobs)) as advance:
            if n_proc <= 1:
                for job in jobs:
                    results.append(_run_job_safely(job))
                    advance(results[-1])
            else:
                ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
                with ctx.Pool(n_proc) as pool:
                    for result in pool.imap_unordered(_run_job_safely, jobs):
                        results.append(result)
                        advance(result)
    finally:
        done = [r for r in results if r["status"] != "failed"]
        if done or len(done) == len(jobs) or (out / MANIFEST).is_file():
            manifest = _update_manifest(out, done)
        else:
            _remove_if_empty(created)
    for result in results:
        for msg in result["warnings"]:
            warnings.warn(msg, SceneWarning, stacklevel=2)
    failed = sorted((r for r in results if r["status"] == "failed"), key=lambda r: r["name"])
    if failed:
        if len(failed) == 1 and len(jobs) == 1:
            raise SceneError(failed[0]["error"])
        kept = f" (the other {len(done)} are built and in {out / MANIFEST})" if done else ""
        raise SceneError(
            f"{len(failed)} of {len(jobs)} houses failed{kept}: "
            + "; ".join(
                r["error"] if r["error"].startswith(r["name"]) else f"{r['name']}: {r['error']}"
                for r in failed
            )
        )
    manifest = dict(manifest)
    manifest["built"] = sorted(r["name"] for r in results if r["status"] == "built")
    manifest["skipped"] = sorted(r["name"] for r in results if r["status"] == "skipped")
    manifest["seconds"] = round(time.perf_counter() - started, 2)
    if progress:
        print(
            f"{len(manifest['built'])} houses built, {len(manifest['skipped'])} already valid, in "
            f"{manifest['seconds']:.1f} s with {n_proc} worker(s) -> {out}"
        )
    return manifest


def _generated_jobs(split: str, count: int | None, seed: int) -> list[dict]:
    if split == "all":
        splits = ALL_SPLITS
    elif split in SPLITS:
        splits = (split,)
    else:
        raise ValueError(f"unknown split '{split}' (--split): use all, {', '.join(SPLITS)}")
    if count is not None and count < 0:
        raise ValueError(f"--count must be >= 0 (got {count})")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed must be a non-negative integer (got {seed!r})")
    jobs = []
    for s in splits:
        n = DEFAULT_SPLIT_COUNTS[s] if count is None else count
        for i in range(n):
            jobs.append(
                {"kind": "generated", "name": f"{s}_{i:03d}", "split": s, "seed": house_seed(s, i, seed)}
            )
    return jobs


def _missing_folders(path: Path) -> list[Path]:
    """`path` and its ancestors that do not exist yet, deepest first (what mkdir(parents=True) makes)."""
    missing = []
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def _remove_if_empty(folders: list[Path]) -> None:
    """Remove the folders this build created (deepest first) when nothing was left in them."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:  # not empty, or already gone: keep what is there
            return


def _import_jobs(
    paths: list[Path], scale: float, up_axis: str, strict: bool, max_door_width: float
) -> list[dict]:
    """One job per mesh; every path is checked (exists, is a file, known format) before any is built."""
    jobs, names = [], {}
    for p in paths:
        p = Path(p)
        check_floorplan_path(p)
        name = "import_" + (re.sub(r"[^a-z0-9_]+", "_", p.stem.lower()).strip("_") or "mesh")
        if name in names:
            raise SceneError(f"{p} and {names[name]} would both be house '{name}': rename one of the files")
        names[name] = p
        jobs.append(
            {
                "kind": "imported",
                "name": name,
                "split": IMPORT_SPLIT,
                "seed": None,
                "path": str(p),
                "scale": float(scale),
                "up_axis": up_axis,
                "strict": bool(strict),
                "max_door_width": max_door_width,
            }
        )
    return jobs


def _run_job_safely(job: dict) -> dict:
    """`_run_job`, with a bad-input error (SceneError) returned as a "failed" result."""
    try:
        return _run_job(job)
    except SceneError as exc:
        return {"name": job["name"], "status": "failed", "error": str(exc), "warnings": []}


def _run_job(job: dict) -> dict:
    """Build one house (or skip it when already valid); runs in a worker process."""
    from commnav.scenes.generator import generate_floorplan

    folder = Path(job["out"]) / job["name"]
    if job["kind"] == "generated":
        source = {"kind": "generated"}
    else:
        path = Path(job["path"])
        if not path.is_file():
            raise SceneError(f"floorplan mesh {path} not found: check the path")
        source = {
            "kind": "imported",
            "file": path.name,
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "scale": job["scale"],
            "up_axis": job["up_axis"],
            "max_door_width": job["max_door_width"],
            "importer": IMPORTER_VERSION,
        }
    expected = {"split": job["split"], "seed": job["seed"], "source": source}
    if not job["force"] and is_valid_house(folder, expected):
        meta = json.loads((folder / "meta.json").read_text())
        return _result(meta, "skipped", [])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SceneWarning)
        if job["kind"] == "generated":
            plan = generate_floorplan(job["seed"])
            meta = build_house(
                plan.mesh(),
                folder,
                name=job["name"],
                split=job["split"],
                seed=job["seed"],
                source=source,
                layout=plan.to_meta(),
                strict=True,
            )
        else:
            mesh = load_floorplan_mesh(job["path"], scale=job["scale"], up_axis=job["up_axis"])
            meta = build_house(
                mesh,
                folder,
                name=job["name"],
                split=job["split"],
                seed=None,
                source=source,
                strict=job["strict"],
                max_door_width=job["max_door_width"],
            )
    return _result(meta, "built", [str(w.message) for w in caught if issubclass(w.category, SceneWarning)])


def _result(meta: dict, status: str, warns: list[str]) -> dict:
    return {
        "name": meta["name"],
        "split": meta["split"],
        "seed": meta["seed"],
        "content_hash": meta["content_hash"],
        "source": meta["source"]["kind"],
        "status": status,
        "warnings": warns,
    }


def is_valid_house(folder: Path, expected: dict | None = None) -> bool:
    """True when `folder` holds every house file, its content hash checks out and (if given) it was built
    from `expected` {"split", "seed", "source"} with the current GENERATOR_VERSION."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "meta.json").read_text())
        if any(not (folder / f).is_file() for f in HOUSE_FILES):
            return False
        if meta.get("generator_version") != GENERATOR_VERSION:
            return False
        if expected is not None and any(meta.get(k) != v for k, v in expected.items()):
            return False
        return meta.get("content_hash") == content_hash(folder, meta)
    except (OSError, ValueError, KeyError):
        return False


def _update_manifest(out: Path, results: list[dict]) -> dict:
    """Merge this build's houses into manifest.json (entries of other splits stay if their folder does)."""
    path = out / MANIFEST
    entries = {}
    if path.is_file():
        try:
            for e in json.loads(path.read_text()).get("houses", []):
                if (out / e["name"] / "meta.json").is_file():
                    entries[e["name"]] = e
        except (ValueError, KeyError, TypeError):
            entries = {}  # a corrupt manifest is rebuilt from this build
    for r in results:
        entries[r["name"]] = {k: r[k] for k in ("name", "split", "seed", "content_hash", "source")}
    manifest = {
        "format": _MANIFEST_FORMAT,
        "generator_version": GENERATOR_VERSION,
        "houses": [entries[k] for k in sorted(entries)],
    }
    atomic_write_bytes(path, json_bytes(manifest))
    return manifest


class _progress_bar:
    """A rich progress bar (or nothing): `with _progress_bar(on, total) as advance: advance(result)`."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total, self.bar = enabled and total > 0, total, None

    def __enter__(self):
        if not self.enabled:
            return lambda result: None
        from commnav.progress import progress_bar

        self.bar = progress_bar("[bold]houses", "house", remaining=False)
        self.bar.start()
        task = self.bar.add_task("", total=self.total, house="")

        def advance(result: dict) -> None:
            self.bar.update(task, advance=1, house=f"{result['name']} ({result['status']})")

        return advance

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.stop()
        return False


# --- loading ---------------------------------------------------------------------------------------
def load_scene(folder: Path | str) -> SceneAsset:
    """Load a built house folder; a missing or damaged one raises SceneError saying how to rebuild it."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"scene folder {folder} missing: run `commnav scenes build`")
    missing = [f for f in (*HOUSE_FILES, "meta.json") if not (folder / f).is_file()]
    if missing:
        raise SceneError(
            f"scene folder {folder} is incomplete (missing {', '.join(missing)}): "
            "run `commnav scenes build --force`"
        )
    try:
        meta = json.loads((folder / "meta.json").read_text())
        navgrid = NavGrid.load(folder, "navgrid")
        occupancy = NavGrid.load(folder, "occupancy")
        boxes = list(meta["boxes"])
        name = meta["name"]
    except (OSError, ValueError, KeyError) as exc:
        raise SceneError(
            f"scene folder {folder} is corrupt ({type(exc).__name__}: "
            f"{exc}): run `commnav scenes build --force`"
        ) from exc
    return SceneAsset(
        name=name,
        folder=folder,
        xml_path=folder / "scene.xml",
        house_xml_path=folder / "house.xml",
        meta=meta,
        navgrid=navgrid,
        occupancy=occupancy,
        boxes=boxes,
    )


def list_scenes(root: Path | str | None = None, split: str | None = None, load: bool = False) -> list:
    """Names of the houses under `root` (default `default_scenes_root()`), sorted; only those of `split`
    unless it is None or "all"; SceneAssets instead of names when `load`.

    The one scene listing (the env, episode sets and benchmarks all use it). A house is a folder with a
    readable meta.json, and its split is the one meta.json records: the folders on disk are the truth,
    so a manifest.json left behind by an interrupted or edited build can never list a house that is
    gone or miss one that is there."""
    root = Path(root) if root is not None else default_scenes_root()
    if not root.is_dir():
        raise SceneError(f"scenes folder {root} missing: run `commnav scenes build`")
    valid = (*SPLITS, IMPORT_SPLIT)
    if split is not None and split != "all" and split not in valid:
        raise ValueError(f"unknown split '{split}': use all or one of {', '.join(valid)}")
    names = []
    for meta_path in sorted(root.glob("*/meta.json")):
        try:
            house_split = json.loads(meta_path.read_text())["split"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a damaged folder is not a house; load_scene names it when asked for by name
        if split in (None, "all") or house_split == split:
            names.append(meta_path.parent.name)
    return [load_scene(root / n) for n in names] if load else names


def show_scene(
    name_or_path: str | Path, root: Path | str | None = None, out: Path | str | None = None
) -> tuple[dict, Path]:
    """(meta dict, preview path) of a house given by folder path or by name under `root` (default
    `default_scenes_root()`): with `out`, a preview with a colour legend written there
    (`preview.render_preview_with_legend`), else the house's own preview.png."""
    from commnav.scenes.preview import render_preview_with_legend

    candidate = Path(name_or_path)
    root = Path(root) if root is not None else default_scenes_root()
    folder = candidate if candidate.is_dir() else root / str(name_or_path)
    scene = load_scene(folder)
    if out is None:
        return scene.meta, folder / "preview.png"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, render_preview_with_legend(folder, scene.meta))
    return scene.meta, out
