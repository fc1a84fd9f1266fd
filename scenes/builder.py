"""One builder for every floorplan mesh (generated or imported) -> a house folder (docs/DESIGN.md).

Pipeline (`build_house`):
1. Slice the Z-up metre mesh at SLICE_HEIGHTS and rasterise each section at GRID_RESOLUTION (closed
   surfaces by even-odd scanline fill of the raw section segments, open surfaces such as
   single-sided walls as lines), plus the horizontal faces between the slices (table tops on legs,
   low beds). A cell is *occupied* if any slice covers it; occupied at every height = wall,
   otherwise furniture.
2. Free space = inside the house and not occupied, decided from the building's outline
   (`scenes.outline`): outer doors up to MAX_OUTER_DOOR_WIDTH (front, patio, garage doors; or
   `max_door_width`) are closed by door boxes, the yard and courtyards reached only from outside are
   dropped, sealed pockets stay; floor inside the outline lost through a wider opening is reported.
   Inflating it by NAV_INFLATION_RADIUS and keeping the largest region gives the navigation grid,
   so nothing can leave the map.
3. Occupied cells are covered greedily by maximal rectangles (dm_control `covering` style), per
   class: walls and closed outer doors get WALL_HEIGHT; furniture gets its own top, found by casting
   rays down onto the mesh.
4. house.xml = floor + boxes (the only collision geometry) + the mesh as a visual-only geom + lights +
   spawn sites; scene.xml adds the robot and SCENE_HUMANS humanoids at the spawn mount points.
5. Everything is written to a temp folder, scene.xml is compiled as a check, then the folder is
   renamed into place: bad input leaves nothing behind.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from commnav.fileio import atomic_write_bytes
from commnav.scenes import agents
from commnav.scenes.config import (
    GENERATOR_VERSION,
    GRID_RESOLUTION,
    GROUP_FLOOR,
    GROUP_STRUCTURE,
    GROUP_VISUAL_MESH,
    MAX_LOST_FLOOR_SHARE,
    MAX_OUTER_DOOR_WIDTH,
    MIN_FREE_AREA,
    MIN_REGION_AREA,
    NAV_INFLATION_RADIUS,
    OUTLINE_GAP_WIDTH,
    PHYSICS_TIMESTEP,
    SCENE_HUMANS,
    SLICE_HEIGHTS,
    SPAWN_CLEARANCE,
    STRUCTURE_KINDS,
    SURFACE_MIN_HEIGHT,
    WALL_HEIGHT,
    WALL_THICKNESS,
)
from commnav.scenes.importer import SceneError, SceneWarning
from commnav.scenes.navgrid import NavGrid
from commnav.scenes.outline import Outline, classify, detect_rooms

#: Files of a house folder, in hashing order (meta.json is hashed without its own hash field).
HOUSE_FILES = (
    "floorplan.obj",
    "house.xml",
    "scene.xml",
    "occupancy.npy",
    "occupancy.json",
    "navgrid.npy",
    "navgrid.json",
    "preview.png",
)
_EPS = 1e-6
#: Bounds within this fraction of a cell of a cell boundary snap to it (float32 formats such as STL,
#: and imported meshes quantised to MESH_QUANTUM, under 1% of a cell).
_SNAP_TOL = 2e-2
#: Permissions of a finished house folder (rwxr-xr-x).
_FOLDER_MODE = 0o755
#: A mesh thinner than this (m) in z has no height.
_MIN_MESH_HEIGHT = 0.01
#: Section end points closer than this (m) are one point when telling closed curves from open ones.
#: A binary step (about 1e-6): end points of quantised meshes (scenes.importer, binary multiples) cut
#: at decimal heights would sit exactly halfway on a decimal step and split on float noise.
_POINT_MERGE = 2.0**-20
#: Section coordinates this close (in cells) to a row centre count as on it.
_ROW_SNAP = 1e-6
#: Rounds of stripping dangling segment tails off closed curves (longer tails stay open lines).
_TAIL_PRUNE_ROUNDS = 64
#: Open section polylines are sampled this finely (fraction of a cell) when drawn as lines.
_LINE_SAMPLES_PER_CELL = 4
_RGBA_WALL = (0.82, 0.80, 0.76, 1.0)
_RGBA_FURNITURE = (0.55, 0.40, 0.28, 1.0)
_RGBA_MESH = (0.90, 0.88, 0.84, 1.0)
_RGBA_DOOR = (0.45, 0.30, 0.20, 1.0)


# --- footprint -------------------------------------------------------------------------------------
@dataclass
class Footprint:
    """Rasterised slices of a mesh: which cells each slice height covers (horizontal faces between the
    slices included: `add_horizontal_surfaces`)."""

    origin: tuple[float, float]
    resolution: float
    slices: np.ndarray  # (K, H, W) bool, K = len(heights)
    heights: tuple[float, ...]

    @property
    def occupied(self) -> np.ndarray:
        return self.slices.any(axis=0)

    @property
    def tall(self) -> np.ndarray:
        """Occupied at every slice height: walls."""
        return self.slices.all(axis=0)


def grid_frame(
    bounds: np.ndarray, resolution: float = GRID_RESOLUTION
) -> tuple[tuple[float, float], tuple[int, int]]:
    """Grid origin (snapped to the resolution) and (H, W) covering the mesh's xy bounds."""
    lo = np.floor(bounds[0, :2] / resolution + _SNAP_TOL) * resolution
    hi = bounds[1, :2]
    w = max(1, int(math.ceil((hi[0] - lo[0]) / resolution - _SNAP_TOL)))
    h = max(1, int(math.ceil((hi[1] - lo[1]) / resolution - _SNAP_TOL)))
    return (float(lo[0]), float(lo[1])), (h, w)


