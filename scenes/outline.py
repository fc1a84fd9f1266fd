"""Inside vs outside of a rasterised floor plan, from the building's outline (docs/DESIGN.md).

A real plan has an open front door, closed storerooms, hollow columns and courtyards, so "free space
touching the grid border is outdoors" is wrong both ways (a front door joins the interior to the
border; an enclosed pocket then looks like the only interior). Here:

1. Free space not connected to the border (through free cells) is inside: sealed rooms, cavities, and
   the whole interior of a house without an outer opening (every generated house: this path leaves
   them exactly as before).
2. For the free space connected to the border, the outer walls' openings are closed: a free cell is
   *bridged* when it lies in a gap through a wall at most the door width wide (MAX_OUTER_DOOR_WIDTH,
   `--max-door-width`: front, patio, sliding and garage doors; `wall_gaps`: the chord meets both
   jambs head on and the jambs end, so a yard between the house and a garden wall is no gap), or
   when some straight chord through it joins two occupied cells at most MAX_DOORWAY_WIDTH apart (any
   wall thickness, any of CHORD_DIRECTIONS angles). The unbridged free space reached from the border
   is the outside; unbridged free space it does not reach is an interior core.
3. A bridged patch touching both the outside and an interior core is an outer opening (a door): its
   outer OUTER_DOOR_PLUG_DEPTH becomes a *plug*, a closed door the builder turns into a collision
   box, so nothing can drive out. Bridged patches touching only the outside are outside (corner
   fillets, narrow alleys); the rest is inside.
4. Of the interior regions behind outer openings the largest is the house; any other one is reached
   only from outside (a courtyard through a street gate, a garage): it is outside and its opening
   stays open. A courtyard reached through an interior door is simply part of the house.
5. The same split with wall gaps up to OUTLINE_GAP_WIDTH bridged is the building's outline: floor it
   keeps that step 4 does not was lost through an opening wider than the door width, and is
   reported with that opening (the builder warns, or fails with --strict).

`detect_rooms` applies the same bridging inside the house to detect rooms and doorways on imports.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage

import commnav.jit  # noqa: F401  (prints the one-time compile notice; commnav/jit.py)
from commnav.scenes.config import (
    CHORD_DIRECTIONS,
    DOORWAY_DEPTH,
    ENCLOSED_FRACTION,
    ENCLOSURE_RANGE,
    ENCLOSURE_RAYS,
    ENCLOSURE_STEP,
    HEAD_ON_ANGLE,
    MAX_DOORWAY_WIDTH,
    MAX_OUTER_DOOR_WIDTH,
    MIN_FREE_AREA,
    MIN_ROOM_AREA,
    MIN_ROOM_WIDTH,
    OUTER_DOOR_PLUG_DEPTH,
    OUTER_WALL_DEPTH,
    OUTLINE_GAP_WIDTH,
)

#: Free cells added around the grid so the outside always exists and surrounds the plan.
_PAD = 2
_CROSS = ndimage.generate_binary_structure(2, 1)
_SQUARE = np.ones((3, 3), dtype=bool)


@dataclass
class Outline:
    """Result of `classify`: boolean (H, W) masks on the plan's grid."""

    inside: np.ndarray  # free and inside the house (sealed pockets included)
    plugs: np.ndarray  # closed outer openings: to be made solid
    building: np.ndarray  # the building's footprint: inside, plugs and the walls around them
    openings_closed: int  # outer openings plugged
    outside_regions: int  # interior-looking regions dropped as reached only from outside
    #: Outdoor floor walled on most sides (a room behind an opening wider than OUTLINE_GAP_WIDTH, or
    #: a courtyard reached only from outside): (area m^2, (row, col) centre) per patch, for a warning.
    enclosed_outdoors: list = field(default_factory=list)
    #: Floor inside the building's outline (gaps up to OUTLINE_GAP_WIDTH bridged) left outdoors because
    #: an opening is wider than the door width: its area (m^2), its share of the outline's floor, and
    #: the openings that let it out, (width m, (row, col) centre) each.
    lost_area: float = 0.0
    lost_share: float = 0.0
    lost_openings: list = field(default_factory=list)


