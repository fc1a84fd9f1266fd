"""Seeded procedural floorplans (docs/TASK.md §2.1): rooms around a corridor or an open hall.

Layout (all in metres, Z up, the outer wall's outside face at x = 0 and y = 0):

1. A footprint of HOUSE_X_RANGE x HOUSE_Y_RANGE; along its long axis runs a circulation strip (a
   corridor, or a wider open hall), optionally stopped by an end room spanning the short side.
2. The one or two bands beside the strip are split into rooms by recursive binary space partition
   (BSP), every room at least ROOM_MIN_SIDE on a side.
3. Doors: every room touching the strip opens onto it; the other rooms get doors to neighbours until
   the room graph is connected, plus a few extra doors for loops. The hall (or the end room) opens
   onto its neighbour through a wide opening (an open-plan area). Doorways are DOOR_WIDTH clear and
   keep DOOR_JAMB_MARGIN from wall junctions.
4. Furniture blocks stand against walls (tables free), outside a DOOR_CLEARANCE zone around every
   doorway; a piece is dropped when it would leave a room unreachable for a human.

Wall centre lines sit where the wall faces fall on grid-cell boundaries, so the builder's raster of
the mesh reproduces the walls and doorways exactly. `generate_floorplan(seed)` is a pure function of
the seed (and GENERATOR_VERSION): same seed -> identical mesh bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import manifold3d
import numpy as np
import shapely
import trimesh
from shapely.geometry import box as shapely_box

from commnav.scenes.builder import grid_frame, navigable_grid, room_navigable_fractions
from commnav.scenes.config import (
    CORRIDOR_WIDTH_RANGE,
    DOOR_CLEARANCE,
    DOOR_JAMB_MARGIN,
    DOOR_WIDTH,
    FURNITURE_COUNT_RANGE,
    FURNITURE_KINDS,
    GENERATOR_VERSION,
    GRID_RESOLUTION,
    HOUSE_X_RANGE,
    HOUSE_Y_RANGE,
    MIN_ROOM_NAVIGABLE_FRACTION,
    OPEN_AREA_PROB,
    OPEN_AREA_WIDTH_RANGE,
    ROOM_COUNT_RANGE,
    ROOM_MIN_SIDE,
    SLICE_HEIGHTS,
    WALL_HEIGHT,
    WALL_THICKNESS,
)
from commnav.scenes.navgrid import NavGrid

_EPS = 1e-6
#: Layout attempts per seed before giving up (a failed attempt redraws from the same rng stream).
_MAX_LAYOUT_ATTEMPTS = 50
#: Furniture placements tried per requested piece.
_FURNITURE_TRIES = 12
#: Probability of an extra door (a loop in the room graph) on each remaining adjacency.
_EXTRA_DOOR_PROB = 0.15
#: Probability that the house has an end room across the short side.
_END_ROOM_PROB = 0.5
#: Passage (m) a wall-standing piece leaves in front of it, across its room.
_FURNITURE_PASSAGE = 1.0
#: Gap (m) kept between furniture pieces.
_FURNITURE_GAP = 0.1

assert all(h < max(SLICE_HEIGHTS) for _, _, h in FURNITURE_KINDS.values()), "furniture must stay below walls"


# --- small geometry value types -------------------------------------------------------------------
@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle [x0, x1] x [y0, y1]."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0

    @property
    def center(self) -> tuple[float, float]:
        return (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))

    @property
    def area(self) -> float:
        return self.width * self.height

    def shrink(self, d: float) -> Rect:
        return Rect(self.x0 + d, self.y0 + d, self.x1 - d, self.y1 - d)

    def expand(self, dx: float, dy: float | None = None) -> Rect:
        dy = dx if dy is None else dy
        return Rect(self.x0 - dx, self.y0 - dy, self.x1 + dx, self.y1 + dy)

    def intersects(self, other: Rect) -> bool:
        return (
            self.x0 < other.x1 - _EPS
            and other.x0 < self.x1 - _EPS
            and self.y0 < other.y1 - _EPS
            and other.y0 < self.y1 - _EPS
        )

    def transposed(self) -> Rect:
        return Rect(self.y0, self.x0, self.y1, self.x1)

    def as_list(self) -> list[float]:
        return [_r(self.x0), _r(self.y0), _r(self.x1), _r(self.y1)]


@dataclass(frozen=True)
class Room:
    name: str
    kind: str  # "room" | "corridor" | "hall"
    rect: Rect  # between wall centre lines


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]  # indices into Floorplan.rooms
    center: tuple[float, float]
    width: float  # clear width
    wall_axis: str  # "x": the wall runs along x (a gap in a horizontal wall), "y": along y
    kind: str  # "door" | "opening"

    def gap_rect(self) -> Rect:
        """The doorway's clear opening through the wall."""
        cx, cy = self.center
        h, t = 0.5 * self.width, 0.5 * WALL_THICKNESS
        if self.wall_axis == "x":
            return Rect(cx - h, cy - t, cx + h, cy + t)
        return Rect(cx - t, cy - h, cx + t, cy + h)

    def clearance_rect(self) -> Rect:
        """The zone furniture keeps out of: the gap plus DOOR_CLEARANCE on both sides of the wall."""
        g = self.gap_rect()
        return g.expand(0.2, DOOR_CLEARANCE) if self.wall_axis == "x" else g.expand(DOOR_CLEARANCE, 0.2)

    def transposed(self) -> Door:
        axis = "y" if self.wall_axis == "x" else "x"
        return Door(self.rooms, (self.center[1], self.center[0]), self.width, axis, self.kind)