def slice_footprint(
    mesh: trimesh.Trimesh, heights: tuple[float, ...] = SLICE_HEIGHTS, resolution: float = GRID_RESOLUTION
) -> Footprint:
    """Slice `mesh` at `heights` and rasterise every section on one grid."""
    origin, shape = grid_frame(mesh.bounds, resolution)
    lines, to_3d, face_index = trimesh.intersections.mesh_multiplane(
        mesh, plane_origin=[0.0, 0.0, 0.0], plane_normal=[0.0, 0.0, 1.0], heights=list(heights)
    )
    solid_faces = closed_surface_faces(mesh)
    slices = np.zeros((len(heights), *shape), dtype=bool)
    for k, (seg2d, tf, faces) in enumerate(zip(lines, to_3d, face_index, strict=True)):
        if len(seg2d) == 0:
            continue
        tf = np.asarray(tf)
        seg = (np.asarray(seg2d, dtype=np.float64).reshape(-1, 2) @ tf[:2, :2].T + tf[:2, 3]).reshape(
            -1, 2, 2
        )
        # Sections of closed surfaces are filled; surfaces with a rim (single-sided walls) are lines,
        # even where their sections happen to close up (four wall quads around a room).
        solid = solid_faces[np.asarray(faces, dtype=np.int64)]
        closed, open_ = split_closed_segments(seg[solid])
        slices[k] = rasterise_closed(seg[solid][closed], origin, shape, resolution)
        thin = np.concatenate([seg[solid][open_], seg[~solid]])
        if len(thin):
            slices[k] |= rasterise_lines(list(thin), origin, shape, resolution)
    add_horizontal_surfaces(mesh, heights, slices, origin, resolution)
    return Footprint(origin, resolution, slices, tuple(float(h) for h in heights))


def add_horizontal_surfaces(
    mesh: trimesh.Trimesh,
    heights: tuple[float, ...],
    slices: np.ndarray,
    origin: tuple[float, float],
    resolution: float,
) -> None:
    """Mark the cells under every horizontal face between SURFACE_MIN_HEIGHT and the top slice as
    occupied at the highest slice at or below the face (the lowest slice for a face below it).

    A table top (0.72-0.76 m on thin legs), a desk, a bench or a low bed lies between the slice heights,
    so slicing alone sees only the legs and lets walkers through the top. Boxes standing on the floor
    (generated furniture) are unchanged: their tops lie over cells their own slices already cover.
    Each face is rasterised like a section (cell centres, half-open rows) on its own bounding window,
    so overlapping faces (a top over its underside) cannot cancel."""
    if len(mesh.faces) == 0:
        return
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    z = tri[:, :, 2]
    flat = (
        (z.max(axis=1) - z.min(axis=1) <= _EPS) & (z[:, 0] >= SURFACE_MIN_HEIGHT) & (z[:, 0] <= heights[-1])
    )
    if not flat.any():
        return
    hs = np.asarray(heights, dtype=np.float64)
    level = np.maximum(np.searchsorted(hs, z[flat, 0] + _EPS, side="right") - 1, 0)
    shape = slices.shape[1:]
    for t, k in zip(tri[flat], level, strict=True):
        xy = t[:, :2]
        c0 = max(int(math.floor((xy[:, 0].min() - origin[0]) / resolution)) - 1, 0)
        r0 = max(int(math.floor((xy[:, 1].min() - origin[1]) / resolution)) - 1, 0)
        c1 = min(int(math.ceil((xy[:, 0].max() - origin[0]) / resolution)) + 1, shape[1])
        r1 = min(int(math.ceil((xy[:, 1].max() - origin[1]) / resolution)) + 1, shape[0])
        if c1 <= c0 or r1 <= r0:
            continue
        seg = np.stack([xy, np.roll(xy, -1, axis=0)], axis=1)  # the triangle's three edges
        sub = (origin[0] + c0 * resolution, origin[1] + r0 * resolution)
        slices[k, r0:r1, c0:c1] |= rasterise_closed(seg, sub, (r1 - r0, c1 - c0), resolution)


