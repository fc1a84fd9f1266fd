"""GeodesicService (scenes/geodesic.py): exact answers on hand-made grids, the free-space convention on cell
edges and vertices, agreement with two independent references (an exact shapely visibility graph and a
fine-grid Dijkstra) on random points, points on cell edges and vertices and wall-sliding trajectories, the
issue-8 regression, path validity, DistanceField, threads, memory that does not grow, and the JIT cache."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from commnav.scenes.bench import synthetic_house_grid
from commnav.scenes.config import CORNER_INSET_CELLS, NAV_INFLATION_RADIUS, ROBOT_RADIUS
from commnav.scenes.geodesic import GeodesicService
from commnav.scenes.navgrid import NavGrid

RES = 0.1  # the analytic and reference grids: coarse keeps the polygon reference fast
REPO = Path(__file__).resolve().parents[1]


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


@pytest.fixture(scope="module")
def test_000(built_scenes_root) -> tuple[NavGrid, dict]:
    folder = built_scenes_root / "test_000"
    return NavGrid.load(folder), json.loads((folder / "meta.json").read_text())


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
        p, q = svc.snap(p), svc.snap(q)  # (a sample within 5e-5 m of a wall moves out to that margin)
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
    assert svc.batch_distance([a], [b])[0] == math.inf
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
    # The pinch vertex itself belongs to the blocked cells: it snaps into one side.
    assert svc.snap([1.0, 1.0]) is not None and not np.allclose(svc.snap([1.0, 1.0]), [1.0, 1.0])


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
        assert not svc.line_of_sight(far, a)


# --- the free-space convention on cell edges and vertices -------------------------------------------------
def unit_block_grid() -> NavGrid:
    """6 x 6 cells of 1 m, one blocked cell [2, 3] x [2, 3]: grid and world coordinates coincide."""
    occ = np.zeros((6, 6), dtype=bool)
    occ[2, 2] = True
    return NavGrid(~occ, (0.0, 0.0), 1.0, 0.0)


def test_points_on_blocked_cell_edges_and_vertices_snap_out_by_the_margin():
    svc = GeodesicService(unit_block_grid())
    m = CORNER_INSET_CELLS
    cases = {
        (2.5, 3.0): (2.5, 3.0 + m),  # top edge of the blocked cell (floor puts it in the free cell above)
        (2.5, 2.0): (2.5, 2.0 - m),  # bottom edge (floor puts it in the blocked cell: the nearest free cell)
        (3.0, 2.5): (3.0 + m, 2.5),
        (2.0, 2.5): (2.0 - m, 2.5),
        (2.5, 3.0 + m / 2): (2.5, 3.0 + m),  # inside the margin
        (2.5, 3.0 - 1e-15): (2.5, 3.0 + m),  # a rounding error either side ends at the same point
        (2.5, 3.0 + 1e-15): (2.5, 3.0 + m),
    }
    for point, want in cases.items():
        np.testing.assert_allclose(svc.snap(point), want, rtol=0, atol=1e-12, err_msg=str(point))
    # A vertex of the blocked cell (diagonal neighbour only): out along one axis to the margin.
    s = svc.snap((3.0, 3.0))
    assert max(s[0] - 3.0, s[1] - 3.0) == pytest.approx(m, abs=1e-12) and min(s - 3.0) >= 0
    # Edges between two free cells and points outside the margin are left alone.
    for point in [(1.0, 1.5), (4.0, 4.0), (2.5, 3.0 + 2 * m), (0.5, 5.0)]:
        np.testing.assert_array_equal(svc.snap(point), point)
    # The grid border is blocked too.
    np.testing.assert_allclose(svc.snap((0.0, 4.5)), (m, 4.5), rtol=0, atol=1e-12)


def test_segments_touching_a_blocked_cell_are_not_free():
    svc = GeodesicService(unit_block_grid())
    m = CORNER_INSET_CELLS
    # Through the blocked cell's vertex (3, 3) exactly: touches it, so no sight; the path wraps the corner.
    p, q = (2.5, 3.5), (3.5, 2.5)
    assert not svc.line_of_sight(p, q)
    c = (3.0 + m, 3.0 + m)
    assert svc.distance(p, q) == pytest.approx(math.dist(p, c) + math.dist(c, q), abs=1e-12)
    assert svc.line_of_sight((2.5, 3.5), (3.6, 2.5))  # misses the vertex
    # On the blocked cell's top edge (y = 3): both endpoints snap out to the margin, then in sight.
    assert svc.line_of_sight((2.2, 3.0), (2.8, 3.0))
    assert svc.distance((2.2, 3.0), (2.8, 3.0)) == pytest.approx(0.6, abs=1e-12)
    # Grazing the top edge from points off it: touches the cell, so the path wraps its two top corners.
    assert not svc.line_of_sight((1.5, 3.0), (4.5, 3.0))
    around = math.dist((1.5, 3.0), (2 - m, 3 + m)) + (1 + 2 * m) + math.dist((3 + m, 3 + m), (4.5, 3.0))
    assert svc.distance((1.5, 3.0), (4.5, 3.0)) == pytest.approx(around, abs=1e-12)
    # Along a grid line between free cells: free.
    assert svc.line_of_sight((0.5, 1.0), (5.5, 1.0)) and svc.line_of_sight((1.0, 0.5), (1.0, 5.5))
    # The kernel itself on grid lines touching the blocked cell (endpoints free, not snapped):
    assert not svc._los((1.0, 3.0), (4.0, 3.0))  # runs along the blocked cell's top edge
    assert not svc._los((3.0, 1.0), (3.0, 4.0))  # along its right edge
    assert svc._los((1.0, 4.0), (4.0, 4.0)) and svc._los((4.0, 1.0), (4.0, 4.0))


def test_issue_8_cell_edge_regression(test_000):
    """The issue's repro: a point exactly on a navgrid cell edge next to blocked cells (a robot sliding
    along a wall) got 4.427 m instead of 3.520 m (the old service's corner admissibility excluded the
    wall's end corner for points in the 1e-3-cell band along a wall)."""
    svc = GeodesicService(test_000[0])
    target = (3.403, 2.144)
    on_edge = svc.distance((4.257, 4.75), target)
    assert on_edge == pytest.approx(3.520, abs=1e-3)
    assert on_edge == pytest.approx(svc.distance((4.257, 4.7501), target), abs=2e-4)
    # Either side of the edge by a rounding error: the same snapped point, the same answer.
    for y in (np.nextafter(4.75, 0.0), np.nextafter(4.75, 10.0), 4.75 + 1e-7):
        assert svc.distance((4.257, y), target) == on_edge
    ref = ExactReference(test_000[0])
    assert on_edge == pytest.approx(ref.distances([[4.257, 4.75]], [target])[0, 0], abs=1e-6)
    field = svc.distances_from(target)
    assert field((4.257, 4.75)) == pytest.approx(on_edge, abs=1e-12)
    path = svc.path((4.257, 4.75), target)
    assert float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) == pytest.approx(on_edge, abs=1e-4)