@dataclass(frozen=True)
class Furniture:
    kind: str
    rect: Rect
    height: float
    room: int


@dataclass
class Floorplan:
    """A generated house: its rooms, doors, wall pieces and furniture, and the mesh built from them."""

    seed: int
    size: tuple[float, float]  # outside extent of the outer walls (x, y)
    rooms: list[Room]
    doors: list[Door]
    walls: list[Rect]  # wall pieces (full height), door gaps already cut out
    furniture: list[Furniture] = field(default_factory=list)

    def mesh(self) -> trimesh.Trimesh:
        """The floorplan mesh: the walls' union extruded to WALL_HEIGHT plus the furniture blocks, one closed
        surface (a manifold3d union), so every slice of it is a set of closed curves."""
        union = shapely.union_all([shapely_box(r.x0, r.y0, r.x1, r.y1) for r in self.walls])
        loops = []
        for poly in getattr(union, "geoms", [union]):
            loops.append(np.asarray(poly.exterior.coords)[:-1])
            loops.extend(np.asarray(ring.coords)[:-1] for ring in poly.interiors)
        solid = manifold3d.Manifold.extrude(
            manifold3d.CrossSection(loops, manifold3d.FillRule.EvenOdd), WALL_HEIGHT
        )
        for piece in self.furniture:
            r = piece.rect
            block = manifold3d.Manifold.cube([r.width, r.height, piece.height]).translate([r.x0, r.y0, 0.0])
            solid = solid + block
        out = solid.to_mesh64()
        return trimesh.Trimesh(
            np.asarray(out.vert_properties[:, :3], dtype=np.float64), np.asarray(out.tri_verts)
        )

    def to_meta(self) -> dict:
        """The structured description that goes into meta.json."""
        return {
            "generator": "bsp-corridor",
            "generator_version": GENERATOR_VERSION,
            "seed": int(self.seed),
            "size": [_r(self.size[0]), _r(self.size[1])],
            "rooms": [
                {
                    "name": r.name,
                    "kind": r.kind,
                    "rect": r.rect.as_list(),
                    "center": [_r(c) for c in r.rect.center],
                }
                for r in self.rooms
            ],
            "doors": [
                {
                    "rooms": [int(d.rooms[0]), int(d.rooms[1])],
                    "center": [_r(d.center[0]), _r(d.center[1])],
                    "width": _r(d.width),
                    "wall_axis": d.wall_axis,
                    "kind": d.kind,
                }
                for d in self.doors
            ],
            "furniture": [
                {"kind": f.kind, "rect": f.rect.as_list(), "height": _r(f.height), "room": int(f.room)}
                for f in self.furniture
            ],
        }

    def footprint_grid(self) -> NavGrid:
        """Rasterised free space (inside the walls, outside furniture) on the builder's grid."""
        origin, shape = grid_frame(np.array([[0.0, 0.0, 0.0], [self.size[0], self.size[1], WALL_HEIGHT]]))
        occupied = np.zeros(shape, dtype=bool)
        for r in self.walls + [f.rect for f in self.furniture]:
            _fill_rect(occupied, r)
        return NavGrid(~occupied, origin, GRID_RESOLUTION, 0.0)