def closed_surface_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """Per face: True when its connected surface has no rim, i.e. every edge is shared by an even
    number of faces (closed volumes, including ones touching along an edge); False for open sheets."""
    n_faces = len(mesh.faces)
    _, inverse, counts = np.unique(mesh.edges_sorted, axis=0, return_inverse=True, return_counts=True)
    rim = (counts[inverse.ravel()] % 2 == 1).reshape(-1, 3).any(axis=1)
    adjacency = np.asarray(mesh.face_adjacency, dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix(
        (np.ones(len(adjacency)), (adjacency[:, 0], adjacency[:, 1])), shape=(n_faces, n_faces)
    )
    _, component = connected_components(graph, directed=False)
    open_component = np.zeros(int(component.max()) + 1, dtype=bool)
    np.logical_or.at(open_component, component, rim)
    return ~open_component[component]


def split_closed_segments(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masks (closed, open) over section segments (N, 2, 2). Closed: in a connected piece whose every
    end point is shared by an even number of segments (closed curves, pinches allowed), after dangling
    tails are pruned; everything else (single-sided walls, broken meshes) is open."""
    n = len(seg)
    if n == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)
    keys = np.round(seg.reshape(-1, 2) / _POINT_MERGE).astype(np.int64)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    ids = ids.reshape(n, 2)
    n_pts = int(ids.max()) + 1
    degenerate = ids[:, 0] == ids[:, 1]  # shorter than the merge distance: no edge of the graph
    live = ~degenerate
    for _ in range(_TAIL_PRUNE_ROUNDS):
        degree = np.bincount(ids[live].ravel(), minlength=n_pts)
        tail = live & ((degree[ids[:, 0]] == 1) | (degree[ids[:, 1]] == 1))
        if not tail.any():
            break
        live &= ~tail
    degree = np.bincount(ids[live].ravel(), minlength=n_pts)
    graph = coo_matrix((np.ones(int(live.sum())), (ids[live, 0], ids[live, 1])), shape=(n_pts, n_pts))
    _, component = connected_components(graph, directed=False)
    odd = np.zeros(int(component.max()) + 1, dtype=bool)
    np.logical_or.at(odd, component, degree % 2 == 1)
    in_closed_piece = ~odd[component[ids[:, 0]]] & (degree[ids[:, 0]] > 0)
    # Degenerate pieces of a closed curve stay in it: float noise can make one straddle a row centre,
    # and dropping its crossing would flip that row's parity.
    closed = (live | degenerate) & in_closed_piece
    open_ = ~closed & ~degenerate
    return closed, open_


def rasterise_closed(
    seg: np.ndarray, origin: tuple[float, float], shape: tuple[int, int], resolution: float
) -> np.ndarray:
    """Even-odd scanline fill of closed section curves given as segments (N, 2, 2): a cell is inside
    when its centre is. A row with an odd crossing count (numerically broken input) keeps only the
    cells its crossings fall in, so damage stays on that row."""
    out = np.zeros(shape, dtype=bool)
    if len(seg) == 0:
        return out
    (x1, y1), (x2, y2) = seg[:, 0].T, seg[:, 1].T
    # Row-centre units; a shared end point within float noise of a row centre must land on the same
    # side of it for both of its segments, so those are snapped onto the row.
    gy1 = _snap_to_int((y1 - origin[1]) / resolution - 0.5)
    gy2 = _snap_to_int((y2 - origin[1]) / resolution - 0.5)
    lo, hi = np.minimum(gy1, gy2), np.maximum(gy1, gy2)
    # Rows r with lo <= r < hi (half-open, so a vertex on a row centre is counted once).
    r_lo = np.clip(np.ceil(lo), 0, shape[0]).astype(np.int64)
    r_hi = np.clip(np.ceil(hi), 0, shape[0]).astype(np.int64)
    count = np.maximum(r_hi - r_lo, 0)
    keep = count > 0
    if not keep.any():
        return out
    idx = np.repeat(np.flatnonzero(keep), count[keep])
    starts = np.repeat(np.cumsum(count[keep]) - count[keep], count[keep])
    rows = r_lo[idx] + (np.arange(len(idx)) - starts)
    t = (rows - gy1[idx]) / (gy2[idx] - gy1[idx])
    xs = ((x1[idx] + t * (x2[idx] - x1[idx])) - origin[0]) / resolution - 0.5  # column-centre units
    order = np.lexsort((xs, rows))
    rows, xs = rows[order], xs[order]
    per_row = np.bincount(rows, minlength=shape[0])
    odd_row = (per_row % 2 == 1)[rows]
    if odd_row.any():
        cols = np.clip(np.floor(xs[odd_row] + 0.5), 0, shape[1] - 1).astype(np.int64)
        out[rows[odd_row], cols] = True
        rows, xs = rows[~odd_row], xs[~odd_row]
    r_pair, x_in, x_out = rows[0::2], xs[0::2], xs[1::2]
    c0 = np.clip(np.ceil(x_in), 0, shape[1]).astype(np.int64)
    c1 = np.clip(np.floor(x_out) + 1, 0, shape[1]).astype(np.int64)
    fill = c1 > c0
    diff = np.zeros((shape[0], shape[1] + 1), dtype=np.int32)
    np.add.at(diff, (r_pair[fill], c0[fill]), 1)
    np.add.at(diff, (r_pair[fill], c1[fill]), -1)
    return out | (np.cumsum(diff[:, :-1], axis=1) > 0)


def _snap_to_int(v: np.ndarray) -> np.ndarray:
    near = np.round(v)
    return np.where(np.abs(v - near) < _ROW_SNAP, near, v)


def rasterise_lines(
    lines: list[np.ndarray], origin: tuple[float, float], shape: tuple[int, int], resolution: float
) -> np.ndarray:
    """Mark every cell an open polyline passes through (thin walls without thickness)."""
    out = np.zeros(shape, dtype=bool)
    pts = []
    for line in lines:
        for a, b in zip(line[:-1], line[1:], strict=True):
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / resolution * _LINE_SAMPLES_PER_CELL)) + 1)
            pts.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    if not pts:
        return out
    p = np.concatenate(pts)
    # The grid spans the mesh bounds, so only a line lying on the far bound itself falls outside:
    # clamp it onto the edge cells instead of losing the wall.
    col = np.clip(np.floor((p[:, 0] - origin[0]) / resolution).astype(np.int64), 0, shape[1] - 1)
    row = np.clip(np.floor((p[:, 1] - origin[1]) / resolution).astype(np.int64), 0, shape[0] - 1)
    out[row, col] = True
    return out


def navigable_grid(occupancy: NavGrid) -> tuple[NavGrid | None, int]:
    """Inflate the free space by NAV_INFLATION_RADIUS, drop pockets under MIN_REGION_AREA and keep the
    largest region. Returns (grid or None when nothing is left, number of regions kept before)."""
    inflated = occupancy.inflated(NAV_INFLATION_RADIUS)
    labels, n = ndimage.label(inflated.free, structure=np.ones((3, 3), dtype=int))
    if n == 0:
        return None, 0
    sizes = np.bincount(labels.ravel())[1:] * occupancy.resolution**2
    regions = int((sizes >= MIN_REGION_AREA).sum())
    keep = labels == 1 + int(np.argmax(sizes))
    return NavGrid(keep, inflated.origin, inflated.resolution, inflated.inflation_radius), regions


def detected_layout(outline: Outline, nav: NavGrid) -> dict:
    """Rooms and doors of an imported plan, found from its geometry (`outline.detect_rooms`), in the
    generator's meta format; closed outer doors are doors of kind "outer" to room -1 (outside)."""
    res, (ox, oy) = nav.resolution, nav.origin
    labels, n_rooms, found = detect_rooms(outline.inside, res, outline.building)

    def world(cells: np.ndarray) -> np.ndarray:
        return np.column_stack([ox + (cells[:, 1] + 0.5) * res, oy + (cells[:, 0] + 0.5) * res])

    rooms = []
    for k in range(1, n_rooms + 1):
        cells = np.argwhere(labels == k)
        xy = world(cells)
        lo, hi = xy.min(axis=0) - 0.5 * res, xy.max(axis=0) + 0.5 * res
        rooms.append(
            {
                "name": f"room_{k - 1}",
                "kind": "room",
                "rect": [_r(lo[0]), _r(lo[1]), _r(hi[0]), _r(hi[1])],
                "center": [_r(v) for v in xy.mean(axis=0)],
                "area": _r(len(cells) * res**2),
                "navigable_fraction": _r(nav.free[cells[:, 0], cells[:, 1]].mean()),
            }
        )
    doors = []
    for door in found:
        centre = world(door["cells"]).mean(axis=0)
        dr, dc = door["direction"]
        doors.append(
            {
                "rooms": [door["rooms"][0] - 1, door["rooms"][1] - 1],
                "center": [_r(centre[0]), _r(centre[1])],
                "width": _r(door["width"]),
                "wall_axis": "x" if abs(dc) >= abs(dr) else "y",
                "kind": "door",
            }
        )
    plugs, n_plugs = ndimage.label(outline.plugs, structure=np.ones((3, 3), dtype=int))
    for k in range(1, n_plugs + 1):
        cells = np.argwhere(plugs == k)
        xy = world(cells)
        extent = xy.max(axis=0) - xy.min(axis=0) + res
        around = labels[
            ndimage.binary_dilation(plugs == k, structure=np.ones((3, 3), dtype=bool), iterations=3)
        ]
        touching = [int(v) - 1 for v in np.unique(around[around > 0])]
        doors.append(
            {
                "rooms": [touching[0] if touching else -1, -1],
                "center": [_r(v) for v in xy.mean(axis=0)],
                "width": _r(extent.max()),
                "wall_axis": "x" if extent[0] >= extent[1] else "y",
                "kind": "outer",
            }
        )
    return {"rooms": rooms, "doors": doors, "furniture": []}


def room_navigable_fractions(nav: NavGrid, rooms: list[dict]) -> list[float]:
    """Fraction of each room's floor (its "rect" between wall centre lines, less half a wall) that is
    free in `nav`, the navigable region: 0 for a room no one can reach."""
    out = []
    for room in rooms:
        x0, y0, x1, y1 = room["rect"]
        t2 = 0.5 * WALL_THICKNESS
        lo = nav.world_to_cell(np.array([x0 + t2 + _EPS, y0 + t2 + _EPS]))
        hi = nav.world_to_cell(np.array([x1 - t2 - _EPS, y1 - t2 - _EPS]))
        r0, c0 = np.maximum(lo, 0)
        r1, c1 = np.minimum(hi + 1, nav.shape)
        window = nav.free[r0:r1, c0:c1]
        out.append(float(window.mean()) if window.size else 0.0)
    return out


# --- boxes -----------------------------------------------------------------------------------------
def cover_rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy cover of `mask` by maximal rectangles (r0, c0, r1, c1), half-open, in row-major order of
    their first cell; rectangles may overlap inside the mask but never leave it."""
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    todo = mask.copy()
    flat = todo.ravel()
    rects = []
    pos = 0
    while True:
        pos += int(np.argmax(flat[pos:]))
        if not flat[pos]:
            break
        r, c = divmod(pos, w)
        best = None
        for first in ("row", "col"):
            if first == "row":
                run = mask[r, c:]
                cw = len(run) if run.all() else int(np.argmin(run))
                rows = mask[r:, c : c + cw].all(axis=1)
                rh = len(rows) if rows.all() else int(np.argmin(rows))
            else:
                run = mask[r:, c]
                rh = len(run) if run.all() else int(np.argmin(run))
                cols = mask[r : r + rh, c:].all(axis=0)
                cw = len(cols) if cols.all() else int(np.argmin(cols))
            gain = int(todo[r : r + rh, c : c + cw].sum())
            if best is None or gain > best[0]:
                best = (gain, (r, c, r + rh, c + cw))
        r0, c0, r1, c1 = best[1]
        todo[r0:r1, c0:c1] = False
        rects.append(best[1])
    return rects


def structure_boxes(mesh: trimesh.Trimesh, footprint: Footprint) -> list[dict]:
    """Collision boxes for the occupied footprint: {"pos", "size" (half extents), "kind"}."""
    res, (ox, oy) = footprint.resolution, footprint.origin
    boxes = []
    for r0, c0, r1, c1 in cover_rectangles(footprint.tall):
        boxes.append(_box(ox, oy, res, r0, c0, r1, c1, WALL_HEIGHT, "wall"))
    low = footprint.occupied & ~footprint.tall
    if not low.any():
        return boxes
    tops = _furniture_tops(mesh, footprint, low)
    # Cover each slice signature (which heights a cell is occupied at) on its own, so pieces of
    # different heights standing side by side keep their own tops.
    weights = (1 << np.arange(len(footprint.heights)))[:, None, None]
    signature = np.where(low, (footprint.slices * weights).sum(axis=0), 0)
    for sig in np.unique(signature[signature > 0]):
        for r0, c0, r1, c1 in cover_rectangles(signature == sig):
            top = float(np.nanmax(tops[r0:r1, c0:c1]))
            boxes.append(_box(ox, oy, res, r0, c0, r1, c1, top, "furniture"))
    return boxes


def door_boxes(plugs: np.ndarray, footprint: Footprint) -> list[dict]:
    """Wall-height boxes closing the outer openings (`outline.Outline.plugs`): the world's edge."""
    res, (ox, oy) = footprint.resolution, footprint.origin
    return [_box(ox, oy, res, *rect, WALL_HEIGHT, "door") for rect in cover_rectangles(plugs)]


def _box(ox: float, oy: float, res: float, r0: int, c0: int, r1: int, c1: int, top: float, kind: str) -> dict:
    x0, x1, y0, y1 = ox + c0 * res, ox + c1 * res, oy + r0 * res, oy + r1 * res
    return {
        "pos": [_r(0.5 * (x0 + x1)), _r(0.5 * (y0 + y1)), _r(0.5 * top)],
        "size": [_r(0.5 * (x1 - x0)), _r(0.5 * (y1 - y0)), _r(0.5 * top)],
        "kind": kind,
    }


def _furniture_tops(mesh: trimesh.Trimesh, footprint: Footprint, low: np.ndarray) -> np.ndarray:
    """Per-cell top (m) of the furniture: a ray cast down from the first free slice above the highest
    occupied one (or WALL_HEIGHT) onto the mesh; NaN outside `low`."""
    heights = np.asarray(footprint.heights)
    ceilings = np.append(heights[1:], max(WALL_HEIGHT, heights[-1]))  # the slice above each slice
    highest = len(heights) - 1 - np.argmax(footprint.slices[::-1], axis=0)  # index of highest occupied
    rows, cols = np.nonzero(low)
    start = ceilings[highest[rows, cols]]
    floor_z = heights[highest[rows, cols]]
    res, (ox, oy) = footprint.resolution, footprint.origin
    origins = np.column_stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res, start])
    directions = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    hit_z = np.full(len(origins), np.nan)
    locations, index_ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    if len(index_ray):
        hit_z[index_ray] = locations[:, 2]
    # No hit (thin geometry between cell centres): assume it reaches the free slice above.
    top = np.where(np.isnan(hit_z), start, np.clip(hit_z, floor_z, start))
    tops = np.full(low.shape, np.nan)
    tops[rows, cols] = top
    return tops


