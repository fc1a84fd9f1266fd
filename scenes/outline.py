"""Inside vs outside of a rasterised floor plan, from the building's outline (docs/DESIGN.md).

A real plan has an open front door, closed storerooms, hollow columns and courtyards, so "free space
touching the grid border is outdoors" is wrong both ways (a front door joins the interior to the
border; an enclosed pocket then looks like the only interior). Here:

1. Free space not connected to the border (through free cells) is inside: sealed rooms, cavities, and
   the whole interior of a house without an outer opening (every generated house: this path leaves
   them exactly as before).
2. For the free space connected to the border, openings up to MAX_DOORWAY_WIDTH are closed: a free
   cell is *bridged* when some straight chord through it joins two occupied cells at most that far
   apart (any wall thickness, any of CHORD_DIRECTIONS angles). The unbridged free space reached from
   the border is the outside; unbridged free space it does not reach is an interior core.
3. A bridged patch touching both the outside and an interior core is an outer opening (a front
   door): its outer OUTER_DOOR_PLUG_DEPTH becomes a *plug*, a closed door the builder turns into a
   collision box, so nothing can drive out. Bridged patches touching only the outside are outside
   (corner fillets, narrow alleys); the rest is inside.
4. Of the interior regions behind outer openings the largest is the house; any other one is reached
   only from outside (a courtyard through a street gate, a garage): it is outside and its opening
   stays open. A courtyard reached through an interior door is simply part of the house.

`find_doorways` applies the same bridging inside the house to detect rooms and doorways on imports.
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
    MIN_FREE_AREA,
    MIN_ROOM_AREA,
    OUTER_DOOR_PLUG_DEPTH,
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
    #: Outdoor floor walled on most sides (a room behind an opening wider than MAX_DOORWAY_WIDTH, or
    #: a courtyard reached only from outside): (area m^2, (row, col) centre) per patch, for a warning.
    enclosed_outdoors: list = field(default_factory=list)


def classify(occupied: np.ndarray, resolution: float) -> Outline:
    """Split the free cells of `occupied` into inside / outside and find the outer openings to plug."""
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

    bridged = reach & chord_bridged(occ, MAX_DOORWAY_WIDTH / resolution)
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
    inside = (free & ~reach) | keep
    # The building: the inside, its plugs and the structure touching them (not a free-standing garden
    # wall), with everything they enclose.
    solid, n_solid = ndimage.label(occ, structure=_SQUARE)
    touches_house = _touching(solid, n_solid, inside | kept_plugs, structure=_SQUARE)
    walls = np.isin(solid, np.flatnonzero(touches_house) + 1)
    building = ndimage.binary_fill_holes(inside | kept_plugs | walls)
    crop = (slice(_PAD, -_PAD), slice(_PAD, -_PAD))
    enclosed = enclosed_patches(occ, free & ~inside & ~kept_plugs, resolution)
    enclosed = [(area, (r - _PAD, c - _PAD)) for area, (r, c) in enclosed]
    return Outline(inside[crop], kept_plugs[crop], building[crop], openings, dropped, enclosed)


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


def chord_bridged(occupied: np.ndarray, max_width_cells: float) -> np.ndarray:
    """Free cells on a straight chord (one of CHORD_DIRECTIONS angles over 180 degrees) between two
    occupied cells whose free run is at most `max_width_cells` cells long: doorways of any wall
    thickness (and corner fillets and passages narrower than that)."""
    runs = chord_runs(occupied, max_width_cells)
    return ((runs >= 1) & (runs <= max_width_cells + _EPS)).any(axis=0)


def chord_runs(occupied: np.ndarray, max_width_cells: float, head_on: bool = False):
    """(CHORD_DIRECTIONS, H, W) uint16: per direction, the length in cells of the free run through each
    free cell between the occupied cells either side, or floor(max_width_cells) + 1 when longer (or
    open to the grid edge); 0 on occupied cells. With `head_on`, also a (CHORD_DIRECTIONS, H, W) bool:
    the chord meets the obstacle face at both ends within HEAD_ON_ANGLE of square (a doorway's chord
    ends on the jambs' end faces; a chord slanting from a jamb to a corridor's far wall does not)."""
    occ = np.ascontiguousarray(occupied, dtype=np.bool_)
    if occ.any() and (~occ).any():
        dist, (near_r, near_c) = ndimage.distance_transform_edt(~occ, return_indices=True)
    else:
        dist = np.full(occ.shape, np.inf)
        near_r = near_c = np.zeros((1, 1), dtype=np.int64)
    # A run of at most max cells has an end within max / 2 of every cell on it: farther cells (open
    # floor, the yard) are long without marching.
    near = np.ascontiguousarray(dist <= 0.5 * max_width_cells + 2.0)  # + 2: nearest-cell marching
    runs, square = _chord_runs(
        occ,
        near,
        chord_directions(),
        float(max_width_cells),
        np.ascontiguousarray(near_r, dtype=np.int64),
        np.ascontiguousarray(near_c, dtype=np.int64),
        bool(head_on and near_r.shape == occ.shape and occ.any()),
        float(np.cos(np.radians(HEAD_ON_ANGLE))),
    )
    return (runs, square) if head_on else runs


def chord_directions() -> np.ndarray:
    """(CHORD_DIRECTIONS, 2) unit (d_row, d_col) vectors over 180 degrees."""
    angles = np.arange(CHORD_DIRECTIONS) * (np.pi / CHORD_DIRECTIONS)
    return np.stack([np.sin(angles), np.cos(angles)], axis=1)


_EPS = 1e-9


@numba.njit(cache=True)
def _chord_runs(occ, near, dirs, max_cells, near_r, near_c, check_head_on, min_cos):
    # Per free cell and direction: march both ways (one cell per step, nearest cell) to the first
    # occupied cell; the run is steps + steps - 1 cells. Marches stop once the run cannot fit
    # max_cells, and a march leaving the grid finds nothing. Numba: a per-cell early-exit loop numpy
    # cannot vectorise.
    h, w = occ.shape
    limit = int(np.floor(max_cells + 1e-9))
    out = np.zeros((dirs.shape[0], h, w), dtype=np.uint16)
    square = np.zeros((dirs.shape[0], h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            if occ[i, j]:
                continue
            if not near[i, j]:
                for d in range(dirs.shape[0]):
                    out[d, i, j] = limit + 1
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
                if forward > 0:
                    for k in range(1, limit + 2 - forward):
                        r = int(np.floor(i - k * dr + 0.5))
                        c = int(np.floor(j - k * dc + 0.5))
                        if r < 0 or r >= h or c < 0 or c >= w:
                            break
                        if occ[r, c]:
                            run = forward + k - 1
                            if check_head_on:
                                square[d, i, j] = _meets_square(
                                    i, j, forward - 1, dr, dc, near_r, near_c, min_cos
                                ) and _meets_square(i, j, k - 1, -dr, -dc, near_r, near_c, min_cos)
                            break
                out[d, i, j] = run
    return out, square


@numba.njit(cache=True)
def _meets_square(i, j, last, dr, dc, near_r, near_c, min_cos):
    # The last free cell before the hit: the direction to its nearest occupied cell is the face
    # normal there; the chord (dr, dc) must point along it.
    r = int(np.floor(i + last * dr + 0.5))
    c = int(np.floor(j + last * dc + 0.5))
    vr = near_r[r, c] - r
    vc = near_c[r, c] - c
    norm = np.sqrt(vr * vr + vc * vc)
    if norm == 0.0:
        return False
    return (vr * dr + vc * dc) / norm >= min_cos


# --- rooms and doorways (imports) ---------------------------------------------------------------------
def detect_rooms(inside: np.ndarray, resolution: float) -> tuple[np.ndarray, int, list[dict]]:
    """Rooms and doorways of a plan's interior free space (`inside`, (H, W) bool).

    A doorway cell is free and spans a wall gap: along some chord direction its free run is at most
    MAX_DOORWAY_WIDTH, while DOORWAY_DEPTH / 2 + one cell to either side, across the chord, the run in
    that direction is longer (the jambs end: a gap through a wall, not a corridor or the gap behind a
    sofa). Rooms are the regions of at least MIN_ROOM_AREA left with doorway cells closed; a doorway
    patch between two rooms is a door (one touching a single room is merged back into it).
    Returns (room label per cell, 0 = no room; number of rooms; doors as {"rooms": [a, b], "cells":
    (K, 2) array, "width": m, "direction": (d_row, d_col)}), rooms numbered 1.. in row-major order.
    """
    max_cells = MAX_DOORWAY_WIDTH / resolution
    runs, square = chord_runs(~inside, max_cells, head_on=True)
    dirs = chord_directions()
    offset = int(round(0.5 * DOORWAY_DEPTH / resolution)) + 1
    h, w = inside.shape
    n_dirs = len(dirs)
    shortest = np.argmin(np.where(runs > 0, runs, np.iinfo(runs.dtype).max), axis=0)
    gap = np.zeros_like(inside)
    for d, (dr, dc) in enumerate(dirs):
        # Only a cell's narrowest direction counts: across a corridor, not obliquely along it.
        long_ = runs[d] > max_cells + _EPS
        ok = inside & (shortest == d) & (runs[d] <= max_cells + _EPS) & square[d]
        ok &= runs[(d + n_dirs // 2) % n_dirs] > max_cells + _EPS  # through the gap: long across it
        for sign in (1, -1):
            sr, sc = int(round(sign * offset * dc)), int(round(-sign * offset * dr))  # across the chord
            ok &= _shifted(long_, sr, sc)
        gap |= ok
    gap_dir = shortest
    labels, n = ndimage.label(inside & ~gap, structure=_CROSS)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    big = np.flatnonzero(sizes[1:] * resolution**2 >= MIN_ROOM_AREA) + 1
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


def _shifted(mask: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[i, j] = mask[i + dr, j + dc], False off the grid."""
    h, w = mask.shape
    out = np.zeros_like(mask)
    r0, r1 = max(0, -dr), min(h, h - dr)
    c0, c1 = max(0, -dc), min(w, w - dc)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = mask[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
    return out
