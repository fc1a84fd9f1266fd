"""The explorer's planner shortcuts (policies/scripted.py `SeenMap`): the frontier stops its geodesic
queries early by a straight-line bound, and the seen-map update measures only unseen cells; each must
give what the full formulation gives."""

from __future__ import annotations

import math

import numpy as np

from commnav.policies.base import MapView
from commnav.policies.dagger import TrainEnvSpec
from commnav.policies.scripted import FRONTIER_CANDIDATES, SeenMap
from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle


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


def full_update(seen: SeenMap, robot) -> np.ndarray:
    """The seen-map update measured over every cell (the formulation before it skipped seen ones)."""
    out = seen.seen.copy()
    offset = seen.cells - robot[:2]
    dist = np.hypot(offset[:, 0], offset[:, 1])
    bearing = wrap_angle(np.arctan2(offset[:, 1], offset[:, 0]) - robot[2])
    half = math.radians(seen.cfg.depth_hfov_deg) / 2
    candidates = np.flatnonzero(~out & (dist < seen.cfg.depth_max_range) & (np.abs(bearing) < half))
    if len(candidates):
        out[candidates[seen.grid.segments_free(robot[:2], seen.cells[candidates])]] = True
    out[dist < 1.0] = True
    return out


def test_the_seen_map_update_over_unseen_cells_marks_what_the_full_update_marks(built_scenes_root):
    env = TrainEnvSpec(
        obs_mode="scan", comm_mode="none", privileged=False, scenes_root=str(built_scenes_root)
    )()
    rng = np.random.default_rng(1)
    marked = 0
    for episode in range(3):
        env.reset(seed=episode)
        view = MapView.from_env(env)
        grid = view.navgrid
        lo = np.asarray(grid.origin, dtype=float)
        hi = lo + np.array(grid.free.shape[::-1]) * grid.resolution
        seen = SeenMap(view, TaskConfig())
        for _ in range(150):
            seen.seen = rng.random(len(seen.cells)) < rng.uniform(0.0, 0.95)
            robot = np.array([*rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)])
            expected = full_update(seen, robot)
            marked += int(expected.sum() - seen.seen.sum())
            seen.update(robot)
            np.testing.assert_array_equal(seen.seen, expected)
    env.close()
    assert marked > 0