@dataclass
class _Split:
    """One inside / outside split of the border-reached free space (`_split`), on the padded grid."""

    keep: np.ndarray  # the house's part of the border-reached free space
    plugs: np.ndarray  # its closed outer openings
    openings: np.ndarray  # every outer opening patch (closed or not), labelled 1..
    openings_closed: int
    dropped: int


def classify(
    occupied: np.ndarray, resolution: float, max_door_width: float = MAX_OUTER_DOOR_WIDTH
) -> Outline:
    """Split the free cells of `occupied` into inside / outside and find the outer openings to plug
    (gaps through the outer walls up to `max_door_width` m, narrow passages up to MAX_DOORWAY_WIDTH)."""
    occ = np.pad(np.asarray(occupied, dtype=bool), _PAD, constant_values=False)
    free = ~occ
    labels, _ = ndimage.label(free, structure=_CROSS)
    border_labels = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    reach = np.isin(labels, border_labels[border_labels > 0])  # free, connected to the border
    pad_ring = np.pad(np.zeros(occupied.shape, dtype=bool), _PAD, constant_values=True)
    if not (reach & ~pad_ring).any():
        # Nothing opens to the outside (every generated house): all free space is inside.
        inside = free[_PAD:-_PAD, _PAD:-_PAD].copy()
        return Outline(inside, np.zeros_like(inside), np.ones_like(inside), 0, 0)

    # One chord march for both splits: runs up to the widest gap are exact, so narrower thresholds
    # read the same array.
    outline_width = max(OUTLINE_GAP_WIDTH, max_door_width)
    chords = chord_runs(occ, outline_width / resolution, head_on=True, smooth_normals=True)
    runs = chords[0]
    narrow = ((runs >= 1) & (runs <= min(MAX_DOORWAY_WIDTH, max_door_width) / resolution + _EPS)).any(axis=0)
    bridged = reach & (narrow | wall_gaps(reach, occ, chords, max_door_width / resolution, resolution))
    house = _split(occ, reach, bridged, resolution)
    inside = (free & ~reach) | house.keep

    # The building's outline: the same split with every wall gap up to outline_width bridged. Floor it
    # keeps that the house does not is lost through an opening wider than the doors.
    wide_gaps = wall_gaps(reach, occ, chords, outline_width / resolution, resolution)
    wide = reach & (narrow | wide_gaps)
    outline = _split(occ, reach, wide, resolution)
    lost = outline.keep & ~house.keep & ~house.plugs
    floor = float(((free & ~reach) | outline.keep).sum())
    lost_openings = []
    if lost.any():
        near_lost = ndimage.binary_dilation(lost, structure=_SQUARE, iterations=2)
        shortest = np.where(runs > 0, runs, np.iinfo(runs.dtype).max).min(axis=0)
        for k in range(1, int(outline.openings.max()) + 1):
            cells = outline.openings == k
            if (cells & near_lost).any() and (cells & ~bridged).any():  # open in the house's split
                span = cells & wide_gaps if (cells & wide_gaps).any() else cells  # the gap itself
                rows, cols = np.nonzero(span)
                width = float(np.median(shortest[span])) * resolution
                # Midway between the jambs (the gap's cells may thin out towards one of them).
                centre = (0.5 * (rows.min() + rows.max()) - _PAD, 0.5 * (cols.min() + cols.max()) - _PAD)
                lost_openings.append((width, centre))

    # The building: the inside, its plugs and the structure touching them (not a free-standing garden
    # wall), with everything they enclose.
    solid, n_solid = ndimage.label(occ, structure=_SQUARE)
    touches_house = _touching(solid, n_solid, inside | house.plugs, structure=_SQUARE)
    walls = np.isin(solid, np.flatnonzero(touches_house) + 1)
    building = ndimage.binary_fill_holes(inside | house.plugs | walls)
    crop = (slice(_PAD, -_PAD), slice(_PAD, -_PAD))
    enclosed = enclosed_patches(occ, free & ~inside & ~house.plugs & ~lost, resolution)
    enclosed = [(area, (r - _PAD, c - _PAD)) for area, (r, c) in enclosed]
    return Outline(
        inside[crop],
        house.plugs[crop],
        building[crop],
        house.openings_closed,
        house.dropped,
        enclosed,
        lost_area=float(lost.sum()) * resolution**2,
        lost_share=float(lost.sum()) / max(floor, 1.0),
        lost_openings=lost_openings,
    )