# --- independent references ------------------------------------------------------------------------------
class ExactReference:
    """Exact shortest paths in the service's documented domain, computed with shapely/GEOS only.

    The domain: the grid box minus every blocked cell grown by the margin `CORNER_INSET_CELLS` (L-infinity),
    i.e. the points at least the margin from all blocked cells (the grid border included). It is a closed
    polygon whose reflex vertices are exactly where taut paths bend; visibility is `covers` (boundary
    contact allowed), shortest paths are Dijkstra over the visibility graph of those vertices and the query
    points. Points outside the domain are first moved to its nearest point (shapely). Works in grid units.
    """

    def __init__(self, grid: NavGrid, margin: float = CORNER_INSET_CELLS):
        self.grid, self.m = grid, margin
        h, w = grid.free.shape
        boxes = []
        for r, row in enumerate(~grid.free):
            edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
            for c0, c1 in zip(edges[::2], edges[1::2], strict=True):
                boxes.append(shapely.box(c0 - margin, r - margin, c1 + margin, r + 1 + margin))
        inner = shapely.box(margin, margin, w - margin, h - margin)
        self.poly = shapely.difference(inner, shapely.union_all(boxes)) if boxes else inner
        shapely.prepare(self.poly)
        parts = list(getattr(self.poly, "geoms", [self.poly]))
        verts = []
        for part in parts:
            part = shapely.orient_polygons(part)
            for ring in [part.exterior, *part.interiors]:
                xy = np.asarray(ring.coords)[:-1]
                prev, nxt = np.roll(xy, 1, axis=0), np.roll(xy, -1, axis=0)
                u, v = xy - prev, nxt - xy
                cross = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
                verts.append(xy[cross < 0])  # interior on the left: a right turn is a reflex vertex
        self.verts = np.concatenate(verts) if verts else np.zeros((0, 2))

    def to_grid(self, pts) -> np.ndarray:
        pts = (
            np.asarray(pts, dtype=np.float64).reshape(-1, 2) - np.asarray(self.grid.origin)
        ) / self.grid.resolution
        out = pts.copy()
        for k, p in enumerate(pts):
            pt = shapely.Point(p)
            if not shapely.covers(self.poly, pt):
                out[k] = np.asarray(shapely.shortest_line(pt, self.poly).coords)[1]
        return out

    def distances(self, a, b) -> np.ndarray:
        """(len(a), len(b)) geodesics in metres between the world points a and b."""
        a, b = self.to_grid(a), self.to_grid(b)
        nodes = np.vstack([a, b, self.verts])
        i, j = np.triu_indices(len(nodes), 1)
        lines = shapely.linestrings(np.stack([nodes[i], nodes[j]], axis=1))
        ok = shapely.covers(self.poly, lines)
        w = np.linalg.norm(nodes[i[ok]] - nodes[j[ok]], axis=1)
        g = coo_matrix((w, (i[ok], j[ok])), shape=(len(nodes), len(nodes))).tocsr()
        d = dijkstra(g, directed=False, indices=np.arange(len(a)))[:, len(a) : len(a) + len(b)]
        same = np.linalg.norm(a[:, None] - b[None], axis=-1) == 0
        return np.where(same, 0.0, d) * self.grid.resolution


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


