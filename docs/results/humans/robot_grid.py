"""Where the robot (radius 0.25 m) stands off the people's navigation grid (inflated by 0.3 m), and what a
robot-radius grid would change (docs/TASK.md §2.2).

Runs a scripted policy on the first N episodes of the default test set, as `commnav eval` does (same
reset seeds), and classifies the robot's position at every step on the people grid: inside a free
cell, snapped (in a blocked cell within SNAP_DISTANCE_CELLS of free space: the geodesic moves it in),
or off (the geodesic is inf). Alongside, the robot-target geodesic on a grid inflated by the robot's
radius instead: the steps and episodes where `found`, success (S, ES) and the reward's distance and
facing terms would differ. Prints one JSON line per episode and a summary.

    python docs/results/humans/robot_grid.py --scenes DIR --policy explorer --episodes 400 [--out F.json]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def robot_grid(scene):
    """The robot's own navigation grid: the occupancy grid inflated by the robot's radius, its largest
    region (as the builder makes the people's grid with the human radius)."""
    from commnav.scenes import config as scene_cfg

    return scene.occupancy.inflated(scene_cfg.ROBOT_RADIUS).largest_component()[0]


def run_episode(env, policy, episode: dict, reset_seed: int, geo_robot) -> dict:
    from commnav.eval.api import reset_policy
    from commnav.tasks import metrics as metrics_lib

    obs, info = env.reset(seed=reset_seed, options={"episode": episode})
    reset_policy(policy, env, reset_seed)
    world = env.unwrapped._task.world
    cfg = env.unwrapped.cfg
    people = world.geodesic
    grid = people.navgrid
    counts = dict(steps=0, free=0, snapped=0, off=0, geodesic_inf=0, geodesic_inf_robot_grid=0)
    found = {"people": 0, "robot": 0}
    first = {"people": None, "robot": None}
    found_differs = 0
    shaped = {"people": 0.0, "robot": 0.0}
    prev = {"people": None, "robot": None}
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(policy.act(obs, info))
        done = term or trunc
        t = counts["steps"] = counts["steps"] + 1
        x, y, _ = world.robot_pose_tuple()
        if grid.is_free(np.array([x, y])):
            counts["free"] += 1
        elif people.snap((x, y)) is not None:
            counts["snapped"] += 1
        else:
            counts["off"] += 1
        tx, ty = world.target_xy.tolist()
        d = {"people": float(info["geodesic"]), "robot": float(geo_robot.distance((x, y), (tx, ty)))}
        counts["geodesic_inf"] += not math.isfinite(d["people"])
        counts["geodesic_inf_robot_grid"] += not math.isfinite(d["robot"])
        facing = float(info["facing_cos"])
        f = {k: metrics_lib.found(v, facing, cfg) for k, v in d.items()}
        found_differs += f["people"] != f["robot"]
        for k in d:
            found[k] += f[k]
            if f[k] and first[k] is None:
                first[k] = t
            terms = metrics_lib.reward_terms(d[k], prev[k], facing, t == 1, False, False, False, cfg)
            shaped[k] += terms["distance"] + terms["facing"]
            prev[k] = d[k]
    es = cfg.episode_success_steps
    return {
        "episode_id": episode["episode_id"],
        "scene": episode["scene"],
        **counts,
        "found_steps": found,
        "found_differs": found_differs,
        "S": {k: first[k] is not None for k in first},
        "ES": {k: found[k] >= es for k in found},
        "shaped_return": shaped,
        "env_found_steps": int(info["episode_metrics"]["found_steps"]),
    }


def summarise(rows: list[dict]) -> dict:
    steps = sum(r["steps"] for r in rows)

    def share(key):
        return sum(r[key] for r in rows) / steps

    return {
        "episodes": len(rows),
        "steps": steps,
        "robot_in_free_cell": share("free"),
        "robot_snapped": share("snapped"),
        "robot_off_grid": share("off"),
        "geodesic_inf": share("geodesic_inf"),
        "geodesic_inf_robot_grid": share("geodesic_inf_robot_grid"),
        "episodes_with_robot_off_grid": sum(r["off"] > 0 for r in rows),
        "steps_found_differs": sum(r["found_differs"] for r in rows),
        "episodes_found_differs": sum(r["found_differs"] > 0 for r in rows),
        "episodes_S_differs": sum(r["S"]["people"] != r["S"]["robot"] for r in rows),
        "episodes_ES_differs": sum(r["ES"]["people"] != r["ES"]["robot"] for r in rows),
        "S_people": sum(r["S"]["people"] for r in rows) / len(rows),
        "S_robot": sum(r["S"]["robot"] for r in rows) / len(rows),
        "ES_people": sum(r["ES"]["people"] for r in rows) / len(rows),
        "ES_robot": sum(r["ES"]["robot"] for r in rows) / len(rows),
        "mean_shaped_return_people": float(np.mean([r["shaped_return"]["people"] for r in rows])),
        "mean_shaped_return_robot": float(np.mean([r["shaped_return"]["robot"] for r in rows])),
        "max_abs_shaped_return_diff": float(
            max(abs(r["shaped_return"]["people"] - r["shaped_return"]["robot"]) for r in rows)
        ),
    }


def main() -> None:
    from commnav.eval.api import make_eval_env, make_eval_policy
    from commnav.eval.spec import EvalSpec, episode_seed
    from commnav.scenes.catalog import default_scenes_root, load_scene
    from commnav.scenes.geodesic import GeodesicService
    from commnav.tasks.episodes import resolve_episode_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, default=None)
    ap.add_argument("--policy", default="explorer")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    root = args.scenes or default_scenes_root()
    data, _ = resolve_episode_set(root, count=args.episodes)
    episodes = data["episodes"][: args.episodes]
    spec = EvalSpec(policy=args.policy, episodes=episodes)
    config = spec.env_config()
    policy = make_eval_policy(args.policy, config)
    env = make_eval_env(config, str(root), policy)
    robot_geodesics = {}
    rows = []
    for ep in episodes:
        if ep["scene"] not in robot_geodesics:
            robot_geodesics[ep["scene"]] = GeodesicService(robot_grid(load_scene(Path(root) / ep["scene"])))
        row = run_episode(env, policy, ep, episode_seed(0, ep["episode_id"]), robot_geodesics[ep["scene"]])
        print(json.dumps(row), flush=True)
        rows.append(row)
    summary = summarise(rows)
    print(json.dumps(summary, indent=1))
    if args.out:
        result = {"policy": args.policy, "summary": summary, "episodes": rows}
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