def _split(occ: np.ndarray, reach: np.ndarray, bridged: np.ndarray, resolution: float) -> _Split:
    """Steps 2-4 of the module docstring for one bridging of the border-reached free space `reach`."""
    open_free = reach & ~bridged
    lab, _ = ndimage.label(open_free, structure=_CROSS)
    outside_ids = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    outside = np.isin(lab, outside_ids[outside_ids > 0])
    core = open_free & ~outside

    # Bridged patches: outside-only ones join the outside; ones between the outside and a core are
    # outer openings, plugged to OUTER_DOOR_PLUG_DEPTH from the outside.
    patches, n_patches = ndimage.label(bridged, structure=_CROSS)
    touches_out = _touching(patches, n_patches, outside)
    touches_core = _touching(patches, n_patches, core)
    outside |= np.isin(patches, np.flatnonzero(touches_out & ~touches_core) + 1)
    opening = np.isin(patches, np.flatnonzero(touches_out & touches_core) + 1)
    depth = max(1, int(round(OUTER_DOOR_PLUG_DEPTH / resolution)))
    plug = opening & ndimage.binary_dilation(outside, structure=_SQUARE)
    if depth > 1:
        plug = ndimage.binary_dilation(plug, structure=_CROSS, iterations=depth - 1, mask=opening)

    # Interior regions behind the openings: the largest is the house, others are reached only from
    # the outside (courtyards through a gate, garages) and stay outside with their openings open.
    candidate = reach & ~outside & ~plug
    regions, n_regions = ndimage.label(candidate, structure=_CROSS)
    keep = np.zeros_like(candidate)
    kept_plugs = np.zeros_like(plug)
    dropped = 0
    openings = 0
    if n_regions:
        sizes = np.bincount(regions.ravel(), minlength=n_regions + 1)[1:]
        best = 1 + int(np.argmax(sizes))
        keep = regions == best
        dropped = n_regions - 1
        plug_parts, n_plug_parts = ndimage.label(plug, structure=_SQUARE)
        touches_keep = _touching(plug_parts, n_plug_parts, keep, structure=_SQUARE)
        kept_plugs = np.isin(plug_parts, np.flatnonzero(touches_keep) + 1)
        openings = int(touches_keep.sum())
    opening_labels, _ = ndimage.label(opening, structure=_SQUARE)
    return _Split(keep, kept_plugs, opening_labels, openings, dropped)