def edge_and_vertex_points(grid: NavGrid, rng: np.random.Generator, n: int) -> np.ndarray:
    """World points exactly on cell edges and vertices next to blocked cells (and a few between free ones)."""
    pad = np.pad(grid.free, 1)
    rows, cols = np.nonzero(grid.free)
    out = []
    for k in rng.permutation(len(rows)):
        r, c = rows[k], cols[k]
        nb = {"l": pad[r + 1, c], "r": pad[r + 1, c + 2], "d": pad[r, c + 1], "u": pad[r + 2, c + 1]}
        if all(nb.values()) and rng.random() > 0.05:
            continue
        f = rng.random()
        out += [(c, r + f), (c + 1, r + f), (c + f, r), (c + f, r + 1), (c, r), (c + 1, r + 1)]
        if len(out) >= n:
            break
    pts = np.asarray(out[:n], dtype=np.float64) * grid.resolution + np.asarray(grid.origin)
    return pts


def wall_slide_points(grid: NavGrid, meta: dict, rng: np.random.Generator, n: int) -> np.ndarray:
    """Positions of agents sliding along walls and furniture: box faces plus the robot radius and the
    inflation radius (these land on grid lines), and a rounding error either side of them."""
    out = []
    for box in meta["boxes"]:
        (px, py, _), (sx, sy, _) = box["pos"], box["size"]
        for r in (ROBOT_RADIUS, NAV_INFLATION_RADIUS):
            for t in np.linspace(-1.0, 1.0, 9):
                out += [(px + sx + r, py + t * sy), (px - sx - r, py + t * sy)]
                out += [(px + t * sx, py + sy + r), (px + t * sx, py - sy - r)]
    pts = np.asarray(out)
    jitter = rng.choice([-1.0, 0.0, 1.0], size=pts.shape)
    pts = np.where(jitter == 0, pts, np.nextafter(pts, pts + jitter))
    svc = GeodesicService(grid)
    main = grid.sample_free(np.random.default_rng(0), 1)[0]
    keep = [k for k, p in enumerate(pts) if math.isfinite(svc.distance(p, main))]
    return pts[rng.choice(keep, size=min(n, len(keep)), replace=False)]


#: Our paths may cut the margin band near a blocked vertex that the reference domain excludes (never longer
#: than the reference, at most a margin shorter), and our snap of a point inside a blocked cell or on a
#: vertex is not always the reference's nearest point (one margin): measured at most 1.0 margin either way.
REF_SLACK_CELLS = 2 * CORNER_INSET_CELLS


def assert_matches_reference(svc: GeodesicService, ref: ExactReference, a, b, exact_in_domain: bool) -> float:
    ours = np.array([[svc.distance(p, q) for q in b] for p in a])
    want = ref.distances(a, b)
    assert np.array_equal(np.isfinite(ours), np.isfinite(want))
    fin = np.isfinite(want)
    slack = REF_SLACK_CELLS * svc.resolution
    err = ours[fin] - want[fin]
    assert err.max() <= (1e-9 if exact_in_domain else slack), (
        f"longer than the reference by {err.max():.3g} m"
    )
    assert err.min() >= -slack, f"shorter than the reference by {-err.min():.3g} m"
    return float(np.abs(err).max())


