"""Episodes: random ones for training, fixed versioned sets for evaluation (docs/TASK.md §2.4).

An episode fixes the house, the robot start pose, the human start poses, which human is the target,
which humans ignore the robot and the seed of the humans' waypoint choices. A set records the content
hash of every house it was sampled in, so it can never be scored on different houses by mistake.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from pathlib import Path

import numpy as np

from commnav.fileio import atomic_write_bytes
from commnav.scenes import config as scene_cfg
from commnav.scenes.importer import SceneWarning
from commnav.tasks.config import TaskConfig
from commnav.tasks.world import Episode

#: Bumped whenever the sampling below changes for the same seed.
EPISODE_SET_VERSION = 1
#: Attempts at placing agents before a house is declared unable to host an episode.
MAX_PLACEMENT_TRIES = 500
#: Fixed evaluation sets shipped with the package (built by `commnav episodes build`).
SHIPPED_DIR = Path(__file__).parent / "data"
#: Episodes in a set unless asked otherwise (the paper's test set: 400 over 12 houses).
DEFAULT_EPISODE_COUNT = 400
#: Own episode sets live in this folder of the scene folder they were sampled in.
EPISODES_SUBDIR = "episodes"
#: TaskConfig fields that only shape how episodes are sampled: a fixed set has them baked in (each
#: episode fixes who ignores the robot), so changing them means building another set.
SAMPLING_FIELDS = ("ignore_robot_prob",)


class EpisodeSetError(ValueError):
    """An episode set that cannot be used (missing, corrupt, or built for other houses)."""


class HouseCannotHostError(EpisodeSetError):
    """A house where no episode can be drawn (too little free space, no robot/target pair far enough)."""


class SkippedHouseWarning(SceneWarning):
    """A house of the folder left out of an episode set because it cannot host an episode."""


def sample_episode(
    scene, geodesic, num_humans: int, rng: np.random.Generator, cfg: TaskConfig, episode_id: str
) -> Episode:
    """Robot and target >= 5 m apart (geodesic); all agents in free space, >= 1 m from each other."""
    grid = scene.navgrid
    crowded = 0  # draws where the humans did not fit 1 m apart (for the error's reason)
    for _ in range(MAX_PLACEMENT_TRIES):
        robot = grid.sample_free(rng, 1)[0]
        humans: list[np.ndarray] = []
        for _k in range(num_humans):
            for _t in range(50):
                p = grid.sample_free(rng, 1)[0]
                others = [robot, *humans]
                if all(np.hypot(*(p - o)) >= scene_cfg.MIN_AGENT_SEPARATION for o in others):
                    humans.append(p)
                    break
        if len(humans) < num_humans:
            crowded += 1
            continue
        target = int(rng.integers(num_humans))
        d = geodesic.distance(robot, humans[target])
        if not (scene_cfg.MIN_ROBOT_TARGET_GEODESIC <= d < math.inf):
            continue
        yaws = rng.uniform(-math.pi, math.pi, size=num_humans + 1)
        ignore = rng.random(num_humans) < cfg.ignore_robot_prob
        return Episode(
            episode_id=episode_id,
            scene=scene.name,
            robot_start=(float(robot[0]), float(robot[1]), float(yaws[0])),
            human_starts=[
                (float(h[0]), float(h[1]), float(y)) for h, y in zip(humans, yaws[1:], strict=True)
            ],
            target_index=target,
            ignore_robot=[bool(b) for b in ignore],
            human_seed=int(rng.integers(2**31 - 1)),
        )
    why = hosting_problem(scene, geodesic, num_humans) or (
        f"{num_humans} humans did not fit {scene_cfg.MIN_AGENT_SEPARATION} m apart in {crowded} of "
        f"{MAX_PLACEMENT_TRIES} draws and no draw put the target >= {scene_cfg.MIN_ROBOT_TARGET_GEODESIC} m "
        "(geodesic) from the robot"
    )
    raise HouseCannotHostError(f"house {scene.name} cannot host an episode with {num_humans} humans: {why}")


def hosting_problem(scene, geodesic, num_humans: int) -> str | None:
    """Why `scene` can never host an episode (one clause naming the rule and the numbers), or None when
    it can. Deterministic and independent of any sampling RNG: it reads the navigation grid only."""
    grid = scene.navgrid
    free = grid.free_area
    footprint = float((scene.meta or {}).get("area") or 0.0)
    # The builder refuses less than MIN_FREE_AREA; a much smaller free area than the footprint means the
    # import lost rooms (classed outdoors, sealed), which a "larger house" would not fix.
    lost = (
        f"; only {free:.1f} of its {footprint:.0f} m^2 footprint is navigable: if rooms are missing, check "
        "the import's warnings (docs/TASK.md §2.1)"
        if footprint > 0 and free < 0.5 * footprint
        else ""
    )
    if free < scene_cfg.MIN_FREE_AREA:
        return f"its navigable free area is {free:.1f} m^2 < {scene_cfg.MIN_FREE_AREA} m^2{lost}"
    extent = geodesic_extent(grid, geodesic)
    if extent < scene_cfg.MIN_ROBOT_TARGET_GEODESIC:
        return (
            f"no robot/target pair is >= {scene_cfg.MIN_ROBOT_TARGET_GEODESIC} m apart (geodesic; its "
            f"farthest two points are {extent:.1f} m apart, {free:.1f} m^2 navigable){lost}"
        )
    return None


def geodesic_extent(grid, geodesic) -> float:
    """The geodesic distance between the two farthest points of the navigation grid, from below (a
    double sweep over cell centres: farthest from any cell, then farthest from that one; exact on most
    floor plans, never more than the true extent)."""
    cells = grid.cell_to_world(np.argwhere(grid.free))
    if len(cells) == 0:
        return 0.0
    start = cells[0]
    for _ in range(2):
        d = geodesic.distances_from(start).at(cells)
        d[~np.isfinite(d)] = -1.0
        start = cells[int(np.argmax(d))]
    return float(max(d.max(), 0.0))


def build_episode_set(
    scenes: list,
    geodesics: dict,
    count: int,
    num_humans: int,
    seed: int,
    cfg: TaskConfig,
    split: str,
    strict: bool = False,
) -> dict:
    """`count` episodes spread round-robin over the `scenes` that can host one (the paper: 400 over 12
    test houses). A house that cannot (`hosting_problem`) is left out and named with its reason under
    "skipped" (an error with `strict`); none left is an error naming every house and why."""
    if not scenes:
        raise EpisodeSetError("no houses to sample episodes in: run `commnav scenes build` first")
    skipped = {}
    for s in scenes:
        why = hosting_problem(s, geodesics[s.name], num_humans)
        if why is not None:
            skipped[s.name] = {"reason": why, "content_hash": s.meta.get("content_hash", "")}
    hosts = [s for s in scenes if s.name not in skipped]
    if not hosts:
        raise HouseCannotHostError(
            f"no house can host an episode with {num_humans} humans ("
            + "; ".join(f"{n}: {v['reason']}" for n, v in skipped.items())
            + f"): an episode needs >= {scene_cfg.MIN_FREE_AREA} m^2 navigable and a robot and target "
            f">= {scene_cfg.MIN_ROBOT_TARGET_GEODESIC} m apart (geodesic): add larger houses"
        )
    if skipped and strict:
        name, first = next(iter(skipped.items()))
        raise HouseCannotHostError(
            f"house {name} cannot host an episode with {num_humans} humans ({first['reason']}) and "
            "--strict makes that an error: fix or remove the house, or run without --strict to skip it"
        )
    # The houses' own RNG stream is the same as when every house hosts: a set with nothing skipped has
    # the bytes it always had (the shipped sets).
    rng = np.random.default_rng([seed, num_humans, EPISODE_SET_VERSION])
    episodes = []
    for i in range(count):
        scene = hosts[i % len(hosts)]
        ep = sample_episode(
            scene, geodesics[scene.name], num_humans, rng, cfg, episode_id=f"{split}-h{num_humans}-{i:04d}"
        )
        episodes.append(ep.to_dict())
    return {
        "version": EPISODE_SET_VERSION,
        "split": split,
        "num_humans": num_humans,
        "seed": seed,
        "count": count,
        "scenes": {s.name: s.meta.get("content_hash", "") for s in hosts},
        **({"skipped": skipped} if skipped else {}),
        "episodes": episodes,
    }


def _warn_skipped(episode_set: dict, what: str) -> None:
    for name, why in skipped_houses(episode_set).items():
        warnings.warn(f"house {name} left out of {what}: {why}", SkippedHouseWarning, stacklevel=3)


def skipped_houses(episode_set: dict) -> dict[str, str]:
    """House name -> why it was left out of `episode_set` (empty when every house hosts episodes)."""
    return {n: v["reason"] for n, v in sorted(episode_set.get("skipped", {}).items())}


def save_episode_set(episode_set: dict, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(episode_set, indent=1, sort_keys=True).encode())
    return path


def shipped_episode_set_path(split: str, num_humans: int) -> Path:
    """The benchmark's fixed set (package data, read only: `commnav episodes build` never writes here
    unless given this path with --out)."""
    return SHIPPED_DIR / f"episodes_{split}_h{num_humans}_v{EPISODE_SET_VERSION}.json"


def load_episode_set(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise EpisodeSetError(f"episode set {path} not found: build it with `commnav episodes build`")
    if not path.is_file():
        raise EpisodeSetError(f"episode set {path} is a directory, not a file: give the set's .json file")
    try:
        data = json.loads(path.read_text())
        _ = data["episodes"], data["scenes"], data["version"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise EpisodeSetError(
            f"episode set {path} is corrupt ({e}): rebuild it with `commnav episodes build`"
        ) from e
    if data["version"] != EPISODE_SET_VERSION:
        raise EpisodeSetError(
            f"episode set {path} is version {data['version']}, this CommNav reads version "
            f"{EPISODE_SET_VERSION}: rebuild it with `commnav episodes build`"
        )
    return data


def check_scenes_match(episode_set: dict, available: dict[str, str]) -> None:
    """`available` maps house name -> content hash; every house of the set must be there, unchanged."""
    missing = sorted(set(episode_set["scenes"]) - set(available))
    if missing:
        raise EpisodeSetError(
            f"episode set needs houses {missing[:4]}{'...' if len(missing) > 4 else ''} that are not in the "
            "scene folder: build them with `commnav scenes build` (same seed) or pass the matching --scenes"
        )
    changed = sorted(n for n, h in episode_set["scenes"].items() if h and available[n] != h)
    if changed:
        raise EpisodeSetError(
            f"houses {changed[:4]} differ from the ones the episode set was built on (content hash): rebuild "
            "the scenes with the default seed, or build a set for these houses with `commnav episodes build "
            "--scenes DIR` and pass it with --episode-set"
        )


# --- which houses, which set: the one resolution `eval`, `view episode` and `bench env` share ----------
def scene_hashes(scenes_root: Path) -> dict[str, str]:
    """House name -> content hash of every house under `scenes_root` (scenes.catalog.list_scenes)."""
    from commnav.scenes.catalog import list_scenes

    out = {}
    for name in list_scenes(scenes_root):
        try:
            out[name] = json.loads((Path(scenes_root) / name / "meta.json").read_text()).get(
                "content_hash", ""
            )
        except (OSError, ValueError):
            continue
    return out


def _split_of(scenes_root: Path, names: list[str]) -> str:
    splits = {json.loads((Path(scenes_root) / n / "meta.json").read_text())["split"] for n in names}
    return splits.pop() if len(splits) == 1 else "all"


def select_houses(
    scenes_root: Path | str, split: str | None = None, houses: list[str] | None = None
) -> tuple[str, list[str]]:
    """(split label, house names) an own episode set covers: the named `houses` (any split), else every
    house of `split`, else (split None) the test houses, or the imported ones when there are none."""
    from commnav.scenes.catalog import IMPORT_SPLIT, list_scenes, missing_scenes_hint

    root = Path(scenes_root)
    if not root.is_dir():
        raise EpisodeSetError(missing_scenes_hint(root))
    every = list_scenes(root)
    if houses:
        unknown = sorted(set(houses) - set(every))
        if unknown:
            shown = ", ".join(every[:8]) + (" ..." if len(every) > 8 else "") if every else "none"
            raise EpisodeSetError(f"no house {unknown[0]!r} in {root} (houses there: {shown}): check --house")
        names = sorted(set(houses))
        return (split or _split_of(root, names)), names
    if split is None:
        split = "test" if list_scenes(root, "test") or not list_scenes(root, IMPORT_SPLIT) else IMPORT_SPLIT
    names = list_scenes(root, split)
    if not names:
        how = "--from-mesh FILE" if split == IMPORT_SPLIT else f"--split {split}"
        raise EpisodeSetError(
            f"no {split!r} houses in {root}: build them with `commnav scenes build {how} --out {root}` "
            "or choose another --split"
        )
    return split, names


def own_episode_set_path(
    scenes_root: Path | str, split: str, num_humans: int, houses: list[str] | None = None
) -> Path:
    """Where the set for houses of one scene folder lives: `<scenes_root>/episodes/`, beside the houses
    it was sampled in (never in the installed package). A set for chosen houses names them."""
    tag = ""
    if houses:
        joined = "+".join(sorted(houses))
        tag = "_" + (joined if len(joined) <= 60 else hashlib.sha256(joined.encode()).hexdigest()[:12])
    return (
        Path(scenes_root)
        / EPISODES_SUBDIR
        / f"episodes_{split}_h{num_humans}_v{EPISODE_SET_VERSION}{tag}.json"
    )


def _filter_houses(episode_set: dict, houses: list[str] | None, path: Path) -> dict:
    if not houses:
        return episode_set
    unknown = sorted(set(houses) - set(episode_set["scenes"]))
    skipped = skipped_houses(episode_set)
    if unknown and unknown[0] in skipped:
        raise HouseCannotHostError(
            f"episode set {path.name} has no episodes in house {unknown[0]!r}: it cannot host an episode "
            f"({skipped[unknown[0]]})"
        )
    if unknown:
        raise EpisodeSetError(
            f"episode set {path.name} has no episodes in house {unknown[0]!r} (its houses: "
            f"{', '.join(sorted(episode_set['scenes']))}): check --house"
        )
    keep = set(houses)
    return {
        **{k: v for k, v in episode_set.items() if k != "skipped"},  # the named houses all host episodes
        "scenes": {n: h for n, h in episode_set["scenes"].items() if n in keep},
        "episodes": [e for e in episode_set["episodes"] if e["scene"] in keep],
    }


def resolve_episode_set(
    scenes_root: Path | str | None = None,
    split: str | None = None,
    num_humans: int = 2,
    episode_set: Path | str | None = None,
    houses: list[str] | None = None,
    count: int = DEFAULT_EPISODE_COUNT,
    log=None,
    strict: bool = False,
) -> tuple[dict, Path]:
    """(episode set, its path) to run on the houses of `scenes_root` (default `default_scenes_root()`),
    checked against them; the set holds at least `count` episodes or it is an error.

    1. `episode_set` given: that file (limited to `houses`, if given).
    2. Else the benchmark: the shipped set of `split` (default test) when the folder holds its houses
       (limited to `houses`, if all are among them); houses that differ are an error, never a new set.
    3. Else the folder's own set (`own_episode_set_path`) for the selected houses (`select_houses`),
       built when missing and rebuilt (same seed) when it is stale, damaged or shorter than `count`:
       it is derived data of the houses, and sampling is prefix-stable, so a longer set starts with the
       episodes of the shorter one. `log(msg)` hears when a set is built.

    Houses of the folder that cannot host an episode are left out of an own set and named with their
    reason in its "skipped" entry and in a `SkippedHouseWarning`; with `strict` a skipped house is an
    error, and a folder where no house can host one is always an error.
    """
    from commnav.scenes.catalog import default_scenes_root, missing_scenes_hint

    root = Path(scenes_root) if scenes_root is not None else default_scenes_root()
    if not root.is_dir():
        raise EpisodeSetError(missing_scenes_hint(root))
    hashes = scene_hashes(root)
    if episode_set is not None:
        path = Path(episode_set)
        data = _filter_houses(load_episode_set(path), houses, path)
    else:
        path = shipped_episode_set_path(split or "test", num_humans)
        data = load_episode_set(path) if path.is_file() else None
        benchmark = data is not None and (
            set(houses) <= set(data["scenes"]) if houses else bool(set(data["scenes"]) & set(hashes))
        )
        if benchmark:
            data = _filter_houses(data, houses, path)
        else:
            split, names = select_houses(root, split, houses)
            path = own_episode_set_path(root, split, num_humans, names if houses else None)
            data = _own_set(root, path, split, names, num_humans, count, hashes, log, strict)
    check_scenes_match(data, hashes)
    skipped = skipped_houses(data)
    if skipped and strict:
        name = next(iter(skipped))
        raise HouseCannotHostError(
            f"house {name} cannot host an episode with {num_humans} humans ({skipped[name]}) and --strict "
            "makes that an error: fix or remove the house, or run without --strict to skip it"
        )
    _warn_skipped(data, f"the episode set {path.name}")
    if count > len(data["episodes"]):
        where = f" in houses {', '.join(sorted(data['scenes']))}" if houses else ""
        raise EpisodeSetError(
            f"{count} episodes asked for but the set {path.name} holds {len(data['episodes'])}{where}: "
            "ask for fewer or build a larger set with `commnav episodes build --count N`"
        )
    return data, path


def bench_houses(
    scenes_root: Path | str, episode_set: Path | str | None = None, houses: list[str] | None = None
) -> list[str] | None:
    """Houses `commnav bench env` steps in: those of `episode_set` (checked against the folder) or the
    named `houses`; else None (the env's default, the train split) when the folder has train houses,
    or every house there (a folder of your own imports)."""
    from commnav.scenes.catalog import list_scenes, missing_scenes_hint

    root = Path(scenes_root)
    if episode_set is not None:
        data, _ = resolve_episode_set(root, episode_set=episode_set, houses=houses, count=1)
        return sorted(data["scenes"])
    if houses:
        return select_houses(root, None, houses)[1]
    if not root.is_dir():
        raise EpisodeSetError(missing_scenes_hint(root))
    if list_scenes(root, "train"):
        return None
    names = list_scenes(root)
    if not names:
        raise EpisodeSetError(f"no houses in {root}: run `commnav scenes build` or fix --scenes")
    return names


def _own_set(root, path, split, names, num_humans, count, hashes, log, strict=False) -> dict:
    seed = 0
    if path.is_file():
        try:
            data = load_episode_set(path)
            skipped = {n: v["content_hash"] for n, v in data.get("skipped", {}).items()}
            drawn_on = {**data["scenes"], **skipped}  # a skipped house that changed may host now
            fresh = drawn_on == {n: hashes.get(n) for n in names}
            if fresh and len(data["episodes"]) >= count:
                return data
            seed = int(data.get("seed", 0))
            why = "it is shorter than asked" if fresh else "its houses changed"
        except (EpisodeSetError, AttributeError, KeyError, TypeError):
            why = "it was damaged"
        if log:
            log(f"rebuilding {path} ({why})")
    build_episode_set_file(
        split=split,
        count=max(count, DEFAULT_EPISODE_COUNT),
        num_humans=num_humans,
        seed=seed,
        scenes_root=root,
        houses=names,
        out=path,
        strict=strict,
        warn=False,  # resolve_episode_set warns about the set it returns
    )
    data = load_episode_set(path)
    if log:
        log(f"built episode set {path} ({len(data['episodes'])} episodes in {len(data['scenes'])} house(s))")
    return data


def build_episode_set_file(
    split: str | None = None,
    count: int = DEFAULT_EPISODE_COUNT,
    num_humans: int = 2,
    seed: int = 0,
    scenes_root: Path | None = None,
    out: Path | None = None,
    cfg: TaskConfig | None = None,
    houses: list[str] | None = None,
    strict: bool = False,
    warn: bool = True,
) -> Path:
    """`commnav episodes build`: sample a set over the houses `select_houses` picks (every house of
    `split`, or the named `houses`) and write it atomically, by default to `own_episode_set_path`
    under the scene folder (never into the installed package). Houses that cannot host an episode are
    left out and listed under "skipped" (`build_episode_set`; an error with `strict`)."""
    from commnav.scenes.catalog import default_scenes_root, load_scene
    from commnav.scenes.geodesic import GeodesicService

    if count < 1:
        raise EpisodeSetError(f"--count must be >= 1 (got {count})")
    if not isinstance(seed, int) or seed < 0:
        raise EpisodeSetError(f"--seed must be a non-negative integer (got {seed!r})")
    root = Path(scenes_root) if scenes_root is not None else default_scenes_root()
    split, names = select_houses(root, split, houses)
    scenes = [load_scene(root / n) for n in names]
    geodesics = {s.name: GeodesicService(s.navgrid) for s in scenes}
    cfg = cfg or TaskConfig(num_humans=num_humans)
    episode_set = build_episode_set(scenes, geodesics, count, num_humans, seed, cfg, split, strict)
    if warn:
        _warn_skipped(episode_set, "the episode set")
    return save_episode_set(episode_set, out or own_episode_set_path(root, split, num_humans, houses))
