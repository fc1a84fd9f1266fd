"""Third-party-style floor plans for the import tests, made with shapely + trimesh.

Each plan is a Z-up metre mesh of wall (and furniture) solids extruded from 2D polygons, the way a
modelling tool exports a floor: outer walls with a front-door gap, interior walls with doorways,
closed storerooms, hollow columns, courtyards. Sizes follow the issue's repro (12 x 8 m, 0.2 m walls).
"""

from __future__ import annotations

import trimesh
from shapely.geometry import Polygon
from shapely.geometry import box as sbox
from shapely.ops import unary_union

WALL = 0.2
HEIGHT = 2.5


def wall_ring(x0, y0, x1, y1, t=WALL):
    """The walls of a rectangle (outer bounds x0..x1, y0..y1), t thick."""
    return sbox(x0, y0, x1, y1).difference(sbox(x0 + t, y0 + t, x1 - t, y1 - t))


def extrude(shape, height=HEIGHT, z0=0.0) -> trimesh.Trimesh:
    """Extrude a (multi)polygon into one mesh standing at z0."""
    polys = list(shape.geoms) if hasattr(shape, "geoms") else [shape]
    parts = [trimesh.creation.extrude_polygon(p, height) for p in polys if isinstance(p, Polygon)]
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation([0.0, 0.0, z0])
    return mesh


def front_door_house(pocket: str | None = "storeroom", door=1.0, yard: bool = True) -> trimesh.Trimesh:
    """12 x 8 m, 0.2 m walls, a `door` m gap in the south wall at x = 6 (the front door), an interior
    wall with a 1 m doorway splitting it into two rooms, and a pocket: "storeroom" (a closed 4.5 x 4.5 m
    room in the north-east corner, no door), "column" (a hollow 0.5 x 0.5 m column) or None. With
    `yard`, a free-standing 4 m garden wall 3 m south of the house puts a yard inside the mesh bounds."""
    walls = wall_ring(0, 0, 12, 8)
    walls = walls.difference(sbox(6 - door / 2, -1, 6 + door / 2, 1))  # the front door
    # Interior partition at x = 4 with a 1 m doorway at y = 2..3.
    walls = unary_union(
        [walls, sbox(4 - WALL / 2, 0, 4 + WALL / 2, 2), sbox(4 - WALL / 2, 3, 4 + WALL / 2, 8)]
    )
    if pocket == "storeroom":
        walls = unary_union([walls, wall_ring(7.5, 3.5, 12, 8)])
    elif pocket == "column":
        walls = unary_union([walls, wall_ring(2.0, 5.5, 2.5, 6.0, t=0.05)])
    if yard:
        walls = unary_union([walls, sbox(4, -3.2, 8, -3.0)])
    return extrude(walls)


def courtyard_house(courtyard_door: str = "inside") -> trimesh.Trimesh:
    """A 14 x 12 m ring of rooms around a 6 x 4 m open courtyard, front door in the south wall.
    courtyard_door "inside": the courtyard opens (1 m door) onto the house; "outside": the courtyard
    is reached only through a 1 m passage from the street on the east side, walled off from the rooms."""
    walls = wall_ring(0, 0, 14, 12)
    walls = walls.difference(sbox(3, -1, 4, 1))  # front door at x = 3..4
    court = wall_ring(4, 4, 10, 8)
    if courtyard_door == "inside":
        court = court.difference(sbox(6.5, 3.5, 7.5, 4.5))  # south courtyard wall door, into the house
        walls = unary_union([walls, court])
    else:
        # Passage y = 5.5..6.5 from the courtyard's east wall (x = 10) to the street (x = 14).
        passage = unary_union([sbox(10 - WALL, 5.3, 14, 5.5), sbox(10 - WALL, 6.5, 14, 6.7)])
        walls = unary_union([walls, court, passage])
        walls = walls.difference(sbox(9.7, 5.5, 14.5, 6.5))
    return extrude(walls)


def slab_with_table() -> trimesh.Trimesh:
    """A 10 x 8 m floor slab with a table on it: no walls."""
    slab = trimesh.creation.box([10, 8, 0.1])
    slab.apply_translation([5, 4, 0.05])
    table = trimesh.creation.box([1.2, 0.8, 0.75])
    table.apply_translation([5, 4, 0.1 + 0.375])
    return trimesh.util.concatenate([slab, table])