def wall_gaps(
    free: np.ndarray, occupied: np.ndarray, chords: tuple, max_cells: float, resolution: float
) -> np.ndarray:
    """Free cells of `free` spanning a gap through a wall of `occupied` at most `max_cells` wide
    (`chords`: `chord_runs(occupied, ..., head_on=True, smooth_normals=True)`): along a narrowest
    direction of the cell the chord meets both ends head on, the run across it is longer, and each end
    is a jamb that ends (`jamb_ends`): a gap through a wall, not a passage between two walls such as a
    yard between the house and a garden wall, nor a chord from a wall's end to a building's corner."""
    runs, square, ahead, behind = chords
    dirs = chord_directions()
    n_dirs = len(dirs)
    run_all = runs.astype(np.int32)
    # A narrowest direction: marching on the grid ties neighbouring angles (a wall's axis and 11.25
    # degrees off it), so every direction at the minimum is tried.
    shortest = np.where(run_all > 0, run_all, np.iinfo(np.int32).max).min(axis=0)
    gap = np.zeros(free.shape, dtype=bool)
    for d in range(n_dirs):
        run = run_all[d]
        ok = free & (run == shortest) & (run >= 1) & (run <= max_cells + _EPS) & square[d]
        ok &= run_all[(d + n_dirs // 2) % n_dirs] > run + _JAMB_MARGIN_CELLS
        if ok.any():
            ok &= jamb_ends(occupied, ahead[d], dirs[d], resolution, ok, OUTER_WALL_DEPTH)
            ok &= jamb_ends(occupied, behind[d], -dirs[d], resolution, ok, OUTER_WALL_DEPTH)
        gap |= ok
    return gap


def jamb_ends(
    occupied: np.ndarray,
    distance: np.ndarray,
    direction,
    resolution: float,
    where: np.ndarray,
    depth: float = DOORWAY_DEPTH,
) -> np.ndarray:
    """Per cell of `where`: the obstacle its chord meets `distance` cells along `direction` (d_row,
    d_col) is a jamb that ends, i.e. depth / 2 + one cell to either side of the hit, across the chord,
    is free (or off the grid): a wall's end up to about `depth` thick, not the face of a wall running
    across the chord. Robust to walls a few degrees off the chord's angle."""
    h, w = occupied.shape
    offset = int(round(0.5 * depth / resolution)) + 1
    dr, dc = float(direction[0]), float(direction[1])
    rows, cols = np.nonzero(where)
    dist = distance[rows, cols].astype(np.float64)
    hit_r, hit_c = rows + dist * dr, cols + dist * dc
    out = np.ones(len(rows), dtype=bool)
    for sign in (1, -1):
        r = np.floor(hit_r + sign * offset * dc + 0.5).astype(np.int64)
        c = np.floor(hit_c - sign * offset * dr + 0.5).astype(np.int64)
        inside_grid = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        blocked = np.zeros(len(rows), dtype=bool)
        blocked[inside_grid] = occupied[r[inside_grid], c[inside_grid]]
        out &= ~blocked
    mask = np.zeros(where.shape, dtype=bool)
    mask[rows[out], cols[out]] = True
    return mask


#: The run across a gap is longer than the gap by more than this (cells): raster noise is a cell or two.
_JAMB_MARGIN_CELLS = 2


def enclosed_patches(occupied: np.ndarray, outdoor: np.ndarray, resolution: float) -> list:
    """Patches of `outdoor` (at least MIN_FREE_AREA) where rays in ENCLOSURE_RAYS directions mostly
    (ENCLOSED_FRACTION) hit structure within ENCLOSURE_RANGE: floor walled on most sides, unlike a yard
    or the notch of an L-shaped house. Sampled on a lattice of ENCLOSURE_STEP. Returns (area, (row, col))."""
    step = max(1, int(round(ENCLOSURE_STEP / resolution)))
    rows, cols = np.nonzero(outdoor[::step, ::step])
    if len(rows) == 0:
        return []
    angles = np.arange(ENCLOSURE_RAYS) * (2 * np.pi / ENCLOSURE_RAYS)
    dirs = np.stack([np.sin(angles), np.cos(angles)], axis=1)
    hit = _ray_hits(
        np.ascontiguousarray(occupied, dtype=np.bool_),
        (rows * step).astype(np.int64),
        (cols * step).astype(np.int64),
        dirs,
        int(round(ENCLOSURE_RANGE / resolution)),
    )
    lattice = np.zeros(outdoor[::step, ::step].shape, dtype=bool)
    lattice[rows, cols] = hit >= ENCLOSED_FRACTION
    labels, n = ndimage.label(lattice, structure=_SQUARE)
    out = []
    for k in range(1, n + 1):
        cells = np.argwhere(labels == k)
        area = len(cells) * (step * resolution) ** 2
        if area >= MIN_FREE_AREA:
            r, c = cells.mean(axis=0) * step
            out.append((float(area), (float(r), float(c))))
    return out


@numba.njit(cache=True)
def _ray_hits(occ, rows, cols, dirs, max_steps):
    # Fraction of rays from each sample that meet an occupied cell before max_steps or the grid edge.
    h, w = occ.shape
    out = np.zeros(len(rows))
    for s in range(len(rows)):
        hits = 0
        for d in range(dirs.shape[0]):
            for k in range(1, max_steps + 1):
                r = int(np.floor(rows[s] + k * dirs[d, 0] + 0.5))
                c = int(np.floor(cols[s] + k * dirs[d, 1] + 0.5))
                if r < 0 or r >= h or c < 0 or c >= w:
                    break
                if occ[r, c]:
                    hits += 1
                    break
        out[s] = hits / dirs.shape[0]
    return out


def _touching(labels: np.ndarray, n: int, mask: np.ndarray, structure=_CROSS) -> np.ndarray:
    """(n,) bool: label k + 1 has a cell next to `mask`."""
    near = ndimage.binary_dilation(mask, structure=structure) & (labels > 0)
    out = np.zeros(n + 1, dtype=bool)
    out[np.unique(labels[near])] = True
    return out[1:]


def chord_runs(
    occupied: np.ndarray, max_width_cells: float, head_on: bool = False, smooth_normals: bool = False
):
    """(CHORD_DIRECTIONS, H, W) uint16: per direction, the length in cells of the free run through each
    free cell between the occupied cells either side, or floor(max_width_cells) + 1 when longer (or
    open to the grid edge); 0 on occupied cells. With `head_on`, also a (CHORD_DIRECTIONS, H, W) bool:
    the chord meets the obstacle face at both ends within HEAD_ON_ANGLE of square (a doorway's chord
    ends on the jambs' end faces; a chord slanting from a jamb to a corridor's far wall does not), and
    two (CHORD_DIRECTIONS, H, W) int32: the cells from each cell to the hit ahead (+direction) and
    behind, floor(max_width_cells) + 1 where the run is longer (0 on occupied cells).
    A face's normal is the direction to the nearest occupied cell; with `smooth_normals` the direction
    to the centroid of the occupied cells within _NORMAL_RADIUS cells also counts (steadier on the
    staircase faces of walls off the grid's axes)."""
    occ = np.ascontiguousarray(occupied, dtype=np.bool_)
    if occ.any() and (~occ).any():
        dist, (near_r, near_c) = ndimage.distance_transform_edt(~occ, return_indices=True)
        cent_r, cent_c = _centroid_targets(occ) if smooth_normals else (near_r, near_c)
    else:
        dist = np.full(occ.shape, np.inf)
        near_r = near_c = cent_r = cent_c = np.zeros((1, 1), dtype=np.int64)
    # A run of at most max cells has an end within max / 2 of every cell on it: farther cells (open
    # floor, the yard) are long without marching.
    near = np.ascontiguousarray(dist <= 0.5 * max_width_cells + 2.0)  # + 2: nearest-cell marching
    runs, square, ahead = _chord_runs(
        occ,
        near,
        chord_directions(),
        float(max_width_cells),
        np.ascontiguousarray(near_r, dtype=np.float64),
        np.ascontiguousarray(near_c, dtype=np.float64),
        np.ascontiguousarray(cent_r, dtype=np.float64),
        np.ascontiguousarray(cent_c, dtype=np.float64),
        bool(head_on and near_r.shape == occ.shape and occ.any()),
        float(np.cos(np.radians(HEAD_ON_ANGLE))),
    )
    if not head_on:
        return runs
    cap = int(np.floor(max_width_cells + 1e-9)) + 1
    run = runs.astype(np.int32)
    ahead = ahead.astype(np.int32)
    behind = np.where(run == 0, 0, np.where(run < cap, run + 1 - ahead, cap)).astype(np.int32)
    return runs, square, ahead, behind


#: Radius (cells) of the window whose occupied cells' centroid gives a face's normal (`chord_runs`).
_NORMAL_RADIUS = 3


def _centroid_targets(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the centroid (row, col) of the occupied cells within _NORMAL_RADIUS (the cell itself
    where there are none)."""
    k = np.arange(-_NORMAL_RADIUS, _NORMAL_RADIUS + 1, dtype=np.float64)
    dr, dc = np.meshgrid(k, k, indexing="ij")
    disc = (dr**2 + dc**2 <= _NORMAL_RADIUS**2).astype(np.float64)
    o = occ.astype(np.float64)
    count = ndimage.correlate(o, disc, mode="constant")
    sum_r = ndimage.correlate(o, disc * dr, mode="constant")
    sum_c = ndimage.correlate(o, disc * dc, mode="constant")
    rows, cols = np.indices(occ.shape, dtype=np.float64)
    safe = np.maximum(count, 1.0)
    return rows + sum_r / safe, cols + sum_c / safe


def chord_directions() -> np.ndarray:
    """(CHORD_DIRECTIONS, 2) unit (d_row, d_col) vectors over 180 degrees."""
    angles = np.arange(CHORD_DIRECTIONS) * (np.pi / CHORD_DIRECTIONS)
    return np.stack([np.sin(angles), np.cos(angles)], axis=1)


_EPS = 1e-9


@numba.njit(cache=True)
def _chord_runs(occ, near, dirs, max_cells, near_r, near_c, cent_r, cent_c, check_head_on, min_cos):
    # Per free cell and direction: march both ways (one cell per step, nearest cell) to the first
    # occupied cell; the run is steps + steps - 1 cells. Marches stop once the run cannot fit
    # max_cells, and a march leaving the grid finds nothing. Numba: a per-cell early-exit loop numpy
    # cannot vectorise.
    h, w = occ.shape
    limit = int(np.floor(max_cells + 1e-9))
    out = np.zeros((dirs.shape[0], h, w), dtype=np.uint16)
    ahead = np.zeros((dirs.shape[0], h, w), dtype=np.uint16)
    square = np.zeros((dirs.shape[0], h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            if occ[i, j]:
                continue
            if not near[i, j]:
                for d in range(dirs.shape[0]):
                    out[d, i, j] = limit + 1
                    ahead[d, i, j] = limit + 1
                continue
            for d in range(dirs.shape[0]):
                dr, dc = dirs[d, 0], dirs[d, 1]
                run = limit + 1
                forward = 0
                for k in range(1, limit + 1):
                    r = int(np.floor(i + k * dr + 0.5))
                    c = int(np.floor(j + k * dc + 0.5))
                    if r < 0 or r >= h or c < 0 or c >= w:
                        break
                    if occ[r, c]:
                        forward = k
                        break
                ahead[d, i, j] = forward if forward > 0 else limit + 1
                if forward > 0:
                    for k in range(1, limit + 2 - forward):
                        r = int(np.floor(i - k * dr + 0.5))
                        c = int(np.floor(j - k * dc + 0.5))
                        if r < 0 or r >= h or c < 0 or c >= w:
                            break
                        if occ[r, c]:
                            run = forward + k - 1
                            if check_head_on:
                                square[d, i, j] = (
                                    _meets_square(i, j, forward - 1, dr, dc, near_r, near_c, min_cos)
                                    or _meets_square(i, j, forward - 1, dr, dc, cent_r, cent_c, min_cos)
                                ) and (
                                    _meets_square(i, j, k - 1, -dr, -dc, near_r, near_c, min_cos)
                                    or _meets_square(i, j, k - 1, -dr, -dc, cent_r, cent_c, min_cos)
                                )
                            break
                out[d, i, j] = run
    return out, square, ahead


@numba.njit(cache=True)
def _meets_square(i, j, last, dr, dc, near_r, near_c, min_cos):
    # The last free cell before the hit: the direction to its nearest occupied cell (or to the
    # occupied cells' centroid) is the face normal there; the chord (dr, dc) must point along it.
    r = int(np.floor(i + last * dr + 0.5))
    c = int(np.floor(j + last * dc + 0.5))
    vr = near_r[r, c] - r
    vc = near_c[r, c] - c
    norm = np.sqrt(vr * vr + vc * vc)
    if norm == 0.0:
        return False
    return (vr * dr + vc * dc) / norm >= min_cos


# --- rooms and doorways (imports) ---------------------------------------------------------------------
def detect_rooms(
    inside: np.ndarray, resolution: float, building: np.ndarray | None = None
) -> tuple[np.ndarray, int, list[dict]]:
    """Rooms and doorways of a plan's interior free space (`inside`, (H, W) bool; `building`, the
    building's footprint, tells the outer walls: those within DOORWAY_DEPTH of the outside or the
    grid's edge).

    A doorway cell is free and spans a wall gap: along some chord direction its free run is at most
    MAX_DOORWAY_WIDTH, while DOORWAY_DEPTH / 2 + one cell to either side, across the chord, the run in
    that direction is longer than MAX_DOORWAY_WIDTH (the jambs end: a gap through a wall, not a
    corridor or the gap behind a sofa). A doorway between a wall's end and an outer wall (its chord
    ends on the outer wall's face) needs only its one jamb to end: beside it the run's jamb end
    reaches farther (so a door across a corridor along the outer wall counts). Rooms are the regions
    of at least MIN_ROOM_AREA, and MIN_ROOM_WIDTH wide somewhere (a person fits: no wall cavity),
    left with doorway cells closed; a doorway patch between two rooms is a door (one touching a
    single room is merged back into it).
    Returns (room label per cell, 0 = no room; number of rooms; doors as {"rooms": [a, b], "cells":
    (K, 2) array, "width": m, "direction": (d_row, d_col)}), rooms numbered 1.. in row-major order.
    """
    max_cells = MAX_DOORWAY_WIDTH / resolution
    runs, square, ahead, behind = chord_runs(~inside, max_cells, head_on=True)
    dirs = chord_directions()
    offset = int(round(0.5 * DOORWAY_DEPTH / resolution)) + 1
    h, w = inside.shape
    n_dirs = len(dirs)
    shortest = np.argmin(np.where(runs > 0, runs, np.iinfo(runs.dtype).max), axis=0)
    outside = np.ones((h + 2, w + 2), dtype=bool)  # the grid's edge counts as outside
    outside[1:-1, 1:-1] = ~building if building is not None else False
    near_outside = ndimage.distance_transform_edt(~outside)[1:-1, 1:-1] <= DOORWAY_DEPTH / resolution + 1
    outer_wall = ~inside & near_outside
    rows, cols = np.indices(inside.shape)
    gap = np.zeros_like(inside)
    for d, (dr, dc) in enumerate(dirs):
        # Only a cell's narrowest direction counts: across a corridor, not obliquely along it.
        run = runs[d].astype(np.int32)
        long_ = run > max_cells + _EPS
        ok = inside & (shortest == d) & (run <= max_cells + _EPS) & square[d]
        ok &= runs[(d + n_dirs // 2) % n_dirs] > max_cells + _EPS  # through the gap: long across it
        jambs_end = ok.copy()
        across = [
            (int(round(sign * offset * dc)), int(round(-sign * offset * dr))) for sign in (1, -1)
        ]  # across the chord
        for sr, sc in across:
            jambs_end &= _shifted(long_, sr, sc)
        # One end on an outer wall, the other a jamb that ends.
        for end, sign in ((ahead[d], 1), (behind[d], -1)):
            other = behind[d] if sign == 1 else ahead[d]
            hit_r = np.clip(np.floor(rows - sign * other * dr + 0.5).astype(np.int64), 0, h - 1)
            hit_c = np.clip(np.floor(cols - sign * other * dc + 0.5).astype(np.int64), 0, w - 1)
            at_outer = ok & outer_wall[hit_r, hit_c]
            for sr, sc in across:
                at_outer &= _shifted(end, sr, sc, fill=np.iinfo(np.int32).max) > end + _JAMB_MARGIN_CELLS
            jambs_end |= at_outer
        gap |= jambs_end
    gap_dir = shortest
    labels, n = ndimage.label(inside & ~gap, structure=_CROSS)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    # A room holds a person somewhere: a cavity inside a thick wall, however long, does not.
    clearance = ndimage.distance_transform_edt(labels > 0) * resolution
    widest = 2.0 * ndimage.maximum(clearance, labels, index=np.arange(1, n + 1)) if n else np.zeros(0)
    roomy = (sizes[1:] * resolution**2 >= MIN_ROOM_AREA) & (np.asarray(widest) >= MIN_ROOM_WIDTH - _EPS)
    big = np.flatnonzero(roomy) + 1
    rooms = np.zeros(inside.shape, dtype=np.int64)
    rooms[np.isin(labels, big)] = np.searchsorted(big, labels[np.isin(labels, big)]) + 1
    patches, n_patches = ndimage.label(gap, structure=_CROSS)
    doors = []
    ring = ndimage.binary_dilation
    for k in range(1, n_patches + 1):
        cells = patches == k
        around = rooms[ring(cells, structure=_CROSS) & ~cells]
        touched, counts = np.unique(around[around > 0], return_counts=True)
        if len(touched) == 0:
            continue
        if len(touched) == 1:
            rooms[cells] = touched[0]
            continue
        pair = sorted(int(t) for t in touched[np.argsort(-counts, kind="stable")[:2]])
        d = int(np.bincount(gap_dir[cells]).argmax())
        width = float(np.median(runs[d][cells & (gap_dir == d)])) * resolution
        doors.append(
            {"rooms": pair, "cells": np.argwhere(cells), "width": width, "direction": tuple(dirs[d])}
        )
    return rooms, len(big), doors


def _shifted(mask: np.ndarray, dr: int, dc: int, fill=0) -> np.ndarray:
    """out[i, j] = mask[i + dr, j + dc], `fill` (False) off the grid."""
    h, w = mask.shape
    out = np.full_like(mask, fill)
    r0, r1 = max(0, -dr), min(h, h - dr)
    c0, c1 = max(0, -dc), min(w, w - dc)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = mask[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
    return out
