"""GeodesicService (scenes/geodesic.py): exact answers on hand-made grids, agreement with two independent
references on a house-like grid, path validity, DistanceField, and cache correctness while moving."""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from scenes.bench import STEP_LENGTH, synthetic_house_grid
from scenes.geodesic import GeodesicService
from scenes.navgrid import NavGrid

RES = 0.1  # the analytic and reference grids: coarse keeps the polygon reference fast


def grid_from(occupied: np.ndarray, res: float = RES) -> NavGrid:
    return NavGrid(~occupied, (0.0, 0.0), res, 0.0)


def u_shape() -> NavGrid:
    """4 x 3 m; a block [1, 3] x [1, 3] leaves two arms joined along the bottom."""
    occ = np.zeros((30, 40), dtype=bool)
    occ[10:, 10:30] = True
    return grid_from(occ)


@pytest.fixture(scope="module")
def house() -> NavGrid:
    return synthetic_house_grid(seed=3)


@pytest.fixture(scope="module")
def house_svc(house) -> GeodesicService:
    return GeodesicService(house)


@pytest.fixture(scope="module")
def small_house() -> NavGrid:
    return synthetic_house_grid(seed=1, size=(9.0, 7.0), resolution=RES, furniture=4)


# --- hand-made grids with exact answers -------------------------------------------------------------------
def test_corridor_is_euclidean():
    occ = np.ones((12, 130), dtype=bool)
    occ[1:11, 1:129] = False  # a 0.5 x 6.4 m corridor at 0.05 m
    grid = grid_from(occ, 0.05)
    svc = GeodesicService(grid)
    assert svc.n_corners == 0  # a rectangle has no convex obstacle corner
    rng = np.random.default_rng(0)
    a, b = grid.sample_free(rng, 50), grid.sample_free(rng, 50)
    for p, q in zip(a, b, strict=True):
        assert svc.distance(p, q) == pytest.approx(float(np.linalg.norm(p - q)), abs=1e-12)
        np.testing.assert_array_equal(svc.path(p, q), [p, q])


def test_u_shape_wraps_both_inner_corners():
    svc = GeodesicService(u_shape())
    a, b = np.array([0.5, 2.5]), np.array([3.5, 2.5])
    exact = 2 * math.hypot(0.5, 1.5) + 2.0  # a -> (1, 1) -> (3, 1) -> b
    assert svc.distance(a, b) == pytest.approx(exact, abs=1e-3)
    path = svc.path(a, b)
    assert len(path) == 4
    np.testing.assert_allclose(path[1:3], [[1.0, 1.0], [3.0, 1.0]], atol=1e-3)
    # one corner: a -> (1, 1) -> c
    c = np.array([2.0, 0.5])
    assert svc.distance(a, c) == pytest.approx(math.hypot(0.5, 1.5) + math.hypot(1.0, 0.5), abs=1e-3)
    assert svc.distance(b, a) == pytest.approx(svc.distance(a, b), abs=1e-12)


def test_closed_room_is_unreachable():
    occ = np.zeros((30, 40), dtype=bool)
    occ[:, 19:21] = True  # a wall with no door
    grid = grid_from(occ)
    svc = GeodesicService(grid)
    a, b = np.array([0.5, 1.5]), np.array([3.5, 1.5])
    assert svc.distance(a, b) == math.inf
    assert not svc.reachable(a, b)
    assert svc.distances_from(a).at(np.array([b, [1.5, 2.5]]))[0] == math.inf
    assert svc.distances_from(a)(np.array([1.5, 2.5])) == pytest.approx(math.hypot(1.0, 1.0))
    with pytest.raises(ValueError, match="no path"):
        svc.path(a, b)


def test_diagonal_pinch_does_not_connect():
    # Two free squares meeting at one vertex: only a segment through that exact point could pass.
    occ = np.ones((20, 20), dtype=bool)
    occ[:10, :10] = False
    occ[10:, 10:] = False
    grid = grid_from(occ)
    assert grid.num_components() == 1  # NavGrid's 8-connectivity joins them
    svc = GeodesicService(grid)
    a, b = np.array([0.2, 0.8]), np.array([1.8, 1.5])
    assert not grid.segment_free(a, b)
    assert not svc.reachable(a, b)
    assert svc.distance(a, b) == math.inf