# --- spawn mount points ------------------------------------------------------------------------------
def spawn_points(occupancy: NavGrid, nav: NavGrid, count: int = SCENE_HUMANS) -> dict:
    """Deterministic mount points: the robot at the most open navigable cell, humans by farthest-point
    sampling from it (preferring SPAWN_CLEARANCE from obstacles)."""
    clearance = ndimage.distance_transform_edt(np.pad(occupancy.free, 1))[1:-1, 1:-1] * occupancy.resolution
    cells = np.argwhere(nav.free)
    clear = clearance[cells[:, 0], cells[:, 1]]
    roomy = cells[clear >= SPAWN_CLEARANCE + NAV_INFLATION_RADIUS]
    pool = roomy if len(roomy) > count else cells
    robot_cell = cells[int(np.argmax(clear))]
    chosen = [robot_cell]
    pool_xy = nav.cell_to_world(pool)
    nearest = np.linalg.norm(pool_xy - nav.cell_to_world(robot_cell), axis=1)
    for _ in range(count):
        k = int(np.argmax(nearest))
        chosen.append(pool[k])
        nearest = np.minimum(nearest, np.linalg.norm(pool_xy - pool_xy[k], axis=1))
    xy = nav.cell_to_world(np.array(chosen))
    return {
        "robot": [_r(xy[0, 0]), _r(xy[0, 1]), 0.0],
        "humans": [[_r(p[0]), _r(p[1])] for p in xy[1:]],
    }