def test_real_house_random_points_match_exact_reference(test_000):
    grid = test_000[0]
    svc, ref = GeodesicService(grid), ExactReference(grid)
    rng = np.random.default_rng(11)
    pts = grid.sample_free(rng, 60)
    inside = np.array([shapely.covers(ref.poly, shapely.Point(p)) for p in ref.to_grid(pts)])
    assert_matches_reference(svc, ref, pts[inside][:30], pts[inside][30:], exact_in_domain=True)
    hidden = np.array([not svc.line_of_sight(p, q) for p, q in zip(pts[:30], pts[30:], strict=True)])
    assert hidden.mean() > 0.3, "the test needs pairs without line of sight"


def test_real_house_cell_edges_and_vertices_match_exact_reference(test_000):
    grid = test_000[0]
    svc, ref = GeodesicService(grid), ExactReference(grid)
    rng = np.random.default_rng(12)
    edge = edge_and_vertex_points(grid, rng, 80)
    targets = grid.sample_free(rng, 12)
    assert_matches_reference(svc, ref, edge, targets, exact_in_domain=False)
    # Both ends on edges and vertices.
    assert_matches_reference(svc, ref, edge[:20], edge[20:40], exact_in_domain=False)


def test_real_house_wall_sliding_points_match_exact_reference(test_000):
    grid, meta = test_000
    svc, ref = GeodesicService(grid), ExactReference(grid)
    rng = np.random.default_rng(13)
    slide = wall_slide_points(grid, meta, rng, 80)
    targets = np.vstack([grid.sample_free(rng, 8), slide[:6]])
    assert_matches_reference(svc, ref, slide, targets, exact_in_domain=False)
    # The oracle's fixed-source field agrees with the pairwise distances on those points.
    field = svc.distances_from(targets[0])
    np.testing.assert_allclose(
        field.at(slide), [svc.distance(targets[0], p) for p in slide], rtol=0, atol=1e-12
    )


def test_synthetic_house_matches_exact_reference(small_house):
    grid = small_house
    svc, ref = GeodesicService(grid), ExactReference(grid)
    rng = np.random.default_rng(7)
    pts = np.vstack([grid.sample_free(rng, 30), edge_and_vertex_points(grid, rng, 20)])
    assert_matches_reference(svc, ref, pts, pts, exact_in_domain=False)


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
        # The distance runs between the snapped endpoints (a sample in the wall margin has an extra leg).
        legs = np.linalg.norm(np.diff(path, axis=0), axis=1)
        sp, sq = house_svc.snap(p), house_svc.snap(q)
        extra = float(np.linalg.norm(sp - p) + np.linalg.norm(sq - q))
        assert float(legs.sum()) == pytest.approx(d + extra, abs=1e-9)
        # Taut: no waypoint can be skipped (collinear runs are merged).
        assert all(not house_svc.line_of_sight(path[k], path[k + 2]) for k in range(len(path) - 2))
        bends += len(path) - 2
    assert bends > 100
    assert house_svc.fallbacks == 0


# --- DistanceField, batch, threads -----------------------------------------------------------------------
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
    off = house_svc.distances_from([-5.0, -5.0])
    assert (off.at(pts) == math.inf).all()


def test_batch_distance(house, house_svc):
    rng = np.random.default_rng(3)
    a, b = house.sample_free(rng, 40), house.sample_free(rng, 40)
    a[0] = [-5.0, -5.0]
    want = [house_svc.distance(p, q) for p, q in zip(a, b, strict=True)]
    np.testing.assert_array_equal(house_svc.batch_distance(a, b), want)
    with pytest.raises(ValueError, match="equal-length"):
        house_svc.batch_distance(a, b[:3])


def test_shared_service_across_threads(house, house_svc):
    # The kernels release the GIL and the service holds no per-query state.
    rng = np.random.default_rng(9)
    a, b = house.sample_free(rng, 300), house.sample_free(rng, 300)
    want = house_svc.batch_distance(a, b)
    with ThreadPoolExecutor(4) as pool:
        got = list(
            pool.map(
                lambda k: [house_svc.distance(p, q) for p, q in zip(a[k::4], b[k::4], strict=True)], range(4)
            )
        )
    for k in range(4):
        np.testing.assert_array_equal(got[k], want[k::4])


