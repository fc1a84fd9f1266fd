"""gymnasium's AsyncVectorEnv over CommNav (spawned worker processes) matches single envs."""

from __future__ import annotations

from tasks.vector import make_single_env, make_vector_env
from tests.conftest import assert_vector_matches_singles


def test_async_vector_env_matches_single_envs(built_scenes_root):
    kwargs = {"obs_mode": "state", "scenes_root": str(built_scenes_root), "split": "all"}
    venv = make_vector_env(2, mode="async", **kwargs)
    singles = [make_single_env("CommNav-v0", kwargs) for _ in range(2)]
    try:
        assert_vector_matches_singles(venv, singles, seeds=[7, 8], steps=30)
    finally:
        venv.close()