# --- MJCF ------------------------------------------------------------------------------------------
def house_xml_tree(
    name: str, boxes: list[dict], bounds: np.ndarray, spawn: dict, mesh_file: str
) -> ET.Element:
    """The arena: floor, structure boxes, the floorplan mesh (visual only), lights, spawn sites."""
    fmt = agents.fmt
    root = ET.Element("mujoco", model=f"house_{name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=fmt(PHYSICS_TIMESTEP), integrator="implicitfast")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(
        visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.45 0.45 0.45", specular="0.05 0.05 0.05"
    )
    ET.SubElement(visual, "map", znear="0.01")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset,
        "texture",
        name="floor_texture",
        type="2d",
        builtin="checker",
        rgb1="0.72 0.66 0.58",
        rgb2="0.64 0.58 0.50",
        width="256",
        height="256",
    )
    ET.SubElement(
        asset, "material", name="floor_material", texture="floor_texture", texrepeat="1 1", texuniform="true"
    )
    ET.SubElement(asset, "material", name="wall_material", rgba=fmt(_RGBA_WALL))
    ET.SubElement(asset, "material", name="furniture_material", rgba=fmt(_RGBA_FURNITURE))
    if any(b["kind"] == "door" for b in boxes):  # only imports have closed outer doors
        ET.SubElement(asset, "material", name="door_material", rgba=fmt(_RGBA_DOOR))
    ET.SubElement(asset, "mesh", name="floorplan", file=mesh_file, inertia="shell")

    world = ET.SubElement(root, "worldbody")
    centre = 0.5 * (bounds[0, :2] + bounds[1, :2])
    half = 0.5 * (bounds[1, :2] - bounds[0, :2]) + 1.0
    top = max(WALL_HEIGHT, float(bounds[1, 2]))
    ET.SubElement(
        world,
        "light",
        name="sun",
        directional="true",
        pos=fmt([centre[0], centre[1], top + 4.0]),
        dir="0.3 0.2 -1",
        diffuse="0.5 0.5 0.5",
        castshadow="false",
    )
    ET.SubElement(
        world,
        "light",
        name="fill",
        pos=fmt([centre[0], centre[1], top + 1.0]),
        dir="0 0 -1",
        diffuse="0.3 0.3 0.3",
        castshadow="false",
    )
    ET.SubElement(
        world,
        "geom",
        name="floor",
        type="plane",
        pos=fmt([centre[0], centre[1], 0.0]),
        size=fmt([half[0], half[1], 0.1]),
        material="floor_material",
        group=str(GROUP_FLOOR),
        contype=str(agents.COLLISION_BIT_WORLD),
        conaffinity=str(agents.COLLISION_BIT_WORLD),
    )
    counters = dict.fromkeys(STRUCTURE_KINDS, 0)
    for b in boxes:
        kind = b["kind"]
        ET.SubElement(
            world,
            "geom",
            name=f"{kind}_{counters[kind]}",
            type="box",
            pos=fmt(b["pos"]),
            size=fmt(b["size"]),
            material=f"{kind}_material",
            group=str(GROUP_STRUCTURE),
            contype=str(agents.STRUCTURE_CONTYPE),
            conaffinity=str(agents.STRUCTURE_CONAFFINITY),
            condim="1",
        )
        counters[kind] += 1
    ET.SubElement(
        world,
        "geom",
        name="floorplan_visual",
        type="mesh",
        mesh="floorplan",
        rgba=fmt(_RGBA_MESH),
        group=str(GROUP_VISUAL_MESH),
        contype="0",
        conaffinity="0",
    )
    rx, ry, _ = spawn["robot"]
    ET.SubElement(
        world, "site", name="robot_spawn", pos=fmt([rx, ry, 0.0]), size="0.05", rgba="1 0 0 0.5", group="5"
    )
    for k, (hx, hy) in enumerate(spawn["humans"]):
        ET.SubElement(
            world,
            "site",
            name=f"human_spawn_{k}",
            pos=fmt([hx, hy, 0.0]),
            size="0.05",
            rgba="0 0 1 0.5",
            group="5",
        )
    return root


