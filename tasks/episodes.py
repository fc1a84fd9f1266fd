"""Episodes: random ones for training, fixed versioned sets for evaluation (spec 2).

An episode fixes the house, the robot start pose, the human start poses, which human is the target,
which humans ignore the robot and the seed of the humans' waypoint choices. A set records the content
hash of every house it was sampled in, so it can never be scored on different houses by mistake.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from scenes import config as scene_cfg
from scenes.fileio import atomic_write_bytes
from tasks.config import TaskConfig
from tasks.world import Episode

#: Bumped whenever the sampling below changes for the same seed.
EPISODE_SET_VERSION = 1
#: Attempts at placing agents before a house is declared unable to host an episode.
MAX_PLACEMENT_TRIES = 500
#: Fixed evaluation sets shipped with the package (built by `commnav episodes build`).
SHIPPED_DIR = Path(__file__).parent / "data"


class EpisodeSetError(ValueError):
    """An episode set that cannot be used (missing, corrupt, or built for other houses)."""


def sample_episode(
    scene, geodesic, num_humans: int, rng: np.random.Generator, cfg: TaskConfig, episode_id: str
) -> Episode:
    """Robot and target >= 5 m apart (geodesic); all agents in free space, >= 1 m from each other."""
    grid = scene.navgrid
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
    raise EpisodeSetError(
        f"house {scene.name} cannot host an episode with {num_humans} humans (no robot/target pair "
        f">= {scene_cfg.MIN_ROBOT_TARGET_GEODESIC} m apart after "
        f"{MAX_PLACEMENT_TRIES} tries): use a larger house"
    )


def build_episode_set(
    scenes: list, geodesics: dict, count: int, num_humans: int, seed: int, cfg: TaskConfig, split: str
) -> dict:
    """`count` episodes spread round-robin over `scenes` (the paper: 400 over 12 test houses)."""
    if not scenes:
        raise EpisodeSetError("no houses to sample episodes in: run `commnav scenes build` first")
    rng = np.random.default_rng([seed, num_humans, EPISODE_SET_VERSION])
    episodes = []
    for i in range(count):
        scene = scenes[i % len(scenes)]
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
        "scenes": {s.name: s.meta.get("content_hash", "") for s in scenes},
        "episodes": episodes,
    }


def save_episode_set(episode_set: dict, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(episode_set, indent=1, sort_keys=True).encode())
    return path


def shipped_episode_set_path(split: str, num_humans: int) -> Path:
    return SHIPPED_DIR / f"episodes_{split}_h{num_humans}_v{EPISODE_SET_VERSION}.json"


def load_episode_set(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise EpisodeSetError(f"episode set {path} not found: build it with `commnav episodes build`")
    try:
        data = json.loads(path.read_text())
        _ = data["episodes"], data["scenes"], data["version"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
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
            "the scenes with the default seed, or rebuild the episodes with `commnav episodes build`"
        )


def build_episode_set_file(
    split: str = "test",
    count: int = 400,
    num_humans: int = 2,
    seed: int = 0,
    scenes_root: Path | None = None,
    out: Path | None = None,
    cfg: TaskConfig | None = None,
) -> Path:
    """`commnav episodes build`: sample a set over every house of `split` and write it atomically."""
    from scenes.catalog import default_scenes_root, load_scene
    from scenes.geodesic import GeodesicService

    root = Path(scenes_root) if scenes_root is not None else default_scenes_root()
    folders = sorted(p for p in root.glob(f"{split}_*") if (p / "meta.json").exists())
    if not folders:
        raise EpisodeSetError(f"no {split!r} houses in {root}: run `commnav scenes build` first")
    scenes = [load_scene(f) for f in folders]
    geodesics = {s.name: GeodesicService(s.navgrid) for s in scenes}
    cfg = cfg or TaskConfig(num_humans=num_humans)
    episode_set = build_episode_set(scenes, geodesics, count, num_humans, seed, cfg, split)
    return save_episode_set(episode_set, out or shipped_episode_set_path(split, num_humans))
