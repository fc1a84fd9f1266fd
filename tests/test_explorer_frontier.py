"""The explorer's frontier (policies/scripted.py `SeenMap.frontier`) stops its geodesic queries early
by a straight-line bound; the cell it picks must be the one the full list of candidates gives."""

from __future__ import annotations

import numpy as np

from commnav.policies.base import MapView
from commnav.policies.dagger import TrainEnvSpec
from commnav.policies.scripted import FRONTIER_CANDIDATES, SeenMap
from commnav.tasks.config import TaskConfig


class CountingGeodesic:
    def __init__(self, service):
        self.service, self.calls = service, 0

    def distance(self, a, b):
        self.calls += 1
        return self.service.distance(a, b)


def full_list_frontier(seen: SeenMap, anchor, geodesic):
    """The formulation without the bound: every candidate's geodesic, the first minimum."""
    unseen = np.flatnonzero(~seen.seen)
    order = unseen[np.argsort(np.hypot(*(seen.cells[unseen] - anchor).T))][:FRONTIER_CANDIDATES]
    dists = [geodesic.distance(anchor, seen.cells[i]) for i in order]
    return order, dists


def test_the_bounded_frontier_picks_the_full_lists_cell(built_scenes_root):
    env = TrainEnvSpec(
        obs_mode="scan", comm_mode="none", privileged=False, scenes_root=str(built_scenes_root)
    )()
    rng = np.random.default_rng(0)
    checked = saved = 0
    for episode in range(3):
        env.reset(seed=episode)
        view = MapView.from_env(env)
        grid = view.navgrid
        lo = np.asarray(grid.origin, dtype=float)
        hi = lo + np.array(grid.free.shape[::-1]) * grid.resolution
        seen = SeenMap(view, TaskConfig())
        counting = CountingGeodesic(view.geodesic)
        for _ in range(150):
            seen.seen = rng.random(len(seen.cells)) < rng.uniform(0.0, 0.95)
            # Anywhere in the house's box: in free space, beside walls, inside furniture.
            anchor = rng.uniform(lo, hi)
            order, dists = full_list_frontier(seen, anchor, view.geodesic)
            if len(order) == 0 or not np.isfinite(min(dists)):
                continue  # the unreachable branch re-marks cells: the same code either way
            before = seen.seen.copy()
            counting.calls = 0
            got = seen.frontier(np.array([*anchor, 0.0]), counting)
            np.testing.assert_array_equal(got, seen.cells[order[int(np.argmin(dists))]])
            np.testing.assert_array_equal(seen.seen, before)
            checked += 1
            saved += len(order) - counting.calls
    env.close()
    assert checked > 100
    assert saved > 0  # the bound did cut queries