def patio_house(opening=2.5) -> trimesh.Trimesh:
    """The 12 x 8 m house with a partition (1 m doorway) and, instead of a front door, an `opening` m
    wide gap in the east room's south wall (a missing patio door)."""
    walls = wall_ring(0, 0, 12, 8).difference(sbox(7, -1, 7 + opening, 1))
    walls = unary_union([walls, sbox(3.9, 0, 4.1, 2), sbox(3.9, 3, 4.1, 8)])
    return extrude(walls)


def l_house() -> trimesh.Trimesh:
    """An L-shaped 12 x 10 m house (the 6 x 5 m north-east notch is outdoors), front door in the
    south wall, and a garden wall 3 m east of it so the notch lies inside the mesh bounds."""
    outline = Polygon([(0, 0), (12, 0), (12, 5), (6, 5), (6, 10), (0, 10)])
    walls = outline.difference(outline.buffer(-WALL, join_style=2))
    walls = walls.difference(sbox(2, -1, 3, 1))
    walls = unary_union([walls, sbox(14.8, 0, 15, 10)])
    return extrude(walls)


def ground_floor(patio=2.6, terrace=2.0, front=0.9, outer=0.3, inner=0.1) -> trimesh.Trimesh:
    """A 12 x 10 m ground floor with `outer` m outer walls and `inner` m partitions: a 7.5 x 5 m living
    room (a `patio` m door in its south wall, a `terrace` m door in its west wall), a kitchen east of it
    (0.9 m door to the hall), a north hall with a `front` m front door in the north wall, and a room on
    either side of the hall (0.9 m doors). Wide outer doors (patio, terrace) are what real plans have."""
    walls = wall_ring(0, 0, 12, 10, t=outer)
    walls = walls.difference(sbox(2.0, -1, 2.0 + patio, 1))  # patio door, south wall
    walls = walls.difference(sbox(-1, 1.5, 1, 1.5 + terrace))  # terrace door, west wall
    walls = walls.difference(sbox(5.5, 9, 5.5 + front, 11))  # front door, north wall
    h = inner / 2
    partitions = [
        sbox(0, 5 - h, 5.0, 5 + h),  # living | north rooms, door x 5.0-6.0 into the hall
        sbox(6.0, 5 - h, 9.0, 5 + h),
        sbox(9.9, 5 - h, 12, 5 + h),  # kitchen door x 9.0-9.9 into the hall
        sbox(7.5 - h, 0, 7.5 + h, 5),  # living | kitchen
        sbox(4 - h, 5, 4 + h, 7.0),  # west room | hall, door y 7.0-7.9
        sbox(4 - h, 7.9, 4 + h, 10),
        sbox(8 - h, 5, 8 + h, 7.0),  # hall | east room, door y 7.0-7.9
        sbox(8 - h, 7.9, 8 + h, 10),
    ]
    return extrude(unary_union([walls, *partitions]))


#: Room centres of `ground_floor` (living, kitchen, west room, hall, east room).
GROUND_FLOOR_ROOMS = {
    "living": (3.7, 2.5),
    "kitchen": (9.8, 2.5),
    "west": (2.0, 7.5),
    "hall": (6.0, 7.5),
    "east": (10.0, 7.5),
}


def doorway_on_outer_wall() -> trimesh.Trimesh:
    """A sealed 12 x 8 m house (0.3 m outer walls, 0.1 m partitions): a 1.2 m corridor along the south
    wall (1 m doors into the two rooms north of it at x = 2..3 and 9..10) and a cross wall at x = 6
    between the rooms whose 0.9 m doorway across the corridor ends on the south outer wall."""
    walls = wall_ring(0, 0, 12, 8, t=0.3)
    corridor = [sbox(0, 1.5, 2, 1.6), sbox(3, 1.5, 9, 1.6), sbox(10, 1.5, 12, 1.6)]
    cross = sbox(6.0, 0.3 + 0.9, 6.1, 8)
    return extrude(unary_union([walls, *corridor, cross]))


def cavity_wall_house() -> trimesh.Trimesh:
    """A sealed 12 x 8.5 m house (a partition with a 1 m doorway) whose 0.5 m north wall is two 0.2 m
    skins around a sealed 0.1 m cavity (11.8 x 0.1 m = 1.18 m^2)."""
    walls = sbox(0, 0, 12, 8.5).difference(sbox(WALL, WALL, 12 - WALL, 8.0))
    walls = walls.difference(sbox(0.1, 8.2, 11.9, 8.3))  # the cavity, inside the thick north wall
    walls = unary_union([walls, sbox(5.9, 0, 6.1, 3), sbox(5.9, 4, 6.1, 8.0)])
    return extrude(walls)