# --- public entry point ----------------------------------------------------------------------------
def generate_floorplan(seed: int) -> Floorplan:
    """A procedural house for `seed` (deterministic). Raises RuntimeError if no layout is found."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer (got {seed!r}): pass e.g. seed=0")
    rng = np.random.default_rng([int(seed), _version_salt()])
    for _ in range(_MAX_LAYOUT_ATTEMPTS):
        plan = _try_layout(rng, int(seed))
        if plan is not None:
            _place_furniture(plan, rng)
            return plan
    raise RuntimeError(
        f"no valid layout for seed {seed} after {_MAX_LAYOUT_ATTEMPTS} attempts: try another seed"
    )


# --- layout ----------------------------------------------------------------------------------------
def _try_layout(rng: np.random.Generator, seed: int) -> Floorplan | None:
    size_x = _snap_length(rng.uniform(*HOUSE_X_RANGE))
    size_y = _snap_length(rng.uniform(*HOUSE_Y_RANGE))
    transpose = size_y > size_x  # lay out along the long axis (x), then swap back
    long_len, short_len = (size_y, size_x) if transpose else (size_x, size_y)

    t2 = 0.5 * WALL_THICKNESS
    x_lo, x_hi, y_lo, y_hi = t2, long_len - t2, t2, short_len - t2  # outer wall centre lines

    rooms: list[Room] = []
    # End room across the short side, at the left or right end.
    if rng.random() < _END_ROOM_PROB and (x_hi - x_lo) >= 3 * ROOM_MIN_SIDE:
        end_w = rng.uniform(ROOM_MIN_SIDE, max(ROOM_MIN_SIDE, 0.3 * (x_hi - x_lo)))
        if rng.random() < 0.5:
            split = _snap_line(x_lo + end_w)
            rooms.append(Room("", "room", Rect(x_lo, y_lo, split, y_hi)))
            x_lo = split
        else:
            split = _snap_line(x_hi - end_w)
            rooms.append(Room("", "room", Rect(split, y_lo, x_hi, y_hi)))
            x_hi = split

    # Circulation strip along x, with one or two bands of rooms beside it.
    is_hall = rng.random() < OPEN_AREA_PROB
    strip_w = rng.uniform(*(OPEN_AREA_WIDTH_RANGE if is_hall else CORRIDOR_WIDTH_RANGE))
    span = y_hi - y_lo
    if span - strip_w >= 2 * ROOM_MIN_SIDE:
        s0 = _snap_line(y_lo + rng.uniform(ROOM_MIN_SIDE, span - strip_w - ROOM_MIN_SIDE))
        s1 = _snap_line(s0 + strip_w)
        bands = [Rect(x_lo, y_lo, x_hi, s0), Rect(x_lo, s1, x_hi, y_hi)]
    elif span - strip_w >= ROOM_MIN_SIDE:
        if rng.random() < 0.5:
            s0, s1 = y_lo, _snap_line(y_lo + strip_w)
            bands = [Rect(x_lo, s1, x_hi, y_hi)]
        else:
            s0, s1 = _snap_line(y_hi - strip_w), y_hi
            bands = [Rect(x_lo, y_lo, x_hi, s0)]
    else:
        return None
    strip = Room("", "hall" if is_hall else "corridor", Rect(x_lo, s0, x_hi, s1))
    if any(b.height < ROOM_MIN_SIDE - _EPS for b in bands):
        return None

    # Room quota per band, bounded by what fits.
    n_rooms = int(rng.integers(ROOM_COUNT_RANGE[0], ROOM_COUNT_RANGE[1] + 1)) - len(rooms)
    caps = [_capacity(b) for b in bands]
    n_rooms = min(n_rooms, sum(caps))
    if n_rooms < len(bands):
        return None
    quota = [1] * len(bands)
    for _ in range(n_rooms - len(bands)):
        room_left = np.array([c - q for c, q in zip(caps, quota, strict=True)], dtype=float)
        quota[int(rng.choice(len(bands), p=room_left / room_left.sum()))] += 1
    for band, k in zip(bands, quota, strict=True):
        leaves = _bsp(band, k, rng)
        if leaves is None:
            return None
        rooms.extend(Room("", "room", r) for r in leaves)

    rooms = [strip] + rooms
    if not ROOM_COUNT_RANGE[0] <= len(rooms) - 1 <= ROOM_COUNT_RANGE[1]:
        return None
    doors = _place_doors(rooms, rng)
    if doors is None:
        return None
    names = {"corridor": "corridor", "hall": "hall"}
    rooms = [
        Room(names.get(r.kind, f"room_{i}"), r.kind, r.rect.transposed() if transpose else r.rect)
        for i, r in enumerate(rooms)
    ]
    if transpose:
        doors = [d.transposed() for d in doors]
    size = (short_len, long_len) if transpose else (long_len, short_len)
    walls = _wall_pieces(rooms, doors)
    return Floorplan(seed=seed, size=size, rooms=rooms, doors=doors, walls=walls)


def _capacity(r: Rect) -> int:
    return int(math.floor(r.width / ROOM_MIN_SIDE + _EPS)) * int(math.floor(r.height / ROOM_MIN_SIDE + _EPS))


def _bsp(rect: Rect, k: int, rng: np.random.Generator) -> list[Rect] | None:
    """Split `rect` into k rooms (each side >= ROOM_MIN_SIDE) by recursive binary splits."""
    if k == 1:
        return [rect]
    # Prefer cuts across the longer side (rooms stay near-square and keep touching the strip).
    axes = ["x", "y"] if rect.width >= rect.height else ["y", "x"]
    if rng.random() < 0.2:
        axes.reverse()
    for axis in axes:
        length = rect.width if axis == "x" else rect.height
        start = rect.x0 if axis == "x" else rect.y0
        for _ in range(8):
            k1 = int(rng.integers(1, k))
            frac = rng.uniform(0.3, 0.7)
            cut = _snap_line(start + length * (k1 / k + (frac - 0.5) / k))
            if axis == "x":
                a, b = Rect(rect.x0, rect.y0, cut, rect.y1), Rect(cut, rect.y0, rect.x1, rect.y1)
            else:
                a, b = Rect(rect.x0, rect.y0, rect.x1, cut), Rect(rect.x0, cut, rect.x1, rect.y1)
            if min(a.width, a.height, b.width, b.height) < ROOM_MIN_SIDE - _EPS:
                continue
            if _capacity(a) < k1 or _capacity(b) < k - k1:
                continue
            left, right = _bsp(a, k1, rng), _bsp(b, k - k1, rng)
            if left is not None and right is not None:
                return left + right
    return None


def _shared_edge(a: Rect, b: Rect) -> tuple[str, float, float, float] | None:
    """(wall_axis, line coordinate, lo, hi) of the wall two rooms share, or None."""
    for ax0, ax1, bx0, bx1, lo0, hi0, lo1, hi1, axis in (
        (a.x1, a.x0, b.x0, b.x1, a.y0, a.y1, b.y0, b.y1, "y"),
        (a.y1, a.y0, b.y0, b.y1, a.x0, a.x1, b.x0, b.x1, "x"),
    ):
        for line_a, line_b in ((ax0, bx0), (ax1, bx1)):
            if abs(line_a - line_b) < _EPS:
                lo, hi = max(lo0, lo1), min(hi0, hi1)
                if hi - lo > _EPS:
                    return axis, line_a, lo, hi
    return None


def _place_doors(rooms: list[Room], rng: np.random.Generator) -> list[Door] | None:
    """Doors making the room graph connected: strip doors first, then tree edges, then a few loops."""
    margin = 0.5 * WALL_THICKNESS + DOOR_JAMB_MARGIN
    candidates = []  # (i, j, axis, line, lo, hi) with a usable interval for a door
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            edge = _shared_edge(rooms[i].rect, rooms[j].rect)
            if edge is not None and edge[3] - edge[2] - 2 * margin >= DOOR_WIDTH - _EPS:
                candidates.append((i, j, edge[0], edge[1], edge[2] + margin, edge[3] - margin))
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    strip_edges = [c for c in candidates if c[0] == 0]
    other = [c for c in candidates if c[0] != 0]
    order = rng.permutation(len(other))
    for c in strip_edges + [other[k] for k in order]:
        ri, rj = find(c[0]), find(c[1])
        if ri != rj:
            parent[ri] = rj
            chosen.append(c)
        elif c[0] != 0 and rng.random() < _EXTRA_DOOR_PROB:
            chosen.append(c)
    if len({find(i) for i in range(len(rooms))}) != 1:
        return None

    # One wide opening: the hall onto its largest neighbour, else (sometimes) the end room onto the strip.
    opening = None
    strip_doors = [k for k, c in enumerate(chosen) if c[0] == 0]
    if rooms[0].kind == "hall" and strip_doors:
        opening = max(strip_doors, key=lambda k: (rooms[chosen[k][1]].rect.area, -k))
    elif strip_doors and rng.random() < 0.5:
        opening = max(strip_doors, key=lambda k: (chosen[k][5] - chosen[k][4], -k))

    doors = []
    for k, (i, j, axis, line, lo, hi) in enumerate(chosen):
        if k == opening:
            width = math.floor((hi - lo) / GRID_RESOLUTION + _EPS) * GRID_RESOLUTION
            start, kind = lo, "opening"
        else:
            width = DOOR_WIDTH
            slots = int(math.floor((hi - lo - width) / GRID_RESOLUTION + _EPS))
            start, kind = lo + GRID_RESOLUTION * int(rng.integers(0, slots + 1)), "door"
        start = _snap_face(start)
        mid = start + 0.5 * width
        center = (mid, line) if axis == "x" else (line, mid)
        doors.append(Door((i, j), center, width, axis, kind))
    return doors


def _wall_pieces(rooms: list[Room], doors: list[Door]) -> list[Rect]:
    """Wall rectangles along every room edge (merged per line), with the doorways cut out."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for room in rooms:
        r = room.rect
        for axis, coord, lo, hi in (
            ("x", r.y0, r.x0, r.x1),
            ("x", r.y1, r.x0, r.x1),
            ("y", r.x0, r.y0, r.y1),
            ("y", r.x1, r.y0, r.y1),
        ):
            lines.setdefault((axis, round(coord, 6)), []).append((lo, hi))
    cuts: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for d in doors:
        along = d.center[0] if d.wall_axis == "x" else d.center[1]
        across = d.center[1] if d.wall_axis == "x" else d.center[0]
        cuts.setdefault((d.wall_axis, round(across, 6)), []).append(
            (along - 0.5 * d.width, along + 0.5 * d.width)
        )
    t2 = 0.5 * WALL_THICKNESS
    pieces = []
    for (axis, coord), spans in sorted(lines.items()):
        for lo, hi in _merge_intervals(spans):
            for a, b in _subtract_intervals((lo - t2, hi + t2), sorted(cuts.get((axis, coord), []))):
                if b - a < _EPS:
                    continue
                pieces.append(
                    Rect(a, coord - t2, b, coord + t2) if axis == "x" else Rect(coord - t2, a, coord + t2, b)
                )
    return pieces


