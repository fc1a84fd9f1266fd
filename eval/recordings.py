"""`commnav view episode`: one episode of a fixed set, recorded with rerun."""

from __future__ import annotations

from pathlib import Path

from commnav.eval.api import env_map_view, make_eval_env, make_eval_policy
from commnav.eval.spec import episode_seed
from commnav.tasks.config import TaskConfig
from commnav.tasks.episodes import resolve_episode_set


def record_set_episode(
    policy: str,
    index: int = 0,
    split: str | None = None,
    num_humans: int = 2,
    scenes_root: Path | None = None,
    comm_mode: str | None = None,
    verbaliser: str | None = None,
    out: Path = Path("runs/episode.rrd"),
    episode_set: Path | None = None,
    houses: list[str] | None = None,
    progress: bool = True,
    checkpoint: str | None = None,
) -> dict:
    """Record episode `index` of the set `resolve_episode_set` picks (the same set `commnav eval` runs
    with the same --scenes / --episode-set / --house / --split), played by `policy`, to `out`."""
    from commnav.scenes.catalog import default_scenes_root
    from commnav.tasks.record import record_episode

    if index < 0:
        raise ValueError(f"--index must be >= 0 (got {index})")
    scenes_root = Path(scenes_root or default_scenes_root())
    data, path = resolve_episode_set(
        scenes_root,
        split,
        num_humans,
        episode_set=episode_set,
        houses=houses,
        count=index + 1,
        log=print if progress else None,
    )
    episode = data["episodes"][index]
    task = TaskConfig(num_humans=num_humans).to_dict()
    agent = make_eval_policy(policy, {"task": task}, checkpoint)  # a name or a .pt path (load_policy)
    comm = comm_mode or agent.comm_mode
    config = {"task": task, "comm_mode": comm, "mask": [], "verbaliser": verbaliser}
    env = make_eval_env(config, str(scenes_root), agent, with_images=True)
    try:
        # The reset seed `commnav eval` gives this episode under its seed 0: the recording is that run.
        seed = episode_seed(0, episode["episode_id"])
        return record_episode(
            env, agent, Path(out), episode=episode, seed=seed, map_view_factory=env_map_view
        )
    finally:
        env.close()
