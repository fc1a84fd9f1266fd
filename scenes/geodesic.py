"""Geodesic (shortest collision-free path) distances on a navigation grid, compiled with numba.

Domain and free-space convention
--------------------------------
The domain is the free space of a `NavGrid` that is already inflated by the agent radius (a free cell
is where an agent centre may be). **Blocked cells are closed, free space is open**: a point on an edge
or a vertex of a blocked cell (or of the grid border) is not free, and a segment is free only when it
touches no blocked cell at all, not even along an edge or at a vertex. Two diagonal free cells that meet
at one vertex are therefore not joined, so connectivity is exactly 4-connected (`NavGrid.largest_component`
counts such cells as joined, this service does not). Every segment this module calls free also passes
`NavGrid.segment_free`.

Every query point is snapped first, the same way for `distance`, `line_of_sight`, `path` and
`DistanceField`: a point closer than `CORNER_INSET_CELLS` (L-infinity, in cells) to a blocked cell is
moved the shortest way out to that margin inside its own free cell. This covers points exactly on a cell
edge next to blocked cells, where an agent sliding along a wall sits (wall faces plus the inflation radius
land on the grid lines), and points a rounding error either side of it: both sides now give the same
answer. A point inside a blocked cell (or outside the grid) but within `SNAP_DISTANCE_CELLS` cells of
free space (agents touch the inflated boundary) moves to the nearest free cell, clamped that margin
inside it; farther points have distance `math.inf`. Points in different regions are `inf` apart.

Method (exact any-angle shortest paths, no cache)
-------------------------------------------------
Shortest paths in a polygonal domain bend only at convex obstacle corners. At build time the service
finds every convex corner of the blocked region (inset by `CORNER_INSET_CELLS` into free space, so corners
and snapped points keep the same margin), links corner pairs that see each other and are tangent at both
ends, and runs all-pairs Dijkstra (`scipy.sparse.csgraph`) into an n x n table. A query is then exact:
``|a - b|`` if the segment is free, else ``min over u visible from a, v visible from b of
|a - u| + D[u, v] + |v - b|``. The visible corners of each endpoint are found per query by exact
line-of-sight walks (sphere tracing on a clearance map far from obstacles, a cell-by-cell walk near them)
in numba-compiled code (`cache=True`, `nogil=True`), so the service holds no per-query state beyond one
hint (the corner pair of the last `distance` answer, which only bounds the next search and never changes
an answer): its memory is fixed at build time (grid arrays plus the corner table) and threads may share
one service.

Accuracy: between snapped points the answer is the exact shortest path in the free space eroded by the
margin (where corners and snapped points live); against the open free space it is longer by at most
about the margin per corner wrapped (1e-3 cells, 5e-5 m at 0.05 m cells). `tests/test_geodesic.py` checks
it against an exact shapely visibility-graph reference of that eroded domain (random points agree to
~1e-15 m; points on cell edges, vertices and wall-sliding positions to one margin, from the snapping rule
for points inside blocked cells) and against a 16-connected Dijkstra on a 2x finer grid.

Compile cost: the first use after installation compiles the kernels (about 6 s of CPU, once); later
processes load them from numba's cache in about 0.2 s (`__pycache__`, or numba's user cache dir when the
package is read-only). `scenes.bench.jit_costs` measures both.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

import commnav.jit  # noqa: F401  (prints the one-time compile notice; commnav/jit.py)
from commnav.scenes.config import CORNER_INSET_CELLS, SNAP_DISTANCE_CELLS
from commnav.scenes.navgrid import NavGrid

_SQRT2 = math.sqrt(2.0)
#: Below this clearance bound (cells) sphere tracing hands over to the exact cell walk.
_TRACE_MIN_STEP = 0.75
#: Clearance bounds are shrunk by this much (cells) so a sphere-tracing jump never lands on a blocked
#: cell's boundary (the bound is tight on diagonals).
_CLEAR_SAFETY = 1e-9
#: `_pair_bounded` keeps a corner unless its ellipse sum exceeds the bound by more than this (cells):
#: rounding in the sums (~1e-13 cells) must never drop the optimal corner.
_ELLIPSE_SLACK = 1e-7

_jit = numba.njit(cache=True, nogil=True)


def _drop_collinear(pts: list) -> list:
    """Remove waypoints in the middle of a straight run (corners along a 45-degree staircase)."""
    if len(pts) < 3:
        return pts
    out = [pts[0]]
    for (x0, y0), (x1, y1), (x2, y2) in zip(pts[:-2], pts[1:-1], pts[2:], strict=True):
        ux, uy, vx, vy = x1 - x0, y1 - y0, x2 - x1, y2 - y1
        cross = abs(ux * vy - uy * vx)
        bound = 1e-9 * math.sqrt(ux * ux + uy * uy) * math.sqrt(vx * vx + vy * vy)
        if not (cross <= bound and ux * vx + uy * vy > 0):
            out.append((x1, y1))
    out.append(pts[-1])
    return out


# ---------------------------------------------------------------------------------- compiled kernels
# Grid arrays are padded by one blocked ring and flattened: cell (row, col) is index (row + 1) * wp + col + 1.
# `lab` holds the 4-connected region label (0 = blocked), `clear` a lower bound (cells) on the distance
# from any point of the cell to the nearest blocked cell. Corners: x, y, sxy (the product of the signs
# pointing from the corner to its blocked cell) and region label, as separate arrays.


@_jit
def _los(lab, clear, wp, px, py, qx, qy):
    """Exact: does segment p-q (grid coordinates, endpoints free) touch no blocked cell?"""
    col, row = math.floor(px), math.floor(py)
    qcol, qrow = math.floor(qx), math.floor(qy)
    dx, dy = qx - px, qy - py
    if dy == 0.0 and py == row:
        # Along a horizontal grid line: the cells on both sides are touched.
        for c in range(min(col, qcol), max(col, qcol) + 1):
            i = (row + 1) * wp + c + 1
            if lab[i] == 0 or lab[i - wp] == 0:
                return False
        return True
    if dx == 0.0 and px == col:
        for r in range(min(row, qrow), max(row, qrow) + 1):
            i = (r + 1) * wp + col + 1
            if lab[i] == 0 or lab[i - 1] == 0:
                return False
        return True
    if col == qcol and row == qrow:
        return True  # one convex free cell
    length = math.hypot(dx, dy)
    ux, uy = dx / length, dy / length
    sx = 1 if ux > 0 else -1
    sy = 1 if uy > 0 else -1
    t = 0.0
    # Each pass enters a new cell or jumps >= _TRACE_MIN_STEP: a generous bound, never reached.
    for _ in range(4 * (int(abs(dx) + abs(dy)) + 8)):
        i = (row + 1) * wp + col + 1
        c = clear[i]
        if c >= _TRACE_MIN_STEP:
            if length - t <= c:
                return True
            t += c
            col, row = math.floor(px + t * ux), math.floor(py + t * uy)
            continue
        tx = ((col + (1 if sx > 0 else 0)) - px) / ux if ux != 0.0 else math.inf
        ty = ((row + (1 if sy > 0 else 0)) - py) / uy if uy != 0.0 else math.inf
        t = tx if tx < ty else ty
        if t >= length:
            return True  # q lies in the current (free) cell
        if tx < ty:
            col += sx
        elif ty < tx:
            row += sy
        else:  # through a vertex: it touches both side cells
            if lab[i + sx] == 0 or lab[i + sy * wp] == 0:
                return False
            col += sx
            row += sy
        if lab[(row + 1) * wp + col + 1] == 0:
            return False
    return False


@_jit
def _snap(lab, wp, h, w, gx, gy, margin, snap_cells):
    """Grid point -> (found, x, y, padded cell index) in free space (see the module docstring)."""
    if not (math.isfinite(gx) and math.isfinite(gy)):
        return False, 0.0, 0.0, -1
    col, row = math.floor(gx), math.floor(gy)
    reach = math.ceil(snap_cells)
    if not (-reach <= col < w + reach and -reach <= row < h + reach):
        return False, 0.0, 0.0, -1
    if 0 <= col < w and 0 <= row < h and lab[(row + 1) * wp + col + 1] > 0:
        i = (row + 1) * wp + col + 1
        x, y = gx, gy
        # Within the margin of a blocked side neighbour: out to the margin.
        if x - col < margin and lab[i - 1] == 0:
            x = col + margin
        elif col + 1 - x < margin and lab[i + 1] == 0:
            x = col + 1 - margin
        if y - row < margin and lab[i - wp] == 0:
            y = row + margin
        elif row + 1 - y < margin and lab[i + wp] == 0:
            y = row + 1 - margin
        # Within the margin of a blocked diagonal neighbour's vertex: along the shorter axis.
        for ex in (0, 1):
            for ey in (0, 1):
                fx = x - col if ex == 0 else col + 1 - x
                fy = y - row if ey == 0 else row + 1 - y
                if fx < margin and fy < margin and lab[i + (2 * ex - 1) + (2 * ey - 1) * wp] == 0:
                    if fx >= fy:
                        x = col + margin if ex == 0 else col + 1 - margin
                    else:
                        y = row + margin if ey == 0 else row + 1 - margin
        return True, x, y, i
    # Inside a blocked cell or off the grid: the nearest point of the nearest free cell (a small window).
    best_r, best_c, best_d2 = -1, -1, snap_cells * snap_cells
    for r in range(max(row - reach, 0), min(row + reach, h - 1) + 1):
        for c in range(max(col - reach, 0), min(col + reach, w - 1) + 1):
            if lab[(r + 1) * wp + c + 1] > 0:
                ddx = max(c - gx, 0.0, gx - c - 1.0)
                ddy = max(r - gy, 0.0, gy - r - 1.0)
                if ddx * ddx + ddy * ddy <= best_d2:
                    best_r, best_c, best_d2 = r, c, ddx * ddx + ddy * ddy
    if best_r < 0:
        return False, 0.0, 0.0, -1
    x = min(max(gx, best_c + margin), best_c + 1 - margin)
    y = min(max(gy, best_r + margin), best_r + 1 - margin)
    return True, x, y, (best_r + 1) * wp + best_c + 1


@_jit
def _visible(lab, clear, wp, cx, cy, csxy, clab, label, px, py, ids, dist):
    """Fill ids/dist with the tangent-admissible corners of `label` visible from p; returns the count."""
    k = 0
    for u in range(len(cx)):
        if clab[u] != label:
            continue
        dx, dy = cx[u] - px, cy[u] - py
        # A shortest path through a corner never heads into its blocked quadrant.
        if csxy[u] * dx * dy > 0.0:
            continue
        if _los(lab, clear, wp, px, py, cx[u], cy[u]):
            ids[k] = u
            dist[k] = math.hypot(dx, dy)
            k += 1
    return k


@_jit
def _pair(lab, clear, wp, cx, cy, csxy, clab, D, ax, ay, la, bx, by, lb):
    """(distance in cells, first corner, last corner) between two snapped points.

    Corners are -1 for a straight segment; the distance is inf with corners -1 when the regions differ,
    and inf with corners -2 when the corner graph finds no route inside one region (the caller's
    grid fallback). Straight distances are recomputed by the callers with Python's `math.hypot` (it
    rounds differently from the C library's), to keep the former service's values to the last bit.
    """
    if la != lb:
        return math.inf, -1, -1
    if _los(lab, clear, wp, ax, ay, bx, by):
        return math.hypot(bx - ax, by - ay), -1, -1
    n = len(cx)
    ib, db = np.empty(n, np.int64), np.empty(n)
    kb = _visible(lab, clear, wp, cx, cy, csxy, clab, la, bx, by, ib, db)
    # Every corner admissible from a, keyed by the best route through it if it is visible from a; in
    # increasing key order, the first corner a sees gives the answer (usually after a few sight tests).
    key, cand, via = np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64)
    m = 0
    for u in range(n if kb else 0):
        if clab[u] != la:
            continue
        dx, dy = cx[u] - ax, cy[u] - ay
        if csxy[u] * dx * dy > 0.0:
            continue
        du = math.hypot(dx, dy)
        best, v = math.inf, -2
        for j in range(kb):
            val = du + D[u, ib[j]] + db[j]
            if val < best:
                best, v = val, ib[j]
        if best < math.inf:
            key[m], cand[m], via[m] = best, u, v
            m += 1
    rank = np.argsort(key[:m], kind="mergesort")
    best, bu, bv = math.inf, -2, -2
    for r in range(m):
        k = rank[r]
        if _los(lab, clear, wp, ax, ay, cx[cand[k]], cy[cand[k]]):
            best, bu, bv = key[k], cand[k], via[k]
            break
    return best, bu, bv


@_jit
def _pair_bounded(lab, clear, wp, cx, cy, csxy, clab, D, ax, ay, la, bx, by, lb, hu, hv):
    """`_pair`'s distance (the same float), with fewer sight tests: a route through a hint pair of
    corners (hu, hv) that a and b still see bounds the answer by `ub`, and a corner c with
    |a - c| + |c - b| > ub (outside the ellipse with foci a and b) lies on no shorter route, so it is
    neither sight-tested from b nor ranked from a. The optimal pair always passes (its route is at
    least that long and at most ub), so the minimum over the kept pairs is the minimum over all pairs,
    computed by the same expression. The corners returned may differ from `_pair`'s on an exact tie,
    which is why `path` keeps `_pair`. Returns (distance, first corner, last corner) like `_pair`."""
    if la != lb:
        return math.inf, -1, -1
    if _los(lab, clear, wp, ax, ay, bx, by):
        return math.hypot(bx - ax, by - ay), -1, -1
    n = len(cx)
    ub = math.inf
    if 0 <= hu < n and 0 <= hv < n and clab[hu] == la and clab[hv] == la:
        dxa, dya, dxb, dyb = cx[hu] - ax, cy[hu] - ay, cx[hv] - bx, cy[hv] - by
        if csxy[hu] * dxa * dya <= 0.0 and csxy[hv] * dxb * dyb <= 0.0:
            if _los(lab, clear, wp, bx, by, cx[hv], cy[hv]) and _los(lab, clear, wp, ax, ay, cx[hu], cy[hu]):
                ub = math.hypot(dxa, dya) + D[hu, hv] + math.hypot(dxb, dyb)
    limit = ub + _ELLIPSE_SLACK
    ib, db = np.empty(n, np.int64), np.empty(n)
    kb = 0
    for v in range(n):
        if clab[v] != la:
            continue
        dx, dy = cx[v] - bx, cy[v] - by
        if csxy[v] * dx * dy > 0.0:
            continue
        dv = math.hypot(dx, dy)
        if dv + math.hypot(cx[v] - ax, cy[v] - ay) > limit:
            continue
        if _los(lab, clear, wp, bx, by, cx[v], cy[v]):
            ib[kb] = v
            db[kb] = dv
            kb += 1
    key, cand, via = np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64)
    m = 0
    for u in range(n if kb else 0):
        if clab[u] != la:
            continue
        dx, dy = cx[u] - ax, cy[u] - ay
        if csxy[u] * dx * dy > 0.0:
            continue
        du = math.hypot(dx, dy)
        if du + math.hypot(cx[u] - bx, cy[u] - by) > limit:
            continue
        best, v = math.inf, -2
        for j in range(kb):
            val = du + D[u, ib[j]] + db[j]
            if val < best:
                best, v = val, ib[j]
        if best < math.inf:
            key[m], cand[m], via[m] = best, u, v
            m += 1
    rank = np.argsort(key[:m], kind="mergesort")
    best, bu, bv = math.inf, -2, -2
    for r in range(m):
        k = rank[r]
        if _los(lab, clear, wp, ax, ay, cx[cand[k]], cy[cand[k]]):
            best, bu, bv = key[k], cand[k], via[k]
            break
    return best, bu, bv


@_jit
def _distance_hinted(lab, clear, wp, h, w, cx, cy, csxy, clab, D, margin, snap_cells, ax, ay, bx, by, hu, hv):
    """`_distance` through `_pair_bounded` (hint corners hu, hv; -1 for none)."""
    oka, ax, ay, ca = _snap(lab, wp, h, w, ax, ay, margin, snap_cells)
    okb, bx, by, cb = _snap(lab, wp, h, w, bx, by, margin, snap_cells)
    if not (oka and okb):
        return math.inf, -1, -1, 0.0, 0.0
    d, u, v = _pair_bounded(lab, clear, wp, cx, cy, csxy, clab, D, ax, ay, lab[ca], bx, by, lab[cb], hu, hv)
    return d, u, v, bx - ax, by - ay


@_jit
def _distance(lab, clear, wp, h, w, cx, cy, csxy, clab, D, margin, snap_cells, ax, ay, bx, by):
    """(cells, first corner, last corner, b - a after snapping) between grid points a and b (`_pair`)."""
    oka, ax, ay, ca = _snap(lab, wp, h, w, ax, ay, margin, snap_cells)
    okb, bx, by, cb = _snap(lab, wp, h, w, bx, by, margin, snap_cells)
    if not (oka and okb):
        return math.inf, -1, -1, 0.0, 0.0
    d, u, v = _pair(lab, clear, wp, cx, cy, csxy, clab, D, ax, ay, lab[ca], bx, by, lab[cb])
    return d, u, v, bx - ax, by - ay


@_jit
def _batch(lab, clear, wp, h, w, cx, cy, csxy, clab, D, margin, snap_cells, a, b, out, corner, delta):
    for k in range(len(a)):
        out[k], corner[k], _, delta[k, 0], delta[k, 1] = _distance(
            lab,
            clear,
            wp,
            h,
            w,
            cx,
            cy,
            csxy,
            clab,
            D,
            margin,
            snap_cells,
            a[k, 0],
            a[k, 1],
            b[k, 0],
            b[k, 1],
        )


@_jit
def _source_table(lab, clear, wp, cx, cy, csxy, clab, D, label, px, py):
    """Geodesic (cells) from a snapped source point to every corner (inf where unreachable)."""
    n = len(cx)
    ids, dist = np.empty(n, np.int64), np.empty(n)
    k = _visible(lab, clear, wp, cx, cy, csxy, clab, label, px, py, ids, dist)
    g = np.full(n, math.inf)
    for i in range(k):
        row = D[ids[i]]
        di = dist[i]
        for u in range(n):
            val = di + row[u]
            if val < g[u]:
                g[u] = val
    return g


@_jit
def _field_point(lab, clear, wp, h, w, cx, cy, csxy, clab, g, margin, snap_cells, label, sx, sy, x, y):
    """(value, code, aux): geodesic (cells) from a fixed snapped source to grid point (x, y).

    code 0: value is the distance (inf where unreachable); 1: in straight sight, (value, aux) is
    p - source (the caller takes `math.hypot`, see `_pair`); 2: no corner route in the region, the grid
    fallback must answer. Candidate corners are taken in order of the distance they would give,
    ``g[v] + |v - p|``: the first visible one is the answer, so most queries need a few sight tests.
    """
    ok, px, py, cell = _snap(lab, wp, h, w, x, y, margin, snap_cells)
    if not ok or lab[cell] != label:
        return math.inf, 0, 0.0
    if _los(lab, clear, wp, sx, sy, px, py):
        return px - sx, 1, py - sy
    n = len(cx)
    key, order = np.empty(n), np.empty(n, np.int64)
    m = 0
    for u in range(n):
        if clab[u] != label or not g[u] < math.inf:
            continue
        dx, dy = cx[u] - px, cy[u] - py
        if csxy[u] * dx * dy > 0.0:
            continue
        key[m] = g[u] + math.hypot(dx, dy)
        order[m] = u
        m += 1
    rank = np.argsort(key[:m], kind="mergesort")
    for r in range(m):
        u = order[rank[r]]
        if _los(lab, clear, wp, px, py, cx[u], cy[u]):
            return key[rank[r]], 0, 0.0
    return math.inf, 2, 0.0


@_jit
def _field_at(
    lab, clear, wp, h, w, cx, cy, csxy, clab, g, margin, snap_cells, label, sx, sy, pts, out, aux, code
):
    """`_field_point` for each row of pts, into out / code / aux."""
    for k in range(len(pts)):
        out[k], code[k], aux[k] = _field_point(
            lab,
            clear,
            wp,
            h,
            w,
            cx,
            cy,
            csxy,
            clab,
            g,
            margin,
            snap_cells,
            label,
            sx,
            sy,
            pts[k, 0],
            pts[k, 1],
        )


@_jit
def _corner_edges(lab, clear, wp, cx, cy, csxy, clab):
    """Corner pairs (i < j) in one region that see each other and are tangent at both ends."""
    n = len(cx)
    ii, jj = [], []
    for i in range(n):
        for j in range(i + 1, n):
            if clab[i] != clab[j]:
                continue
            dxy = (cx[j] - cx[i]) * (cy[j] - cy[i])
            # A shortest path through a corner never heads into or straight away from its blocked
            # quadrant, so only such pairs can be consecutive path corners.
            if csxy[i] * dxy > 0.0 or csxy[j] * dxy > 0.0:
                continue
            if _los(lab, clear, wp, cx[i], cy[i], cx[j], cy[j]):
                ii.append(i)
                jj.append(j)
    out = np.empty((len(ii), 2), np.int64)
    for k in range(len(ii)):
        out[k, 0], out[k, 1] = ii[k], jj[k]
    return out


@_jit
def _los_world(lab, clear, wp, h, w, margin, snap_cells, ax, ay, bx, by):
    oka, ax, ay, ca = _snap(lab, wp, h, w, ax, ay, margin, snap_cells)
    okb, bx, by, cb = _snap(lab, wp, h, w, bx, by, margin, snap_cells)
    return oka and okb and _los(lab, clear, wp, ax, ay, bx, by)


# ---------------------------------------------------------------------------------- Python API
class DistanceField:
    """Geodesic distances from one fixed source: `at(points)` answers many queries cheaply.

    Built by `GeodesicService.distances_from`: the geodesic from the source to every corner is computed
    once, so a query is one line-of-sight test plus sight tests to the corners in order of the distance
    they would give (usually a handful). Its memory is one float per corner.
    """

    def __init__(self, service: GeodesicService, source: np.ndarray):
        self._svc = service
        self.source = np.asarray(source, dtype=np.float64)[:2].copy()
        snapped = service._locate(self.source)
        self._src = snapped  # None when the source is off the free space
        if snapped is None:
            self._g = None
            return
        (x, y), cell = snapped
        self._label = int(service._lab[cell])
        self._g = _source_table(*service._kernel_grid, service._D, self._label, x, y)

    def __call__(self, point) -> float:
        """Geodesic metres from the source to one world point (the oracle's per-step query)."""
        if self._src is None:
            return math.inf
        svc = self._svc
        gx, gy = svc._grid(point)
        (sx, sy), _ = self._src
        lab, clear, wp, cx, cy, csxy, clab = svc._kernel_grid
        m, s = _SNAP
        d, code, aux = _field_point(
            lab, clear, wp, svc._h, svc._w, cx, cy, csxy, clab, self._g, m, s, self._label, sx, sy, gx, gy
        )
        if code == 1:
            return math.hypot(d, aux) * svc.resolution
        if code == 2:
            return svc._distance(self._src, svc._locate(point))[0] * svc.resolution
        return d * svc.resolution

    def at(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) world points -> (N,) geodesic metres from the source (`inf` where unreachable)."""
        svc = self._svc
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), math.inf)
        if self._src is None:
            return out
        grid = (pts - svc._origin) / svc.resolution
        aux = np.empty(len(pts))
        code = np.empty(len(pts), dtype=np.int8)
        (sx, sy), _ = self._src
        lab, clear, wp, cx, cy, csxy, clab = svc._kernel_grid
        h, w = svc._h, svc._w
        m, s = _SNAP
        _field_at(
            lab, clear, wp, h, w, cx, cy, csxy, clab, self._g, m, s, self._label, sx, sy, grid, out, aux, code
        )
        for k in np.flatnonzero(code).tolist():
            if code[k] == 1:
                out[k] = math.hypot(out[k], aux[k])
            else:  # same region but no corner route: the pathological case the grid fallback answers
                out[k] = svc._distance(self._src, svc._locate(pts[k]))[0]
        return out * svc.resolution


class GeodesicService:
    """Exact geodesic distances and taut paths on an inflated `NavGrid` (see the module docstring)."""

    def __init__(self, navgrid: NavGrid):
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
        self.fallbacks = 0  # queries answered by the grid fallback (see _distance)
        self._hint = (-1, -1)  # corner pair of the last `distance` answer (see there)
        self._grid_graph = None
        self._free = free

        # Padded by one blocked ring so walks never index outside.
        pad = np.pad(free, 1, constant_values=False)
        self._wp = self._w + 2
        label = ndimage.label(pad)[0]  # 4-connected regions, 0 = blocked
        self._lab = np.ascontiguousarray(label.ravel(), dtype=np.int32)
        # Conservative clearance of any point of a cell from the blocked region (sphere tracing):
        # centre-to-centre distance minus sqrt(2) bounds point-to-square distance from below.
        edt = ndimage.distance_transform_edt(pad)
        self._clear = np.maximum(edt - _SQRT2 - _CLEAR_SAFETY, 0.0).ravel()

        self._build_corners(pad)
        self._kernel_grid = (
            self._lab,
            self._clear,
            self._wp,
            self._cx,
            self._cy,
            self._sxy,
            self._corner_label,
        )
        self._build_graph()
        self.build_seconds = time.perf_counter() - t0

    # ------------------------------------------------------------------ public API
    @property
    def n_corners(self) -> int:
        return len(self._corners)

    @property
    def corners(self) -> np.ndarray:
        """(n, 2) world positions of the (inset) convex corners paths bend at."""
        return self._corners * self.resolution + self._origin

    def nbytes(self) -> int:
        """Bytes of the arrays the service holds (fixed at build: nothing grows with queries)."""
        arrays = [self._lab, self._clear, self._corners, self._D, self._pred, self._edges, self._free]
        return int(sum(a.nbytes for a in arrays))

    def snap(self, point) -> np.ndarray | None:
        """The point moved into free space as queries see it, or None if it is too far from it."""
        s = self._locate(point)
        return None if s is None else np.asarray(s[0]) * self.resolution + self._origin

    def reachable(self, a, b) -> bool:
        sa, sb = self._locate(a), self._locate(b)
        return sa is not None and sb is not None and self._lab[sa[1]] == self._lab[sb[1]]

    def line_of_sight(self, a, b) -> bool:
        """True when the straight segment a-b (after snapping) is free."""
        ax, ay = self._grid(a)
        bx, by = self._grid(b)
        return bool(_los_world(self._lab, self._clear, self._wp, self._h, self._w, *_SNAP, ax, ay, bx, by))

    def distance(self, a, b) -> float:
        """Geodesic distance in metres between world points a and b; `math.inf` if unreachable.

        The corner pair of the previous answer bounds the next one (`_pair_bounded`): consecutive
        queries of a moving pair (the robot and its target, every step) mostly go round the same
        corners, so most corners need no sight test. The hint only speeds the search up: every answer
        is the same float as without it."""
        ax, ay = self._grid(a)
        bx, by = self._grid(b)
        hu, hv = self._hint
        d, u, v, dx, dy = _distance_hinted(*self._kernel_args, ax, ay, bx, by, hu, hv)
        if u >= 0:
            self._hint = (u, v)  # (one tuple store: threads sharing a service at worst get a worse hint)
        if u == -1 and d < math.inf:
            return math.hypot(dx, dy) * self.resolution
        if u == -2:
            return self._distance(self._locate(a), self._locate(b))[0] * self.resolution
        return d * self.resolution

    def batch_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N, 2), (N, 2) world points -> (N,) geodesic metres (row-wise pairs)."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if a.shape != b.shape:
            raise ValueError(f"batch_distance needs equal-length point arrays (got {a.shape} and {b.shape})")
        out, corner, delta = np.empty(len(a)), np.empty(len(a), dtype=np.int64), np.empty((len(a), 2))
        ga, gb = (a - self._origin) / self.resolution, (b - self._origin) / self.resolution
        _batch(*self._kernel_args, ga, gb, out, corner, delta)
        for k in np.flatnonzero((corner == -1) & (out < math.inf)).tolist():
            out[k] = math.hypot(delta[k, 0], delta[k, 1])
        for k in np.flatnonzero(corner == -2).tolist():
            out[k] = self._distance(self._locate(a[k]), self._locate(b[k]))[0]
        return out * self.resolution

    def distances_from(self, source) -> DistanceField:
        """A `DistanceField` for many queries against one fixed source."""
        return DistanceField(self, source)

    def path(self, a, b) -> np.ndarray:
        """(K, 2) world waypoints of a shortest path, first = a, last = b, every segment free.

        Raises ValueError when b cannot be reached from a (check `distance` or `reachable` first).
        Snapped endpoints add a short first/last leg from the given point to its snapped position.
        """
        a = np.asarray(a, dtype=np.float64)[:2]
        b = np.asarray(b, dtype=np.float64)[:2]
        sa, sb = self._locate(a), self._locate(b)
        if sa is None or sb is None or self._lab[sa[1]] != self._lab[sb[1]]:
            raise ValueError(
                f"no path from {a.tolist()} to {b.tolist()}: a point is off the free space or in a "
                "disconnected region (check GeodesicService.distance(...) < inf first)"
            )
        _, u, v, poly = self._distance(sa, sb)
        if poly is not None:
            inner = poly.tolist()
        else:
            chain = [] if u < 0 else self._corner_chain(u, v)
            cx, cy = self._cx_list, self._cy_list
            inner = _drop_collinear([sa[0], *((cx[k], cy[k]) for k in chain), sb[0]])
        res, ox, oy = self.resolution, self._ox, self._oy
        inner = [(x * res + ox, y * res + oy) for x, y in inner]
        # A snapped endpoint keeps a short leg from the given point (from inside a blocked cell that leg
        # cannot pass segment_free); every other segment was proven free by exact traversal.
        (ax, ay), (bx, by) = a.tolist(), b.tolist()
        (fx, fy), (lx, ly) = inner[0], inner[-1]
        head = [(ax, ay)] if max(abs(fx - ax), abs(fy - ay)) <= 1e-12 else [(ax, ay), inner[0]]
        tail = [(bx, by)] if max(abs(lx - bx), abs(ly - by)) <= 1e-12 else [inner[-1], (bx, by)]
        return np.array([*head, *inner[1:-1], *tail])

    def cache_info(self) -> dict:
        """Kept for callers of the former cached service: there is no cache (every count is zero)."""
        return {"cells": 0, "capacity": 0, "hits": 0, "misses": 0, "fallbacks": self.fallbacks}

    # ------------------------------------------------------------------ build
    def _build_corners(self, pad: np.ndarray) -> None:
        ll, lr, ul, ur = pad[:-1, :-1], pad[:-1, 1:], pad[1:, :-1], pad[1:, 1:]
        n_occ = (~ll).astype(np.int8) + ~lr + ~ul + ~ur
        # A convex corner of the blocked region: exactly one of the four cells around a vertex is
        # blocked. Vertex (i, j) of these arrays sits at grid coordinates x = j, y = i (cell units).
        vi, vj = np.nonzero(n_occ == 1)
        sx = np.where(~lr[vi, vj] | ~ur[vi, vj], 1.0, -1.0)  # +1: the blocked cell is to the right
        sy = np.where(~ul[vi, vj] | ~ur[vi, vj], 1.0, -1.0)  # +1: the blocked cell is above
        self._vertex = np.stack([vj, vi], axis=1).astype(np.float64)
        self._sign = np.stack([sx, sy], axis=1)
        self._sxy = np.ascontiguousarray(sx * sy)
        # Inset diagonally away from the blocked cell so the corner lies strictly inside free space.
        self._corners = self._vertex - CORNER_INSET_CELLS * self._sign
        self._cx = np.ascontiguousarray(self._corners[:, 0])
        self._cy = np.ascontiguousarray(self._corners[:, 1])
        self._cx_list, self._cy_list = self._cx.tolist(), self._cy.tolist()
        cell = np.floor(self._corners).astype(np.int64)
        self._corner_label = np.ascontiguousarray(self._lab[(cell[:, 1] + 1) * self._wp + cell[:, 0] + 1])

    def _build_graph(self) -> None:
        n = self.n_corners
        self._D = np.zeros((n, n))
        self._pred = np.full((n, n), -9999, dtype=np.int32)
        self._edges = np.zeros((0, 2), dtype=np.int64)
        self._kernel_args = (
            *self._kernel_grid[:3],
            self._h,
            self._w,
            *self._kernel_grid[3:],
            self._D,
            *_SNAP,
        )
        if n == 0:
            return
        self._edges = _corner_edges(*self._kernel_grid)
        i, j = self._edges[:, 0], self._edges[:, 1]
        w = np.linalg.norm(self._corners[j] - self._corners[i], axis=1)
        graph = coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
        self._D, self._pred = dijkstra(graph, directed=False, return_predecessors=True)
        self._kernel_args = (
            *self._kernel_grid[:3],
            self._h,
            self._w,
            *self._kernel_grid[3:],
            self._D,
            *_SNAP,
        )

    # ------------------------------------------------------------------ internals
    def _grid(self, point) -> tuple[float, float]:
        return (float(point[0]) - self._ox) / self.resolution, (float(point[1]) - self._oy) / self.resolution

    def _locate(self, point) -> tuple[tuple[float, float], int] | None:
        """World point (x, y[, z]) -> snapped (grid point, padded cell index), or None."""
        gx, gy = self._grid(point)
        ok, x, y, cell = _snap(self._lab, self._wp, self._h, self._w, gx, gy, *_SNAP)
        return ((x, y), int(cell)) if ok else None

    def _los(self, p, q) -> bool:
        """Is segment p-q (grid coordinates, both free) free?"""
        return bool(
            _los(self._lab, self._clear, self._wp, float(p[0]), float(p[1]), float(q[0]), float(q[1]))
        )

    def _distance(self, sa: tuple, sb: tuple) -> tuple:
        """(distance in cells, first corner, last corner, fallback polyline or None) of snapped points.

        Corners are -1 for a straight segment. The polyline (grid coordinates) is set only when the
        corner graph finds no route inside one region, which a pathological grid can cause.
        """
        (pa, ca), (pb, cb) = sa, sb
        lab, clear, wp, cx, cy, csxy, clab = self._kernel_grid
        d, u, v = _pair(lab, clear, wp, cx, cy, csxy, clab, self._D, *pa, int(lab[ca]), *pb, int(lab[cb]))
        if u == -1 and d < math.inf:
            return math.hypot(pb[0] - pa[0], pb[1] - pa[1]), -1, -1, None
        if u != -2:
            return d, int(u), int(v), None
        poly = self._grid_route(pa, ca, pb, cb)
        return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()), -1, -1, poly

    def _grid_route(self, pa, ca: int, pb, cb: int) -> np.ndarray:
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

        def unpadded(c: int) -> int:
            r, col = divmod(c, self._wp)
            return (r - 1) * self._w + col - 1

        start, goal = unpadded(ca), unpadded(cb)
        _, pred = dijkstra(self._grid_graph, directed=False, indices=start, return_predecessors=True)
        cells = [goal]
        while cells[-1] != start:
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


#: (margin, snap reach) in cells, as the kernels take them.
_SNAP = (float(CORNER_INSET_CELLS), float(SNAP_DISTANCE_CELLS))