def _merge_intervals(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for lo, hi in sorted(spans):
        if out and lo <= out[-1][1] + _EPS:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(a, b) for a, b in out]


def _subtract_intervals(
    span: tuple[float, float], cuts: list[tuple[float, float]]
) -> list[tuple[float, float]]:
    pieces, cursor = [], span[0]
    for lo, hi in cuts:
        if hi <= cursor or lo >= span[1]:
            continue
        pieces.append((cursor, lo))
        cursor = max(cursor, hi)
    pieces.append((cursor, span[1]))
    return pieces


# --- furniture -------------------------------------------------------------------------------------
def _place_furniture(plan: Floorplan, rng: np.random.Generator) -> None:
    """Add furniture blocks one at a time, keeping every room reachable for a human."""
    target = int(rng.integers(FURNITURE_COUNT_RANGE[0], FURNITURE_COUNT_RANGE[1] + 1))
    rooms = [i for i, r in enumerate(plan.rooms) if r.kind == "room"]
    kinds = sorted(FURNITURE_KINDS)
    keep_out = [d.clearance_rect() for d in plan.doors]
    for _ in range(target):
        for _ in range(_FURNITURE_TRIES):
            room = rooms[int(rng.integers(0, len(rooms)))]
            kind = kinds[int(rng.integers(0, len(kinds)))]
            rect = _furniture_rect(plan.rooms[room].rect.shrink(0.5 * WALL_THICKNESS), kind, rng)
            if rect is None or any(rect.intersects(z) for z in keep_out):
                continue
            if any(rect.intersects(f.rect.expand(_FURNITURE_GAP)) for f in plan.furniture):
                continue
            piece = Furniture(kind, rect, FURNITURE_KINDS[kind][2], room)
            plan.furniture.append(piece)
            if _all_rooms_reachable(plan):
                break
            plan.furniture.pop()


