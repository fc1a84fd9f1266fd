"""gymnasium's AsyncVectorEnv over CommNav (spawned worker processes) matches single envs."""

from __future__ import annotations

import numpy as np

from tasks.vector import make_single_env, make_vector_env


def test_async_vector_env_matches_single_envs(built_scenes_root):
    kwargs = {"obs_mode": "state", "scenes_root": str(built_scenes_root), "split": "all"}
    venv = make_vector_env(2, mode="async", **kwargs)
    singles = [make_single_env("CommNav-v0", kwargs) for _ in range(2)]
    try:
        obs, _ = venv.reset(seed=[7, 8])
        for i, env in enumerate(singles):
            o, _ = env.reset(seed=7 + i)
            np.testing.assert_array_equal(o["gps_compass"], obs["gps_compass"][i])
        rng = np.random.default_rng(0)
        for _ in range(30):
            actions = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
            obs, rewards, term, trunc, _ = venv.step(actions)
            for i, env in enumerate(singles):
                o, r, te, tr, _ = env.step(actions[i])
                if te or tr:
                    o, _ = env.reset()
                assert r == rewards[i]
                np.testing.assert_array_equal(o["humans"], obs["humans"][i])
    finally:
        venv.close()