def test_snapping_and_off_grid_points():
    svc = GeodesicService(u_shape())
    inside_block = np.array([1.03, 2.0])  # 0.03 m into the block: an agent touching the boundary
    snapped = svc.snap(inside_block)
    np.testing.assert_allclose(snapped, [1.0, 2.0], atol=1e-3)
    a = np.array([0.5, 2.5])
    assert svc.distance(inside_block, a) == pytest.approx(float(np.linalg.norm(snapped - a)), abs=1e-9)
    path = svc.path(inside_block, a)
    np.testing.assert_array_equal(path[0], inside_block)  # the given point, then its snapped position
    np.testing.assert_allclose(path[1], snapped)
    for far in ([2.0, 2.0], [-1.0, 0.5], [0.5, 30.0], [math.nan, 0.5]):
        assert svc.distance(far, a) == math.inf
        assert svc.snap(far) is None


# --- independent references on a house-like grid --------------------------------------------------
def polygon_reference(grid: NavGrid, points: np.ndarray) -> np.ndarray:
    """Exact geodesics by a visibility graph on the free polygon (shapely), all pairs of `points`."""
    boxes = []
    res, (ox, oy) = grid.resolution, grid.origin
    for r, row in enumerate(grid.free):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        for c0, c1 in zip(edges[::2], edges[1::2], strict=True):
            boxes.append(shapely.box(ox + c0 * res, oy + r * res, ox + c1 * res, oy + (r + 1) * res))
    poly = shapely.union_all(boxes)
    rings = [poly.exterior, *poly.interiors] if poly.geom_type == "Polygon" else []
    assert rings, "reference needs a single free polygon"
    verts = np.unique(np.concatenate([np.asarray(r.coords)[:-1] for r in rings]), axis=0)
    nodes = np.vstack([points, verts])
    i, j = np.triu_indices(len(nodes), 1)
    lines = shapely.linestrings(np.stack([nodes[i], nodes[j]], axis=1))
    shapely.prepare(poly)
    ok = shapely.covers(poly, lines)
    w = np.linalg.norm(nodes[i[ok]] - nodes[j[ok]], axis=1)
    g = coo_matrix((w, (i[ok], j[ok])), shape=(len(nodes), len(nodes))).tocsr()
    return dijkstra(g, directed=False, indices=np.arange(len(points)))[:, : len(points)]


def fine_grid_reference(grid: NavGrid, points: np.ndarray) -> np.ndarray:
    """16-connected Dijkstra on a 2x finer grid between the fine cells holding `points`."""
    fine = np.kron(grid.free, np.ones((2, 2), dtype=bool))
    h, w = fine.shape
    res = grid.resolution / 2
    idx = np.arange(h * w).reshape(h, w)
    offsets = [(0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1)]
    src, dst, wt = [], [], []
    for dr, dc in offsets:
        # Cells a move from centre to centre passes through, found by dense sampling.
        t = np.linspace(0.0, 1.0, 41)
        through = {(math.floor(0.5 + s * dr), math.floor(0.5 + s * dc)) for s in t}
        ok = np.ones((h, w), dtype=bool)
        for rr, cc in through:
            shifted = np.zeros((h, w), dtype=bool)
            r0, r1 = max(0, -rr), min(h, h - rr)
            c0, c1 = max(0, -cc), min(w, w - cc)
            shifted[r0:r1, c0:c1] = fine[r0 + rr : r1 + rr, c0 + cc : c1 + cc]
            ok &= shifted
        src.append(idx[ok])
        dst.append(idx[ok] + dr * w + dc)
        wt.append(np.full(ok.sum(), math.hypot(dr, dc) * res))
    g = coo_matrix((np.concatenate(wt), (np.concatenate(src), np.concatenate(dst))), shape=(h * w, h * w))
    cells = np.floor((points - np.asarray(grid.origin)) / res).astype(int)
    flat = cells[:, 1] * w + cells[:, 0]
    return dijkstra(g.tocsr(), directed=False, indices=flat)[:, flat]


