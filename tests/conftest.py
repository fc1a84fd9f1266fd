"""Shared pytest fixtures.

`built_scenes_root` (session): a folder holding two procedural houses, `train_000` and `test_000`
(`scenes.catalog.build_scenes(root, split="all", count=1, seed=0)`), each a complete house folder
(docs/DESIGN.md) with `manifest.json` at the root. Load one with
`scenes.catalog.load_scene(built_scenes_root / "train_000")`. Treat it as read-only: copy a house
(`shutil.copytree`) before changing anything in it. Building takes well under a second.
"""

from __future__ import annotations

from pathlib import Path

import pytest

#: The houses `built_scenes_root` holds.
BUILT_SCENE_NAMES = ("test_000", "train_000")


@pytest.fixture(scope="session")
def built_scenes_root(tmp_path_factory) -> Path:
    from commnav.scenes.catalog import build_scenes

    root = tmp_path_factory.mktemp("scenes")
    manifest = build_scenes(root, split="all", count=1, seed=0, workers=1, progress=False)
    assert sorted(h["name"] for h in manifest["houses"]) == list(BUILT_SCENE_NAMES)
    return root


def assert_vector_matches_singles(venv, singles, seeds, steps, check_infos=False):
    """Step a vector env and one plain env per slot in lockstep: same rewards, ends and observations.

    Finished single envs are reset by hand, as the vector env auto-resets in the same step (so the
    vector env's observation and `info_keys` values for a finished env are the new episode's first).
    `check_infos` (CommNav's own vector envs, tasks.vector): also the `info_keys` columns after reset and
    every step, and for finished episodes `final_info` (the info_keys + "metrics") and `final_obs`.
    Returns how many episodes ended, so a test can require the auto-reset path to have run."""
    import numpy as np

    keys = getattr(venv, "info_keys", ())
    obs, infos = venv.reset(seed=list(seeds))
    for i, env in enumerate(singles):
        o, info = env.reset(seed=seeds[i])
        for k in o:
            np.testing.assert_array_equal(o[k], obs[k][i])
        if check_infos:
            for k in keys:
                assert infos["_" + k][i]
                np.testing.assert_equal(infos[k][i], info[k])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (len(singles), 2)).astype(np.float32)
        obs, rewards, term, trunc, infos = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(actions[i])
            assert (r, te, tr) == (rewards[i], term[i], trunc[i])
            if te or tr:
                ended += 1
                if check_infos:
                    final = infos["final_info"][i]
                    assert infos["_final_info"][i] and set(final) == {*keys, "metrics"}
                    np.testing.assert_equal(final["metrics"], info["episode_metrics"])
                    for k in keys:
                        np.testing.assert_equal(final[k], info[k])
                    for k in o:
                        np.testing.assert_array_equal(infos["final_obs"][i][k], o[k])
                o, info = env.reset()
            elif check_infos:
                assert infos["final_info"][i] is None and not infos["_final_info"][i]
            if check_infos:
                for k in keys:
                    np.testing.assert_equal(infos[k][i], info[k])
            for k in o:
                np.testing.assert_array_equal(o[k], obs[k][i])
    return ended