def _furniture_rect(inner: Rect, kind: str, rng: np.random.Generator) -> Rect | None:
    (d_lo, d_hi), (l_lo, l_hi), _ = FURNITURE_KINDS[kind]
    depth, length = _snap_length(rng.uniform(d_lo, d_hi)), _snap_length(rng.uniform(l_lo, l_hi))
    side = int(rng.integers(0, 4))  # 0: south wall, 1: north, 2: west, 3: east
    along_len, across_len = (inner.width, inner.height) if side < 2 else (inner.height, inner.width)
    if length > along_len - _EPS or depth > across_len - _FURNITURE_PASSAGE - _EPS:
        return None
    along0 = (inner.x0 if side < 2 else inner.y0) + _snap_length(rng.uniform(0.0, along_len - length))
    if kind == "table":  # free-standing: somewhere across the room, off the walls
        room_left = across_len - depth - 2 * _FURNITURE_PASSAGE
        if room_left < 0:
            return None
        offset = _FURNITURE_PASSAGE + _snap_length(rng.uniform(0.0, room_left))
    else:
        offset = 0.0
    if side == 0:
        return Rect(along0, inner.y0 + offset, along0 + length, inner.y0 + offset + depth)
    if side == 1:
        return Rect(along0, inner.y1 - offset - depth, along0 + length, inner.y1 - offset)
    if side == 2:
        return Rect(inner.x0 + offset, along0, inner.x0 + offset + depth, along0 + length)
    return Rect(inner.x1 - offset - depth, along0, inner.x1 - offset, along0 + length)


