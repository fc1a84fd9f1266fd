"""`commnav view episode`: one episode of a fixed set, recorded with rerun."""

from __future__ import annotations

from pathlib import Path

from eval.api import make_eval_env, make_eval_policy, policy_class
from tasks.config import TaskConfig
from tasks.episodes import load_episode_set, shipped_episode_set_path


def record_set_episode(
    policy: str,
    index: int = 0,
    split: str = "test",
    num_humans: int = 2,
    scenes_root: Path | None = None,
    comm_mode: str | None = None,
    out: Path = Path("runs/episode.rrd"),
) -> dict:
    from scenes.catalog import default_scenes_root
    from tasks.record import record_episode

    episodes = load_episode_set(shipped_episode_set_path(split, num_humans))["episodes"]
    if not 0 <= index < len(episodes):
        raise ValueError(f"--index {index} is outside the set (0..{len(episodes) - 1})")
    episode = episodes[index]
    task = TaskConfig(num_humans=num_humans).to_dict()
    config = {"task": task, "comm_mode": comm_mode or policy_class(policy).comm_mode, "mask": []}
    env = make_eval_env(config, str(scenes_root or default_scenes_root()), policy, with_images=True)
    agent = make_eval_policy(policy, env)
    metrics = record_episode(env, agent, Path(out), episode=episode, seed=0)
    env.close()
    return metrics
