"""Geodesic (shortest collision-free path) distances on a navigation grid.

Domain and semantics
--------------------
The domain is the union of the free cells of a `NavGrid` that is already inflated by the agent radius
(a free cell is where an agent centre may be). Two points are connected when they lie in the same
**4-connected** free region: that is the connectivity of paths made of free straight segments. (Cells
that touch only diagonally meet at a single point; `NavGrid.largest_component` counts them as joined,
this service does not.) A segment is free when every cell it touches is free (exact cell traversal,
not sampling), so every segment this module calls free also passes `NavGrid.segment_free`.

A query point inside an occupied cell but within `SNAP_DISTANCE_CELLS` cells of free space (agents
touch the inflated boundary) is moved to the nearest point of the nearest free cell; farther points,
and points outside the grid, have distance `math.inf`. Points in different regions are `inf` apart.

Method (exact any-angle shortest paths)
---------------------------------------
Shortest paths in a polygonal domain bend only at convex obstacle corners. At build time the service
finds every convex corner of the occupied region (inset by `CORNER_INSET_CELLS` into free space),
links corner pairs that see each other and are tangent at both ends, and runs all-pairs Dijkstra
(`scipy.sparse.csgraph`). A query is then exact: `|a - b|` if the segment is free, else
``min over u visible from a, v visible from b of |a - u| + D[u, v] + |v - b|``.

Visible-corner sets are cached per grid cell: for the cell centre the service stores which corners
are visible and, from the *shadow segments* (the boundary of each corner's visibility region), which
of them keep that status for every point of the cell. Only the few corners whose shadow edge crosses
the cell are re-checked per query, so a warm query costs a handful of small numpy operations while
staying exact. A new cell is derived from a cached neighbour (statuses carry over while the move is
shorter than the shadow-edge distance). Cache size is bounded (LRU); concurrent queries from several
threads are safe.

Accuracy: exact for the grid domain up to the inset (paths pass 1e-3 cells, 5e-5 m at 0.05 m cells,
inside the corners they wrap). `tests/test_geodesic.py` checks it against an exact polygon
visibility-graph reference (shapely) and a 16-connected Dijkstra on a 2x finer grid.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import OrderedDict

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from scenes.config import CORNER_INSET_CELLS, GEODESIC_CELL_CACHE, SNAP_DISTANCE_CELLS
from scenes.navgrid import NavGrid

_HALF_DIAG = math.sqrt(0.5)  # half the diagonal of a cell, in cells
_SQRT2 = math.sqrt(2.0)
#: Below this clearance bound (cells) sphere tracing hands over to the exact cell walk.
_TRACE_MIN_STEP = 0.75
#: Step (cells) of the build-time shadow-ray march once the clearance bound is exhausted.
_RAY_STEP = 0.25
#: Up to this many corners to (re)classify, scalar code is cheaper than the vectorised traversal.
_SCALAR_BATCH = 12
#: Cell offsets (row, col, distance) searched for a cached cell to derive a new cell's entry from.
_NEIGHBOURS = sorted(
    ((dr, dc, math.hypot(dr, dc)) for dr in range(-2, 3) for dc in range(-2, 3) if dr or dc),
    key=lambda o: o[2],
)
_MAX_STEP = _NEIGHBOURS[-1][2]


def _drop_collinear(pts: np.ndarray) -> np.ndarray:
    """Remove waypoints in the middle of a straight run (corners along a 45-degree staircase)."""
    if len(pts) < 3:
        return pts
    u, v = pts[1:-1] - pts[:-2], pts[2:] - pts[1:-1]
    cross = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    straight = (cross <= 1e-9 * np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)) & ((u * v).sum(1) > 0)
    return pts[np.concatenate([[True], ~straight, [True]])]


class DistanceField:
    """Geodesic distances from one fixed source: `at(points)` answers many queries cheaply.

    Built by `GeodesicService.distances_from`; the geodesic to every corner is precomputed, so a query
    is one line-of-sight test plus a lookup in the query cell's cached visible-corner set.
    """

    def __init__(self, service: GeodesicService, source: np.ndarray):
        self._svc = service
        self.source = np.asarray(source, dtype=np.float64)[:2].copy()
        snapped = service._locate(self.source)
        self._src = snapped  # None when the source is off the free space
        if snapped is None:
            self._g = None
            return
        gp, cell = snapped
        self._label = service._label[cell]
        ids, dist = service._visible_corners(gp, cell)
        g = np.full(service.n_corners, np.inf)
        if len(ids):
            # d(source, u) = min over corners v visible from the source of |source - v| + D[v, u].
            g = (dist[:, None] + service._D[ids]).min(axis=0)
        self._g = g

    def __call__(self, point: np.ndarray) -> float:
        return float(self.at(np.asarray(point, dtype=np.float64).reshape(1, 2))[0])

    def at(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) world points -> (N,) geodesic metres from the source (`inf` where unreachable)."""
        svc = self._svc
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), np.inf)
        if self._src is None:
            return out
        src_gp = self._src[0]
        for k, point in enumerate(pts):
            snapped = svc._locate(point)
            if snapped is None:
                continue
            gp, cell = snapped
            if svc._label[cell] != self._label:
                continue
            if svc._los(src_gp, gp):
                out[k] = math.hypot(gp[0] - src_gp[0], gp[1] - src_gp[1])
                continue
            ids, dist = svc._visible_corners(gp, cell)
            best = float((self._g[ids] + dist).min()) if len(ids) else math.inf
            # Same region but no corner route: the pathological case `_distance` answers by grid route.
            out[k] = best if math.isfinite(best) else svc._distance(self._src, snapped)[0]
        return out * svc.resolution