def scene_xml_tree(house: ET.Element, spawn: dict) -> ET.Element:
    """house.xml plus the robot at its spawn point and SCENE_HUMANS mocap humanoids."""
    root = copy.deepcopy(house)
    root.set("model", root.get("model").replace("house_", "scene_", 1))
    world = root.find("worldbody")
    rx, ry, _ = spawn["robot"]
    world.append(agents.robot_body_element(rx, ry))
    for k, (hx, hy) in enumerate(spawn["humans"][:SCENE_HUMANS]):
        world.append(agents.humanoid_body_element(k, hx, hy))
    actuator = ET.SubElement(root, "actuator")
    actuator.extend(agents.robot_actuator_elements())
    return root


# --- the house folder ------------------------------------------------------------------------------
def build_house(
    mesh: trimesh.Trimesh,
    out_dir: Path,
    *,
    name: str,
    split: str,
    seed: int | None = None,
    source: dict | None = None,
    layout: dict | None = None,
    strict: bool = False,
    max_door_width: float = MAX_OUTER_DOOR_WIDTH,
) -> dict:
    """Build the house folder `out_dir` (replaced if it exists) from a Z-up metre floorplan mesh with
    the floor at z = 0. `layout` is the generator's description (rooms, doors, furniture) if any;
    `max_door_width` (m) is the widest outer opening closed as a door (docs/OWN_HOUSES.md).
    Returns meta.json's content. Raises SceneError on unusable input, leaving `out_dir` untouched."""
    from commnav.scenes.preview import render_preview

    out_dir = Path(out_dir)
    meta, files, grids = house_files(
        mesh,
        name=name,
        split=split,
        seed=seed,
        source=source,
        layout=layout,
        strict=strict,
        max_door_width=max_door_width,
    )
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out_dir.parent))
    os.chmod(tmp, _FOLDER_MODE)  # mkdtemp makes it private; houses are shared data
    try:
        for fname, data in files.items():
            atomic_write_bytes(tmp / fname, data)
        for stem, grid in grids.items():  # NavGrid.save: the one writer of the grid format
            grid.save(tmp, stem)
            files.update({f: (tmp / f).read_bytes() for f in (f"{stem}.npy", f"{stem}.json")})
        files["preview.png"] = render_preview(tmp, meta)
        atomic_write_bytes(tmp / "preview.png", files["preview.png"])
        atomic_write_bytes(tmp / "meta.json", _hashed_meta_bytes(files, meta))
        _check_compiles(tmp / "scene.xml")
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def house_files(
    mesh: trimesh.Trimesh,
    *,
    name: str,
    split: str,
    seed: int | None,
    source: dict | None,
    layout: dict | None,
    strict: bool,
    max_door_width: float = MAX_OUTER_DOOR_WIDTH,
) -> tuple[dict, dict[str, bytes], dict[str, NavGrid]]:
    """Everything of a house folder but preview.png and the hash: (meta dict, {file name: bytes} of the
    mesh and the MJCF, {file stem: grid} of the occupancy and navigation grids)."""
    if mesh is None or len(mesh.faces) == 0:
        raise SceneError(f"{name}: the floorplan mesh has no faces: give a mesh with walls")
    z_lo, z_hi = float(mesh.bounds[0, 2]), float(mesh.bounds[1, 2])
    if z_hi - z_lo < _MIN_MESH_HEIGHT:
        raise SceneError(
            f"{name}: the floorplan mesh is flat (height {z_hi - z_lo:.3g} m): give a 3D mesh with walls, "
            "or pass --up-axis y if it is Y-up"
        )
    footprint = slice_footprint(mesh)
    if not footprint.occupied.any():
        raise SceneError(
            f"{name}: no walls at the slice heights {list(SLICE_HEIGHTS)} m (mesh z from {z_lo:.3g} to "
            f"{z_hi:.3g} m): check the floor is at z = 0, the units (--scale) and the up axis (--up-axis)"
        )
    if not footprint.tall.any():
        raise SceneError(
            f"{name}: nothing stands at every slice height {list(SLICE_HEIGHTS)} m, so the mesh has no "
            f"walls (mesh z from {z_lo:.3g} to {z_hi:.3g} m): give a floor plan with walls at least "
            f"{max(SLICE_HEIGHTS)} m tall"
        )
    outline = classify(footprint.occupied, footprint.resolution, max_door_width)
    if not outline.inside.any():
        raise SceneError(
            f"{name}: the walls enclose no interior (openings wider than {max_door_width:g} m count as "
            "outdoors): close the outer walls, leaving doors at most that wide (or pass a larger "
            "--max-door-width)"
        )
    warns = []
    if outline.lost_share > MAX_LOST_FLOOR_SHARE:
        msg = lost_floor_message(name, outline, footprint, max_door_width)
        if strict:
            raise SceneError(msg + " (strict mode)")
        warnings.warn(msg, SceneWarning, stacklevel=2)
        warns.append(msg)
    occupancy = NavGrid(outline.inside, footprint.origin, footprint.resolution, 0.0)
    nav, regions = navigable_grid(occupancy)
    free_area = nav.free_area if nav is not None else 0.0
    if nav is None or free_area < MIN_FREE_AREA:
        raise SceneError(
            f"{name}: navigable free space is {free_area:.2f} m^2 < {MIN_FREE_AREA} m^2 (after keeping "
            f"{NAV_INFLATION_RADIUS} m from walls): check --scale "
            f"(metres expected) or give a larger floorplan"
        )
    for area, (row, col) in outline.enclosed_outdoors:
        x = footprint.origin[0] + (col + 0.5) * footprint.resolution
        y = footprint.origin[1] + (row + 0.5) * footprint.resolution
        msg = (
            f"{name}: {area:.0f} m^2 of floor around ({x:.1f}, {y:.1f}) is walled on most sides but open "
            f"to the outside (an opening wider than {OUTLINE_GAP_WIDTH:g} m, or a courtyard reached only "
            "from outside), so it is left outdoors: narrow or close the opening in the mesh to make it "
            "part of the house"
        )
        warnings.warn(msg, SceneWarning, stacklevel=2)
        warns.append(msg)
    if regions > 1:
        msg = (
            f"{name}: {regions} disconnected free regions: kept the largest ({free_area:.1f} m^2); "
            "open doorways (>= 0.9 m) to join them"
        )
        if strict:
            raise SceneError(msg + " (strict mode)")
        warnings.warn(msg, SceneWarning, stacklevel=2)
        warns.append(msg)

    boxes = structure_boxes(mesh, footprint) + door_boxes(outline.plugs, footprint)
    spawn = spawn_points(occupancy, nav)
    detected = layout is None  # an import: rooms and doors come from the geometry
    layout = copy.deepcopy(layout) if layout else detected_layout(outline, nav)
    rooms = layout.get("rooms", [])
    if not detected:
        for room, frac in zip(rooms, room_navigable_fractions(nav, rooms), strict=True):
            room["navigable_fraction"] = _r(frac)
    bounds = mesh.bounds
    meta = {
        "name": name,
        "split": split,
        "seed": None if seed is None else int(seed),
        "generator_version": GENERATOR_VERSION,
        "content_hash": "",
        "source": source or {"kind": "generated"},
        "bounds": [[_r(v) for v in bounds[0]], [_r(v) for v in bounds[1]]],
        # The building's footprint (walls + interior), not the grid: a yard or a courtyard reached
        # only from outside is not counted.
        "area": _r(float(outline.building.sum()) * footprint.resolution**2),
        "free_area": _r(free_area),
        "occupancy_free_area": _r(occupancy.free_area),
        "free_regions": regions,
        "grid": {
            "origin": [_r(v) for v in footprint.origin],
            "resolution": footprint.resolution,
            "shape": list(occupancy.shape),
            "inflation_radius": NAV_INFLATION_RADIUS,
        },
        "slice_heights": list(SLICE_HEIGHTS),
        "wall_height": WALL_HEIGHT,
        "rooms": rooms,
        "doors": layout.get("doors", []),
        "furniture": layout.get("furniture", []),
        "boxes": boxes,
        "counts": {
            "walls": sum(b["kind"] == "wall" for b in boxes),
            "furniture": sum(b["kind"] == "furniture" for b in boxes),
        },
        "spawn": spawn,
        "warnings": warns,
    }
    if detected:
        meta["outline"] = {
            "outer_doors_closed": outline.openings_closed,
            "regions_reached_only_from_outside": outline.outside_regions,
            "rooms_and_doors": "detected from the geometry (scenes/outline.py)",
        }
    house = house_xml_tree(name, boxes, bounds, spawn, "floorplan.obj")
    scene = scene_xml_tree(house, spawn)
    files = {
        "floorplan.obj": obj_bytes(mesh),
        "house.xml": agents.to_xml_string(house).encode(),
        "scene.xml": agents.to_xml_string(scene).encode(),
    }
    return meta, files, {"occupancy": occupancy, "navgrid": nav}