def test_line_of_sight_is_exact_against_closed_blocked_cells(small_house):
    """The sight kernel against shapely: a segment is free iff it misses every closed blocked cell.

    Random segments between free points, and segments built to touch blocked cells exactly: along grid
    lines, through grid vertices, and from points on the margin along a wall face."""
    grid = small_house
    svc = GeodesicService(grid)
    blocked = []
    for r, row in enumerate(~grid.free):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        blocked += [shapely.box(c0, r, c1, r + 1) for c0, c1 in zip(edges[::2], edges[1::2], strict=True)]
    h, w = grid.free.shape
    walls = shapely.union_all([*blocked, shapely.box(-1, -1, w + 1, 0), shapely.box(-1, h, w + 1, h + 1)])
    walls = shapely.union_all([walls, shapely.box(-1, -1, 0, h + 1), shapely.box(w, -1, w + 1, h + 1)])
    shapely.prepare(walls)
    rng = np.random.default_rng(21)
    m = CORNER_INSET_CELLS
    pts = [svc._locate(p)[0] for p in grid.sample_free(rng, 400)]
    segs = [(pts[k], pts[k + 1]) for k in range(0, 398, 2)]
    for _ in range(300):  # endpoints on grid lines and vertices, and at the margin beside cell edges
        r, c = rng.integers(1, h - 1), rng.integers(1, w - 1)
        dr, dc = rng.integers(-6, 7, size=2)
        segs += [
            ((float(c), r + 0.5), (float(c), r + 0.5 + dr)),
            ((c + 0.5, float(r)), (c + 0.5 + dc, float(r))),
        ]
        segs += [((c - 0.5 * dc, r - 0.5 * dr), (c + 0.5 * dc, r + 0.5 * dr))]  # through vertex (c, r)
        segs += [((c + m, r + 0.5), (c + m + dc, r + 0.5 + dr))]
    # Touching only: through a convex blocked corner's vertex along its anti-diagonal, and along the
    # whole top / bottom edge of a blocked run (and left / right, via columns) between free end points.
    for (vx, vy), (sx, sy) in zip(svc._vertex, svc._sign, strict=True):
        t = rng.uniform(0.2, 3.0, size=2)
        segs.append(((vx - t[0] * sx, vy + t[0] * sy), (vx + t[1] * sx, vy - t[1] * sy)))
    for free, flip in ((grid.free, False), (grid.free.T, True)):
        for r in range(1, free.shape[0] - 1):
            edges = np.flatnonzero(np.diff(np.concatenate([[0], (~free[r]).astype(np.int8), [0]])))
            for c0, c1 in zip(edges[::2], edges[1::2], strict=True):
                for line in (r, r + 1):
                    p, q = (c0 - 1.5, float(line)), (c1 + 1.5, float(line))
                    segs.append((p[::-1], q[::-1]) if flip else (p, q))
    n_touch = n_free = 0
    for p, q in segs:
        ends_free = not walls.intersects(shapely.MultiPoint([p, q]))
        if not ends_free or not (0 <= p[0] <= w and 0 <= q[0] <= w and 0 <= p[1] <= h and 0 <= q[1] <= h):
            continue  # the kernel's precondition: both endpoints free
        want = not walls.intersects(shapely.LineString([p, q]))
        assert svc._los(p, q) == want, (p, q)
        n_free += want
        n_touch += bool(walls.touches(shapely.LineString([p, q])))  # meets blocked cells only on their edges
    assert n_free > 100 and n_touch > 20


def test_exact_traversal_implies_segment_free(house, house_svc):
    rng = np.random.default_rng(6)
    a = house.sample_free(rng, 2000)
    b = a + rng.normal(0, 1.5, a.shape)
    keep = house.is_free(b)
    a, b = a[keep][:1000], b[keep][:1000]
    ga = [house_svc._locate(p)[0] for p in a]
    gb = [house_svc._locate(p)[0] for p in b]
    exact = np.array([house_svc._los(p, q) for p, q in zip(ga, gb, strict=True)])
    sampled = np.array([house.segment_free(p, q) for p, q in zip(a, b, strict=True)])
    assert not (exact & ~sampled).any()  # never free where segment_free says blocked
    assert 0.2 < exact.mean() < 0.9
    np.testing.assert_array_equal(exact, [house_svc.line_of_sight(p, q) for p, q in zip(a, b, strict=True)])