def test_house_matches_exact_polygon_reference(small_house):
    grid = small_house
    pad = np.pad(grid.free, 1)
    pinch = (pad[:-1, :-1] & pad[1:, 1:] & ~pad[:-1, 1:] & ~pad[1:, :-1]) | (
        ~pad[:-1, :-1] & ~pad[1:, 1:] & pad[:-1, 1:] & pad[1:, :-1]
    )
    assert not pinch.any(), "the reference treats diagonal pinches as passable: pick a grid without"
    points = grid.sample_free(np.random.default_rng(7), 40)
    ref = polygon_reference(grid, points)
    svc = GeodesicService(grid)
    ours = np.array([[svc.distance(p, q) for q in points] for p in points])
    assert np.isfinite(ours).all()
    # Our routes are real paths in the polygon, so never shorter; corners sit 1e-4 m inside free space.
    assert (ours >= ref - 1e-9).all()
    assert (ours <= ref + 2e-3).all()
    hidden = ours > np.linalg.norm(points[:, None] - points[None], axis=-1) + 0.05
    assert hidden.mean() > 0.3, "the test needs pairs without line of sight"


def test_house_within_fine_grid_reference(small_house):
    grid = small_house
    points = grid.sample_free(np.random.default_rng(8), 25)
    ref = fine_grid_reference(grid, points)
    svc = GeodesicService(grid)
    ours = np.array([[svc.distance(p, q) for q in points] for p in points])
    # The grid route is a real path between fine-cell centres (each within 0.018 m of its point), so it
    # is never shorter than ours; 16-connectivity overestimates by at most 2.8 % (1/cos(13.3 deg)).
    slack = 2 * math.sqrt(0.5) * grid.resolution / 2
    assert (ours <= ref + slack + 1e-9).all()
    assert (ours >= ref / 1.028 - slack).all()
    assert np.median(np.abs(ours - ref) / np.maximum(ref, 1.0)) < 0.025  # measured 1.6 %


# --- paths -----------------------------------------------------------------------------------------------
def test_paths_are_free_taut_and_match_distance(house, house_svc):
    rng = np.random.default_rng(1)
    a, b = house.sample_free(rng, 150), house.sample_free(rng, 150)
    bends = 0
    for p, q in zip(a, b, strict=True):
        d = house_svc.distance(p, q)
        path = house_svc.path(p, q)
        np.testing.assert_array_equal(path[0], p)
        np.testing.assert_array_equal(path[-1], q)
        assert all(house.segment_free(path[k], path[k + 1]) for k in range(len(path) - 1))
        assert float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) == pytest.approx(d, abs=1e-9)
        # Taut: no waypoint can be skipped (collinear runs are merged).
        assert all(not house_svc.line_of_sight(path[k], path[k + 2]) for k in range(len(path) - 2))
        bends += len(path) - 2
    assert bends > 100
    assert house_svc.fallbacks == 0


# --- DistanceField, batch --------------------------------------------------------------------------------
def test_distance_field_agrees_with_distance(house, house_svc):
    rng = np.random.default_rng(2)
    source = house.sample_free(rng, 1)[0]
    field = house_svc.distances_from(source)
    pts = np.vstack([house.sample_free(rng, 200), [[-5.0, -5.0]]])
    got = field.at(pts)
    want = np.array([house_svc.distance(source, p) for p in pts])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert got[-1] == math.inf
    assert field(pts[0]) == pytest.approx(want[0], abs=1e-12)


def test_batch_distance(house, house_svc):
    rng = np.random.default_rng(3)
    a, b = house.sample_free(rng, 20), house.sample_free(rng, 20)
    want = [house_svc.distance(p, q) for p, q in zip(a, b, strict=True)]
    np.testing.assert_array_equal(house_svc.batch_distance(a, b), want)
    with pytest.raises(ValueError, match="equal-length"):
        house_svc.batch_distance(a, b[:3])