def lost_floor_message(name: str, outline: Outline, footprint: Footprint, max_door_width: float) -> str:
    """The one-line report of floor inside the building's outline left outdoors (`Outline.lost_*`):
    how much, through which opening (centre, width), and the --max-door-width that would close it."""
    res, (ox, oy) = footprint.resolution, footprint.origin
    what = (
        f"{name}: {outline.lost_area:.0f} m^2 of floor inside the building's outline "
        f"({outline.lost_share:.0%}) is left outdoors"
    )
    if not outline.lost_openings:
        return (
            f"{what}, behind an opening wider than --max-door-width {max_door_width:g} m: pass a larger "
            "--max-door-width, or close the opening in the mesh"
        )
    where = " and ".join(
        f"the {width:.1f} m opening at ({ox + (c + 0.5) * res:.1f}, {oy + (r + 0.5) * res:.1f})"
        for width, (r, c) in outline.lost_openings
    )
    need = math.floor(max(w for w, _ in outline.lost_openings) * 10 + 1e-6) / 10 + 0.1  # one step wider
    return (
        f"{what} behind {where}, wider than --max-door-width {max_door_width:g} m: pass "
        f"--max-door-width {need:.1f} to close it as a door, or narrow it in the mesh"
    )


def obj_bytes(mesh: trimesh.Trimesh) -> bytes:
    """The mesh as Wavefront OBJ (positions and faces only: small, and what MuJoCo needs)."""
    text = mesh.export(file_type="obj", include_normals=False, include_color=False, include_texture=False)
    return text.encode() if isinstance(text, str) else text