# --- memory, build, compile cache ------------------------------------------------------------------------
def test_memory_does_not_grow_with_queries(house):
    from numba.core.runtime import _nrt_python, rtsys

    svc = GeodesicService(house)
    held = svc.nbytes()
    rng = np.random.default_rng(10)
    a, b = house.sample_free(rng, 400), house.sample_free(rng, 400)
    field = svc.distances_from(a[0])

    def queries():
        for p, q in zip(a, b, strict=True):
            svc.distance(p, q)
            svc.line_of_sight(p, q)
            field(q)
        svc.batch_distance(a, b)
        field.at(b)

    queries()  # warm (compiled, first-use allocations)
    _nrt_python.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats()
        queries()
        after = rtsys.get_allocation_stats()
    finally:
        _nrt_python.memsys_disable_stats()
    assert after.alloc > before.alloc  # the counters run: kernels allocate scratch per query...
    assert after.alloc - before.alloc == after.free - before.free  # ...and free all of it
    assert svc.nbytes() == held and not hasattr(svc, "_cells")
    assert svc.cache_info()["cells"] == 0


def test_build_is_fast(house):
    GeodesicService(house)  # compiled or loaded from the cache
    t0 = time.perf_counter()
    svc = GeodesicService(house)
    assert time.perf_counter() - t0 < 1.0  # measured ~0.03 s on the 320 x 240 grid
    assert svc.n_corners > 50


def test_compiled_kernels_load_from_the_cache_in_a_new_process():
    # One process compiles (or loads) and stores the kernels; the next must load every one of them.
    code = (
        "import numba, numpy as np, scenes.geodesic as g\n"
        "from scenes.bench import synthetic_house_grid\n"
        "grid = synthetic_house_grid(size=(9.0, 7.0))\n"
        "a, b = grid.sample_free(np.random.default_rng(0), 2)\n"
        "s = g.GeodesicService(grid)\n"
        "f = s.distances_from(a); f(b); f.at([a, b])\n"
        "s.distance(a, b); s.batch_distance([a], [b]); s.line_of_sight(a, b); s.path(a, b)\n"
        "ks = [v for v in vars(g).values() if isinstance(v, numba.core.registry.CPUDispatcher)]\n"
        "print(sum(sum(k.stats.cache_misses.values()) for k in ks), len(ks))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO)
        assert out.returncode == 0, out.stderr
    misses, kernels = map(int, out.stdout.split())
    assert kernels >= 8 and misses == 0, f"{misses} kernels recompiled in a fresh process"


# --- the hinted distance (the previous answer's corners bound the next search) ---------------------------
def test_hinted_distance_is_the_same_float_as_the_full_search(house, house_svc, test_000):
    """`distance` prunes with the previous answer's corner pair; `batch_distance` runs the full search.
    Moving pairs (the robot and its target every step, sliding along walls), random pairs (stale
    hints) and random hint pairs must all give bit for bit the same distances."""
    cases = 0
    for grid in (house, test_000[0]):
        svc = house_svc if grid is house else GeodesicService(grid)
        rng = np.random.default_rng(11)
        for _ in range(6):  # moving pairs: small random steps, clipped to free space
            a, b = grid.sample_free(rng, 2)
            walk_a, walk_b = [], []
            for _ in range(120):
                a = a + rng.normal(0, 0.06, 2)
                b = b + rng.normal(0, 0.04, 2)
                walk_a.append(a.copy())
                walk_b.append(b.copy())
            got = [svc.distance(p, q) for p, q in zip(walk_a, walk_b, strict=True)]
            np.testing.assert_array_equal(got, svc.batch_distance(np.array(walk_a), np.array(walk_b)))
            cases += len(got)
        a, b = grid.sample_free(rng, 300), grid.sample_free(rng, 300)
        np.testing.assert_array_equal(
            [svc.distance(p, q) for p, q in zip(a, b, strict=True)], svc.batch_distance(a, b)
        )
        for p, q in zip(a[:100], b[:100], strict=True):  # arbitrary (mostly useless) hints
            svc._hint = tuple(int(k) for k in rng.integers(-1, svc.n_corners, 2))
            assert svc.distance(p, q) == svc.batch_distance(p[None], q[None])[0]
        cases += 400
    assert cases > 1500