def _all_rooms_reachable(plan: Floorplan) -> bool:
    """One navigable region, covering enough of every room (the builder records the same figures)."""
    nav, regions = navigable_grid(plan.footprint_grid())
    if nav is None or regions != 1:
        return False
    rooms = [{"rect": r.rect.as_list()} for r in plan.rooms]
    return min(room_navigable_fractions(nav, rooms)) >= MIN_ROOM_NAVIGABLE_FRACTION


# --- snapping helpers ------------------------------------------------------------------------------
def _snap_line(c: float) -> float:
    """Snap a wall centre line so that its faces (c -/+ WALL_THICKNESS/2) fall on cell boundaries."""
    t2 = 0.5 * WALL_THICKNESS
    return round((c - t2) / GRID_RESOLUTION) * GRID_RESOLUTION + t2


def _snap_face(x: float) -> float:
    return round(x / GRID_RESOLUTION) * GRID_RESOLUTION


def _snap_length(x: float) -> float:
    return max(1, round(x / GRID_RESOLUTION)) * GRID_RESOLUTION


def _fill_rect(occupied: np.ndarray, r: Rect) -> None:
    """Mark the cells whose centres lie inside r (the builder's slice raster rule)."""
    c0 = max(0, math.ceil(r.x0 / GRID_RESOLUTION - 0.5 - _EPS))
    c1 = min(occupied.shape[1], math.floor(r.x1 / GRID_RESOLUTION - 0.5 + _EPS) + 1)
    r0 = max(0, math.ceil(r.y0 / GRID_RESOLUTION - 0.5 - _EPS))
    r1 = min(occupied.shape[0], math.floor(r.y1 / GRID_RESOLUTION - 0.5 + _EPS) + 1)
    occupied[r0:r1, c0:c1] = True


def _version_salt() -> int:
    """Mix the generator version into the rng so a version bump changes every house."""
    return int.from_bytes(GENERATOR_VERSION.encode(), "little") % (2**32)


def _r(x: float) -> float:
    return round(float(x), 4)
