"""How long the humans who avoid the robot spend pressed against a parked robot (docs/TASK.md §4).

Runs the `still` policy (the robot never moves) on the first N episodes of the default test set and
measures, for every human that does not ignore the robot, the steps it spends "pressed against" the
robot: its centre within `_CONTACT_SLACK` (5 cm) of the robot's enlarged disc, i.e. the gap between
the bodies is at most human_robot_clearance + 5 cm (0.2 m). A "return" is a new bout of contact
after at least `human_stuck_time` apart. Prints one JSON line per episode and a summary.

    python docs/results/humans/contact.py --scenes DIR --episodes 40 [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def measure_episode(env, episode: dict) -> dict:
    """Contact steps / bouts / longest bout of each non-ignoring human, with the robot standing."""
    env.reset(seed=0, options={"scene": episode["scene"], "episode": episode})
    world = env.unwrapped._task.world
    cfg = env.unwrapped.cfg
    crowd = world.crowd
    clear = cfg.robot_radius + cfg.human_robot_clearance + cfg.human_radius
    apart = round(cfg.human_stuck_time / cfg.control_timestep)
    robot = np.array(episode["robot_start"][:2])
    watched = [i for i, ign in enumerate(episode["ignore_robot"]) if not ign]
    steps = {i: 0 for i in watched}
    bouts = {i: [] for i in watched}
    last = {i: -(10**9) for i in watched}
    t = 0
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        t += 1
        done = term or trunc
        d = np.linalg.norm(crowd.positions - robot, axis=1)
        for i in watched:
            if d[i] <= clear + 0.05:
                steps[i] += 1
                if t - last[i] > apart or not bouts[i]:
                    bouts[i].append(0)
                bouts[i][-1] += 1
                last[i] = t
    return {
        "episode_id": episode["episode_id"],
        "scene": episode["scene"],
        "steps": t,
        "humans": {
            str(i): {"contact_steps": steps[i], "bouts": len(bouts[i]), "longest": max(bouts[i], default=0)}
            for i in watched
        },
    }


def summarise(rows: list[dict]) -> dict:
    per_human = [(r["steps"], h) for r in rows for h in r["humans"].values()]
    if not per_human:
        return {}
    frac = [h["contact_steps"] / s for s, h in per_human]
    return {
        "episodes": len(rows),
        "humans_watched": len(per_human),
        "mean_contact_fraction": float(np.mean(frac)),
        "max_contact_fraction": float(np.max(frac)),
        "humans_over_10pct": int(sum(f > 0.10 for f in frac)),
        "max_bouts": int(max(h["bouts"] for _, h in per_human)),
        "max_bout_steps": int(max(h["longest"] for _, h in per_human)),
        "total_contact_steps": int(sum(h["contact_steps"] for _, h in per_human)),
    }


def main() -> None:
    from commnav.tasks.env import CommNavEnv
    from commnav.tasks.episodes import resolve_episode_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, default=None)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--num-humans", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    data, _ = resolve_episode_set(args.scenes, num_humans=args.num_humans, count=args.episodes)
    env = CommNavEnv(
        num_humans=args.num_humans, obs_mode="state", comm_mode="none", scenes_root=args.scenes, split="all"
    )
    rows = []
    for ep in data["episodes"][: args.episodes]:
        row = measure_episode(env, ep)
        print(json.dumps(row), flush=True)
        rows.append(row)
    summary = summarise(rows)
    print(json.dumps(summary, indent=1))
    if args.out:
        args.out.write_text(json.dumps({"summary": summary, "episodes": rows}, indent=1))


if __name__ == "__main__":
    main()