def content_hash(folder: Path, meta: dict) -> str:
    """sha256 over the house files (fixed order) and meta.json without its hash field. An imported
    house's "source" (file name, its sha256, scale, up axis) is provenance, not content, and is left
    out: the same plan as OBJ or GLB, in metres or millimetres, is the same house."""
    files = {fname: (Path(folder) / fname).read_bytes() for fname in HOUSE_FILES}
    return _digest(files, json_bytes(_hash_body(meta)))


def _hash_body(meta: dict) -> dict:
    """meta.json as the content hash covers it (`content_hash`)."""
    body = dict(meta)
    body["content_hash"] = ""
    if (meta.get("source") or {}).get("kind") == "imported":
        body.pop("source")
    return body


def _digest(files: dict[str, bytes], body: bytes) -> str:
    digest = hashlib.sha256()
    for fname in HOUSE_FILES:
        digest.update(fname.encode())
        digest.update(files[fname])
    digest.update(body)
    return digest.hexdigest()


#: meta.json's top-level hash line before hashing (json_bytes indents top-level keys by 2 spaces, and
#: only those: nested keys sit deeper).
_EMPTY_HASH_LINE = b'\n  "content_hash": "",\n'


def _hashed_meta_bytes(files: dict[str, bytes], meta: dict) -> bytes:
    """Set meta["content_hash"] from the house files' bytes in memory (`content_hash` reads the same
    files back) and return meta.json's bytes. The JSON is encoded once: for a generated house the
    hashed body is meta.json itself with an empty hash, so only that line changes (indented JSON goes
    through the pure-Python encoder, the costliest step of a house after the geometry)."""
    body = json_bytes(_hash_body(meta))
    meta["content_hash"] = _digest(files, body)
    if body.count(_EMPTY_HASH_LINE) == 1 and _hash_body(meta) == {**meta, "content_hash": ""}:
        return body.replace(_EMPTY_HASH_LINE, f'\n  "content_hash": "{meta["content_hash"]}",\n'.encode())
    return json_bytes(meta)  # an import: its hashed body leaves out "source"


def json_bytes(obj: dict) -> bytes:
    return (json.dumps(obj, indent=2) + "\n").encode()


def _check_compiles(xml_path: Path) -> None:
    """Compile scene.xml once as a check, past MuJoCo's asset cache: a build compiles each of its
    houses once, and caching every house's mesh grew each worker by ~150 KB a house (up to the cache's
    500 MB default), so a 10,000-house build's memory was not flat."""
    import mujoco

    cache = mujoco.mj_getCache()
    capacity = mujoco.mj_getCacheCapacity(cache)
    mujoco.mj_setCacheCapacity(cache, 0)  # off (this empties it: the process only re-reads files)
    try:
        mujoco.MjModel.from_xml_path(str(xml_path))
    except ValueError as exc:  # MuJoCo compile errors
        raise SceneError(
            f"{xml_path.parent.name}: scene.xml does not compile ({exc}): report this floorplan"
        ) from exc
    finally:
        mujoco.mj_setCacheCapacity(cache, capacity)


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished folder into place; an old folder of that name is removed only afterwards."""
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old{os.getpid()}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _r(x: float) -> float:
    return round(float(x), 4)