class GeodesicService:
    """Exact geodesic distances and taut paths on an inflated `NavGrid` (see the module docstring)."""

    def __init__(self, navgrid: NavGrid, cache_cells: int = GEODESIC_CELL_CACHE):
        t0 = time.perf_counter()
        free = np.asarray(navgrid.free, dtype=bool)
        if free.ndim != 2 or free.size == 0:
            raise ValueError(f"navigation grid must be a non-empty 2-D array (got shape {free.shape})")
        if not navgrid.resolution > 0:
            raise ValueError(f"navigation grid resolution must be positive (got {navgrid.resolution})")
        self.navgrid = navgrid
        self.resolution = float(navgrid.resolution)
        self._origin = np.asarray(navgrid.origin, dtype=np.float64)
        self._ox, self._oy = float(self._origin[0]), float(self._origin[1])
        self._h, self._w = free.shape
        self._cache_cells = int(cache_cells)
        self._cells: OrderedDict[int, tuple] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0
        self.fallbacks = 0  # queries answered by the grid fallback (see _distance)
        self._grid_graph = None

        # Padded by one occupied ring so traversals never index outside; flat index = row * wp + col.
        pad = np.pad(free, 1, constant_values=False)
        self._wp = self._w + 2
        self._free_flat = pad.ravel()
        self._free_list = self._free_flat.tolist()
        self._free = free
        # 4-connected regions (label 0 = occupied).
        self._label = ndimage.label(free)[0].ravel()
        # Conservative clearance (cells) of any point of a cell from the occupied region, for sphere
        # tracing: centre-to-centre distance minus sqrt(2) bounds point-to-square distance from below.
        edt = ndimage.distance_transform_edt(pad)[1:-1, 1:-1]
        self._clear = np.maximum(edt - _SQRT2, 0.0).ravel().tolist()

        self._build_corners(pad)
        self._build_graph()
        self._build_shadows()
        self.build_seconds = time.perf_counter() - t0

    # ------------------------------------------------------------------ public API
    @property
    def n_corners(self) -> int:
        return len(self._corners)

    @property
    def corners(self) -> np.ndarray:
        """(n, 2) world positions of the (inset) convex corners paths bend at."""
        return self._corners * self.resolution + self._origin

    def snap(self, point: np.ndarray) -> np.ndarray | None:
        """The point moved into free space as queries see it, or None if it is too far from it."""
        s = self._locate(point)
        return None if s is None else np.asarray(s[0]) * self.resolution + self._origin

    def reachable(self, a: np.ndarray, b: np.ndarray) -> bool:
        sa, sb = self._locate(a), self._locate(b)
        return sa is not None and sb is not None and self._label[sa[1]] == self._label[sb[1]]

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when the straight segment a-b (after snapping) is free."""
        sa, sb = self._locate(a), self._locate(b)
        return sa is not None and sb is not None and self._los(sa[0], sb[0])

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Geodesic distance in metres between world points a and b; `math.inf` if unreachable."""
        sa = self._locate(a)
        if sa is None:
            return math.inf
        sb = self._locate(b)
        if sb is None:
            return math.inf
        return self._distance(sa, sb, route=False)[0] * self.resolution

    def batch_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N, 2), (N, 2) world points -> (N,) geodesic metres (row-wise pairs)."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if a.shape != b.shape:
            raise ValueError(f"batch_distance needs equal-length point arrays (got {a.shape} and {b.shape})")
        return np.array([self.distance(p, q) for p, q in zip(a, b, strict=True)], dtype=np.float64)

    def distances_from(self, source: np.ndarray) -> DistanceField:
        """A `DistanceField` for many queries against one fixed source."""
        return DistanceField(self, source)

    def path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(K, 2) world waypoints of a shortest path, first = a, last = b, every segment free.

        Raises ValueError when b cannot be reached from a (check `distance` or `reachable` first).
        Snapped endpoints add a short first/last leg from the given point to its snapped position.
        """
        a = np.asarray(a, dtype=np.float64)[:2]
        b = np.asarray(b, dtype=np.float64)[:2]
        sa, sb = self._locate(a), self._locate(b)
        if sa is None or sb is None or self._label[sa[1]] != self._label[sb[1]]:
            raise ValueError(
                f"no path from {a.tolist()} to {b.tolist()}: a point is off the free space or in a "
                "disconnected region (check GeodesicService.distance(...) < inf first)"
            )
        _, u, v, poly = self._distance(sa, sb)
        if poly is not None:
            inner = poly
        else:
            chain = [] if u < 0 else self._corner_chain(u, v)
            inner = _drop_collinear(np.array([sa[0], *(self._corners[k] for k in chain), sb[0]]))
        inner = inner * self.resolution + self._origin
        # A snapped endpoint keeps a short leg from the given point (inside an occupied cell, so that
        # one leg cannot pass segment_free); every other segment was proven free by exact traversal.
        head = [a] if np.allclose(inner[0], a, rtol=0, atol=1e-12) else [a, inner[0]]
        tail = [b] if np.allclose(inner[-1], b, rtol=0, atol=1e-12) else [inner[-1], b]
        return np.array([*head, *inner[1:-1], *tail])

    def cache_info(self) -> dict:
        return {
            "cells": len(self._cells),
            "capacity": self._cache_cells,
            "hits": self.cache_hits,
            "misses": self.cache_misses,
            "fallbacks": self.fallbacks,
        }

    # ------------------------------------------------------------------ build
    def _build_corners(self, pad: np.ndarray) -> None:
        ll, lr, ul, ur = pad[:-1, :-1], pad[:-1, 1:], pad[1:, :-1], pad[1:, 1:]
        n_occ = (~ll).astype(np.int8) + ~lr + ~ul + ~ur
        # A convex corner of the occupied region: exactly one of the four cells around a vertex is
        # occupied. Vertex (i, j) of these arrays sits at grid coordinates x = j, y = i (cell units).
        vi, vj = np.nonzero(n_occ == 1)
        sx = np.where(~lr[vi, vj] | ~ur[vi, vj], 1.0, -1.0)  # +1: the occupied cell is to the right
        sy = np.where(~ul[vi, vj] | ~ur[vi, vj], 1.0, -1.0)  # +1: the occupied cell is above
        self._vertex = np.stack([vj, vi], axis=1).astype(np.float64)
        self._sign = np.stack([sx, sy], axis=1)
        self._sxy = sx * sy
        # Inset diagonally away from the occupied cell so the corner lies strictly inside free space.
        self._corners = self._vertex - CORNER_INSET_CELLS * self._sign
        self._cx, self._cy = self._corners[:, 0].tolist(), self._corners[:, 1].tolist()
        self._sxy_list = self._sxy.tolist()
        cell = np.floor(self._corners).astype(np.int64)
        self._corner_label = self._label[cell[:, 1] * self._w + cell[:, 0]]
        # Per region: the corners in it, their coordinates and quadrant signs (cell-entry inputs).
        self._by_label = {}
        for lab in np.unique(self._corner_label).tolist():
            ids = np.nonzero(self._corner_label == lab)[0]
            self._by_label[lab] = (ids, self._corners[ids, 0], self._corners[ids, 1], self._sxy[ids])
        self._no_corners = (np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0))

    def _build_graph(self) -> None:
        n = self.n_corners
        self._D = np.zeros((n, n))
        self._pred = np.full((n, n), -9999, dtype=np.int32)
        self._edges = np.zeros((0, 2), dtype=np.int64)
        if n == 0:
            return
        i, j = np.triu_indices(n, 1)
        same = self._corner_label[i] == self._corner_label[j]
        i, j = i[same], j[same]
        d = self._corners[j] - self._corners[i]
        dxy = d[:, 0] * d[:, 1]
        # Tangent at both ends: a shortest path through a corner never heads into or straight away
        # from its occupied quadrant, so only those pairs can be consecutive path corners.
        keep = (self._sxy[i] * dxy <= 0) & (self._sxy[j] * dxy <= 0)
        i, j = i[keep], j[keep]
        vis = self._segments_free(self._corners[i], self._corners[j])
        i, j = i[vis], j[vis]
        self._edges = np.stack([i, j], axis=1)
        w = np.linalg.norm(self._corners[j] - self._corners[i], axis=1)
        graph = coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
        self._D, self._pred = dijkstra(graph, directed=False, return_predecessors=True)

    def _build_shadows(self) -> None:
        """Shadow segments: where each corner's visibility region ends behind another corner.

        For a visible tangent pair (u, w) the ray from u grazing w's vertex continues past w until it
        hits the occupied region; it separates points that see u from points that do not. The march
        may overshoot the true hit point, which only makes the stability radii more conservative.
        """
        e = self._edges
        n = self.n_corners
        owner = np.concatenate([e[:, 0], e[:, 1]])
        other = np.concatenate([e[:, 1], e[:, 0]])
        start = self._vertex[other]
        direction = start - self._corners[owner]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        end = self._march(start, direction)
        order = np.argsort(owner, kind="stable")
        owner = owner[order]
        self._sh_a = start[order]
        self._sh_ab = (end - start)[order]
        self._sh_len2 = np.maximum((self._sh_ab**2).sum(axis=1), 1e-18)
        self._sh_count = np.bincount(owner, minlength=n)
        self._sh_first = np.cumsum(self._sh_count) - self._sh_count
        self._sh_owners = np.nonzero(self._sh_count)[0]
        rows = np.column_stack([self._sh_a, self._sh_ab, self._sh_len2]).tolist()
        firsts, counts = self._sh_first.tolist(), self._sh_count.tolist()
        self._sh_rows = [rows[f : f + c] for f, c in zip(firsts, counts, strict=True)]

    def _march(self, start: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Vectorised ray march from `start` along unit `direction` to the first occupied sample."""
        clear = np.asarray(self._clear)
        t = np.full(len(start), _RAY_STEP)
        end = start.copy()
        active = np.arange(len(start))
        limit = float(self._h + self._w + 4)
        while len(active):
            p = start[active] + t[active, None] * direction[active]
            c = np.floor(p).astype(np.int64)
            inside = (c[:, 0] >= 0) & (c[:, 0] < self._w) & (c[:, 1] >= 0) & (c[:, 1] < self._h)
            flat = np.where(inside, c[:, 1] * self._w + c[:, 0], 0)
            hit = ~inside | ~self._free.ravel()[flat] | (t[active] > limit)
            end[active[hit]] = p[hit]
            keep = ~hit
            active = active[keep]
            t[active] += np.maximum(clear[flat[keep]], _RAY_STEP)
        return end

    # ------------------------------------------------------------------ internals
    def _locate(self, point) -> tuple[tuple[float, float], int] | None:
        """World point (x, y[, z]) -> snapped (grid point, flat cell index), or None."""
        return self._snap(
            ((float(point[0]) - self._ox) / self.resolution, (float(point[1]) - self._oy) / self.resolution)
        )

    def _snap(self, gp) -> tuple[tuple[float, float], int] | None:
        """Grid point -> (grid point in free space, flat cell index), or None."""
        x, y = float(gp[0]), float(gp[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        col, row = math.floor(x), math.floor(y)
        reach = math.ceil(SNAP_DISTANCE_CELLS)
        if not (-reach <= col < self._w + reach and -reach <= row < self._h + reach):
            return None
        if 0 <= col < self._w and 0 <= row < self._h and self._label[row * self._w + col]:
            return (x, y), row * self._w + col
        # Agents touch the inflated boundary, so a point just inside it is moved to the nearest point
        # of the nearest free cell (rare: a small window search).
        best, best_d2 = None, SNAP_DISTANCE_CELLS**2
        for r in range(max(row - reach, 0), min(row + reach, self._h - 1) + 1):
            for c in range(max(col - reach, 0), min(col + reach, self._w - 1) + 1):
                if self._label[r * self._w + c]:
                    ddx = max(c - x, 0.0, x - c - 1.0)
                    ddy = max(r - y, 0.0, y - r - 1.0)
                    if ddx * ddx + ddy * ddy <= best_d2:
                        best, best_d2 = (r, c), ddx * ddx + ddy * ddy
        if best is None:
            return None
        r, c = best
        m = CORNER_INSET_CELLS
        return (min(max(x, c + m), c + 1 - m), min(max(y, r + m), r + 1 - m)), r * self._w + c

    def _los(self, p, q) -> bool:
        """Exact: is segment p-q (grid coordinates, both in free cells) free?

        Sphere tracing where the clearance bound is large (a disc of radius `clear` around any point
        of a cell is free), and an exact cell-by-cell walk (Amanatides-Woo) near obstacles.
        """
        px, py = float(p[0]), float(p[1])
        dx, dy = float(q[0]) - px, float(q[1]) - py
        length = math.hypot(dx, dy)
        col, row = math.floor(px), math.floor(py)
        if col == math.floor(q[0]) and row == math.floor(q[1]):
            return True  # one convex cell
        ux, uy = dx / length, dy / length
        sx, sy = (1 if ux > 0 else -1), (1 if uy > 0 else -1)
        clear, free, w, wp = self._clear, self._free_list, self._w, self._wp
        t = 0.0
        while True:
            c = clear[row * w + col]
            if c >= _TRACE_MIN_STEP:
                if length - t <= c:
                    return True
                t += c
                col, row = math.floor(px + t * ux), math.floor(py + t * uy)
                continue
            tx = ((col + (sx > 0)) - px) / ux if ux != 0.0 else math.inf
            ty = ((row + (sy > 0)) - py) / uy if uy != 0.0 else math.inf
            t = tx if tx < ty else ty
            if t >= length:
                return True  # q lies in the current (free) cell
            if tx < ty:
                col += sx
            elif ty < tx:
                row += sy
            else:  # through a vertex: both side cells count as touched (conservative)
                if not (free[(row + 1) * wp + col + 1 + sx] and free[(row + 1 + sy) * wp + col + 1]):
                    return False
                col, row = col + sx, row + sy
            if not free[(row + 1) * wp + col + 1]:
                return False

    def _segments_free(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Exact, vectorised: for each segment p[k]-q[k] (grid coords), are all touched cells free?

        Walks the major axis one column at a time; within a column a segment of slope <= 1 spans at
        most two cells of the minor axis, and both are tested, so no touched cell is missed.
        """
        k = len(p)
        if k == 0:
            return np.zeros(0, dtype=bool)
        lim_x, lim_y = self._w + 2 - 1e-9, self._h + 2 - 1e-9
        p = np.column_stack([np.clip(p[:, 0] + 1.0, 0, lim_x), np.clip(p[:, 1] + 1.0, 0, lim_y)])
        q = np.column_stack([np.clip(q[:, 0] + 1.0, 0, lim_x), np.clip(q[:, 1] + 1.0, 0, lim_y)])
        steep = np.abs(q[:, 1] - p[:, 1]) > np.abs(q[:, 0] - p[:, 0])
        pm = np.where(steep, p[:, 1], p[:, 0])
        pn = np.where(steep, p[:, 0], p[:, 1])
        qm = np.where(steep, q[:, 1], q[:, 0])
        qn = np.where(steep, q[:, 0], q[:, 1])
        flip = pm > qm
        lo_m, hi_m = np.where(flip, qm, pm), np.where(flip, pm, qm)
        lo_n, hi_n = np.where(flip, qn, pn), np.where(flip, pn, qn)
        span = hi_m - lo_m
        slope = np.divide(hi_n - lo_n, span, out=np.zeros(k), where=span > 0)
        m0 = np.floor(lo_m).astype(np.int64)
        cnt = np.floor(hi_m).astype(np.int64) - m0 + 1
        offsets = np.cumsum(cnt) - cnt
        seg = np.repeat(np.arange(k), cnt)
        major = m0[seg] + (np.arange(len(seg)) - offsets[seg])
        lo_ms, lo_ns, slope_s = lo_m[seg], lo_n[seg], slope[seg]
        n0 = lo_ns + (np.maximum(major, lo_ms) - lo_ms) * slope_s
        n1 = lo_ns + (np.minimum(major + 1.0, hi_m[seg]) - lo_ms) * slope_s
        r0 = np.floor(np.minimum(n0, n1)).astype(np.int64)
        r1 = np.floor(np.maximum(n0, n1)).astype(np.int64)
        st = steep[seg]
        wp = self._wp
        major_stride = np.where(st, wp, 1)
        minor_stride = np.where(st, 1, wp)
        base = major * major_stride
        free = self._free_flat
        ok = free[base + r0 * minor_stride] & free[base + r1 * minor_stride]
        return np.logical_and.reduceat(ok, offsets)

    def _cell_entry(self, cell: int) -> tuple:
        """Visible-corner summary of one cell, exact for every point in it.

        Returns (ids, xs, ys, extra, cx, cy, cand, radius). `ids` (coordinates xs, ys) are corners
        that every point of the cell sees and may path through (visible, tangent-admissible). `extra`
        holds (corner, r, cut) triples decided per query: r is the signed distance (+ visible /
        - hidden at the centre cx, cy) to the corner's nearest shadow edge, which comes inside the
        cell (None: not admissible); cut is None, or which of the corner's axis lines cut a sliver
        off the cell (see `_band_extras`). `cand` / `radius` are the signed distances for every
        admissible corner, kept so that a neighbouring cell can be derived from this one.
        """
        entry = self._cells.get(cell)
        if entry is not None:
            try:
                self._cells.move_to_end(cell)
            except KeyError:  # evicted by another thread meanwhile: harmless, answers stay exact
                pass
            self.cache_hits += 1
            return entry
        self.cache_misses += 1
        row, col = divmod(cell, self._w)
        cx, cy = col + 0.5, row + 0.5
        label = int(self._label[cell])
        every, ux, uy, usxy = self._by_label.get(label, self._no_corners)
        dx, dy = ux - cx, uy - cy
        band = (np.abs(dx) < 0.5 + 1e-9) | (np.abs(dy) < 0.5 + 1e-9)
        sel = np.nonzero((usxy * dx * dy <= 0) & ~band)[0]
        cand = every[sel]
        base, step = self._cached_neighbour(row, col, label)
        if base is not None:
            # The status of a corner is the same at both centres when the straight move between them
            # is shorter than the corner's shadow-edge distance and does not cross its axis lines; the
            # shadow-edge distance shrinks by at most the move.
            base_cand, base_radius = base[6], base[7]
            if len(base_cand):
                at = np.minimum(np.searchsorted(base_cand, cand), len(base_cand) - 1)
                prev = np.where(base_cand[at] == cand, base_radius[at], 0.0)  # 0: not a candidate there
            else:
                prev = np.zeros(len(cand))
            mag = np.abs(prev) - step
            # Same quadrant of the corner at both centres (quadrants are convex, so the whole move is).
            bx, by = base[4], base[5]
            ux_s, uy_s = ux[sel], uy[sel]
            known = (mag > 0) & ((ux_s - bx) * dx[sel] > 0) & ((uy_s - by) * dy[sel] > 0)
            radius = np.where(known, np.copysign(mag, prev), 0.0)
            todo = np.nonzero(~known)[0]
            # Refresh distances that decayed below one neighbour step, or the next derivation would
            # have to re-test those corners' sight.
            for i in np.nonzero(known & (mag <= _MAX_STEP))[0].tolist():
                radius[i] = math.copysign(self._shadow_radius_one(cx, cy, int(cand[i])), prev[i])
        else:
            radius = np.zeros(len(cand))
            todo = np.arange(len(cand))
        if len(todo) > _SCALAR_BATCH:
            ids = cand[todo]
            vis = self._segments_free(np.broadcast_to((cx, cy), (len(ids), 2)), self._corners[ids])
            rad = self._shadow_radius((cx, cy), ids)
            radius[todo] = np.where(vis, rad, -rad)
        else:
            # A few corners: scalar code beats the fixed cost of a dozen numpy calls.
            for i in todo.tolist():
                k = int(cand[i])
                rad = self._shadow_radius_one(cx, cy, k)
                radius[i] = rad if self._los((cx, cy), (self._cx[k], self._cy[k])) else -rad
        # The status can change only across a shadow edge, so it is constant in the cell unless the
        # nearest one comes within the cell's half diagonal of the centre.
        stable = np.abs(radius) > _HALF_DIAG + 1e-6
        ids = cand[stable & (radius > 0)]
        unsure = ~stable
        extra = [(k, r, None) for k, r in zip(cand[unsure].tolist(), radius[unsure].tolist(), strict=True)]
        if band.any():
            extra += self._band_extras(np.nonzero(band)[0], every, dx, dy, cx, cy)
        # float32 rounded towards zero keeps the stored shadow distances conservative.
        radius = (radius * (1.0 - 1e-6)).astype(np.float32)
        xs, ys = self._corners[ids, 0], self._corners[ids, 1]
        entry = (ids, xs, ys, extra, cx, cy, cand.astype(np.int32), radius)
        self._cells[cell] = entry
        while len(self._cells) > self._cache_cells:
            with contextlib.suppress(KeyError):
                self._cells.popitem(last=False)
        return entry

    def _band_extras(self, which, every, dx, dy, cx: float, cy: float) -> list[tuple]:
        """Extras for corners whose axis lines cross the cell.

        Corner axis lines lie `CORNER_INSET_CELLS` from grid lines, so they cut a sliver off the cell;
        the rest (the part holding the centre) lies in one quadrant of the corner and is classified
        like any cell. Queries in a sliver test admissibility and sight directly.
        """
        out = []
        for i in which.tolist():
            k = int(every[i])
            cut_x, cut_y = abs(dx[i]) < 0.5 + 1e-9, abs(dy[i]) < 0.5 + 1e-9
            if self._sxy_list[k] * dx[i] * dy[i] > 0:
                r = None  # the main part cannot path through this corner
            else:
                rad = self._shadow_radius_one(cx, cy, k)
                r = rad if self._los((cx, cy), (self._cx[k], self._cy[k])) else -rad
            out.append((k, r, (cut_x, cut_y)))
        return out

    def _cached_neighbour(self, row: int, col: int, label: int) -> tuple[tuple | None, float]:
        """The nearest cached cell within two cells in straight free sight, and its distance."""
        for dr, dc, step in _NEIGHBOURS:
            r, c = row + dr, col + dc
            if 0 <= r < self._h and 0 <= c < self._w:
                other = r * self._w + c
                entry = self._cells.get(other)
                if entry is not None and self._label[other] == label:
                    if self._los((c + 0.5, r + 0.5), (col + 0.5, row + 0.5)):
                        return entry, step
        return None, 0.0

    def _shadow_radius(self, c: tuple[float, float], ids: np.ndarray) -> np.ndarray:
        """Distance from point c to the nearest shadow segment of each corner in ids (inf if none)."""
        out = np.full(len(ids), np.inf)
        has = self._sh_count[ids] > 0
        if not has.any():
            return out
        own = ids[has]
        counts = self._sh_count[own]
        if len(own) * 4 > self.n_corners:
            seg = None  # most corners: all segments at once is cheaper than gathering
        else:
            first = self._sh_first[own]
            offsets = np.cumsum(counts) - counts
            seg = np.repeat(first - offsets, counts) + np.arange(counts.sum())
        if seg is None:
            a, ab, len2 = self._sh_a, self._sh_ab, self._sh_len2
        else:
            a, ab, len2 = self._sh_a[seg], self._sh_ab[seg], self._sh_len2[seg]
        rel = np.asarray(c) - a
        t = np.clip((rel[:, 0] * ab[:, 0] + rel[:, 1] * ab[:, 1]) / len2, 0.0, 1.0)
        gx, gy = rel[:, 0] - t * ab[:, 0], rel[:, 1] - t * ab[:, 1]
        d2 = gx * gx + gy * gy
        if seg is None:
            dense = np.empty(self.n_corners)
            dense[self._sh_owners] = np.minimum.reduceat(d2, self._sh_first[self._sh_owners])
            out[has] = np.sqrt(dense[own])
        else:
            out[has] = np.sqrt(np.minimum.reduceat(d2, np.cumsum(counts) - counts))
        return out

    def _shadow_radius_one(self, x: float, y: float, k: int) -> float:
        """Scalar `_shadow_radius` for one corner."""
        best = math.inf
        for ax, ay, bx, by, len2 in self._sh_rows[k]:
            rx, ry = x - ax, y - ay
            t = (rx * bx + ry * by) / len2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            gx, gy = rx - t * bx, ry - t * by
            d2 = gx * gx + gy * gy
            if d2 < best:
                best = d2
        return math.sqrt(best)

    def _visible_corners(self, gp: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
        """Tangent-admissible corners visible from grid point gp and their distances (cells)."""
        ids, xs, ys, extra, cx, cy = self._cell_entry(cell)[:6]
        x, y = float(gp[0]), float(gp[1])
        if extra:
            cxl, cyl, sxy = self._cx, self._cy, self._sxy_list
            off2 = (x - cx) ** 2 + (y - cy) ** 2
            add = []
            for k, r, cut in extra:
                ex, ey = cxl[k], cyl[k]
                if cut is not None and (
                    (cut[0] and (ex - x) * (ex - cx) < 0) or (cut[1] and (ey - y) * (ey - cy) < 0)
                ):
                    # In the sliver beyond the corner's axis line: decide directly.
                    if sxy[k] * (ex - x) * (ey - y) <= 0 and self._los((x, y), (ex, ey)):
                        add.append(k)
                    continue
                if r is None:
                    continue
                if r * r > off2:  # nearer the centre than the shadow edge: the centre's status holds
                    if r > 0:
                        add.append(k)
                elif self._los((x, y), (ex, ey)):
                    add.append(k)
            if add:
                ids = np.concatenate([ids, np.array(add, dtype=ids.dtype)])
                xs, ys = self._corners[ids, 0], self._corners[ids, 1]
        return ids, np.hypot(xs - x, ys - y)

    def _distance(self, sa: tuple, sb: tuple, route: bool = True) -> tuple:
        """(distance in cells, first corner, last corner, fallback polyline or None).

        Corners are -1 for a straight segment (or when `route` is False: distance only). The polyline
        (grid coordinates) is set only when the corner graph finds no route inside one region, which a
        pathological grid can cause.
        """
        (pa, ca), (pb, cb) = sa, sb
        if self._label[ca] != self._label[cb]:
            return math.inf, -1, -1, None
        if self._los(pa, pb):
            return math.hypot(pb[0] - pa[0], pb[1] - pa[1]), -1, -1, None
        ia, da = self._visible_corners(pa, ca)
        ib, db = self._visible_corners(pb, cb)
        if len(ia) and len(ib):
            total = da[:, None] + self._D[ia[:, None], ib] + db
            if not route:
                best = float(total.min())
                if best < math.inf:
                    return best, -1, -1, None
            else:
                k = int(np.argmin(total))
                if math.isfinite(total.flat[k]):
                    u, v = divmod(k, len(ib))
                    return float(total.flat[k]), int(ia[u]), int(ib[v]), None
        poly = self._grid_route(pa, ca, pb, cb)
        return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()), -1, -1, poly

    def _grid_route(self, pa: np.ndarray, ca: int, pb: np.ndarray, cb: int) -> np.ndarray:
        """Fallback: 4-connected cell-centre route (always free), pulled taut greedily."""
        self.fallbacks += 1
        if self._grid_graph is None:
            idx = np.arange(self._h * self._w).reshape(self._h, self._w)
            f = self._free
            right = f[:, :-1] & f[:, 1:]
            up = f[:-1, :] & f[1:, :]
            src = np.concatenate([idx[:, :-1][right], idx[:-1, :][up]])
            dst = np.concatenate([idx[:, 1:][right], idx[1:, :][up]])
            n = self._h * self._w
            self._grid_graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n)).tocsr()
        _, pred = dijkstra(self._grid_graph, directed=False, indices=ca, return_predecessors=True)
        cells = [cb]
        while cells[-1] != ca:
            cells.append(int(pred[cells[-1]]))
        rows, cols = np.divmod(np.array(cells[::-1]), self._w)
        pts = [pa, *np.column_stack([cols + 0.5, rows + 0.5]), pb]
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = i + 1
            while j + 1 < len(pts) and self._los(pts[i], pts[j + 1]):
                j += 1
            out.append(pts[j])
            i = j
        return np.array(out)

    def _corner_chain(self, u: int, v: int) -> list[int]:
        """Corner indices from u to v along the all-pairs shortest-path tree."""
        chain = [v]
        while chain[-1] != u:
            chain.append(int(self._pred[u, chain[-1]]))
        return chain[::-1]