# --- cache correctness ----------------------------------------------------------------------------------
def walk(svc: GeodesicService, rng: np.random.Generator, steps: int) -> np.ndarray:
    grid, pos, out = svc.navgrid, None, []
    pos = grid.sample_free(rng, 1)[0]
    while len(out) < steps:
        way = svc.path(pos, grid.sample_free(rng, 1)[0])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(way, axis=0), axis=1))])
        s = np.arange(STEP_LENGTH, cum[-1], STEP_LENGTH)
        pts = np.column_stack([np.interp(s, cum, way[:, 0]), np.interp(s, cum, way[:, 1])])
        out.extend(pts)
        pos = pts[-1] if len(pts) else pos
    return np.array(out[:steps])


def test_moving_endpoints_match_fresh_queries(house):
    rng = np.random.default_rng(4)
    warm = GeodesicService(house)
    robot, target = walk(warm, rng, 400), walk(warm, rng, 400)
    small = GeodesicService(house, cache_cells=64)  # evicts constantly
    fresh = GeodesicService(house, cache_cells=0)  # every query from scratch
    for p, q in zip(robot, target, strict=True):
        want = fresh.distance(p, q)
        assert warm.distance(p, q) == pytest.approx(want, abs=1e-9)
        assert small.distance(p, q) == pytest.approx(want, abs=1e-9)
    assert warm.cache_info()["hits"] > 0 and small.cache_info()["cells"] <= 64


def test_shared_service_across_threads(house):
    rng = np.random.default_rng(9)
    a, b = house.sample_free(rng, 300), house.sample_free(rng, 300)
    want = GeodesicService(house, cache_cells=0).batch_distance(a, b)
    shared = GeodesicService(house, cache_cells=256)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda k: shared.batch_distance(a[k::4], b[k::4]), range(4)))
    for k in range(4):
        np.testing.assert_allclose(got[k], want[k::4], rtol=0, atol=1e-9)


def test_cached_visible_corners_are_exact(house):
    # Entries derived from neighbouring cells must equal brute-force sight checks at the query point.
    svc = GeodesicService(house)
    rng = np.random.default_rng(5)
    pts = np.vstack([walk(svc, rng, 300), house.sample_free(rng, 200)])
    for p in pts:
        gp, cell = svc._locate(p)
        ids, dist = svc._visible_corners(gp, cell)
        same = np.nonzero(svc._corner_label == svc._label[cell])[0]
        d = svc._corners[same] - gp
        same = same[svc._sxy[same] * d[:, 0] * d[:, 1] <= 0]
        seen = svc._segments_free(np.broadcast_to(gp, (len(same), 2)), svc._corners[same])
        assert sorted(ids.tolist()) == sorted(same[seen].tolist())
        np.testing.assert_allclose(dist, np.linalg.norm(svc._corners[ids] - gp, axis=1))


def test_exact_traversal_implies_segment_free(house, house_svc):
    rng = np.random.default_rng(6)
    a = house.sample_free(rng, 2000)
    b = a + rng.normal(0, 1.5, a.shape)
    keep = house.is_free(b)
    a, b = a[keep][:1000], b[keep][:1000]
    ga, gb = (
        (a - np.asarray(house.origin)) / house.resolution,
        (b - np.asarray(house.origin)) / house.resolution,
    )
    vec = house_svc._segments_free(ga, gb)
    scalar = np.array([house_svc._los(p, q) for p, q in zip(ga, gb, strict=True)])
    sampled = np.array([house.segment_free(p, q) for p, q in zip(a, b, strict=True)])
    np.testing.assert_array_equal(vec, scalar)
    assert not (vec & ~sampled).any()  # never free where segment_free says blocked
    assert 0.2 < vec.mean() < 0.9


def test_build_is_fast(house):
    t0 = time.perf_counter()
    svc = GeodesicService(house)
    assert time.perf_counter() - t0 < 1.5  # measured ~0.05 s on the 320 x 240 grid
    assert svc.n_corners > 50
