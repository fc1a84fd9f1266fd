"""Hand-made floorplan meshes of real-plan features, for the "your own house" tests (trimesh, Z-up, m).

Both houses are 12 x 8 m with 0.2 m walls 2.5 m high on a floor slab, and an inner partition with a
1 m doorway at x = 4 m:
- `flat`: a 1 m front door in the south wall (x 5-6 m) and a closed 4.5 x 4.5 m storeroom in the
  north-east corner (no door: a pocket nobody can reach);
- `patio`: the same front door and a 3 x 3 m open courtyard in the middle, walled, entered by a
  1 m door on its east side.
"""

from __future__ import annotations

from pathlib import Path

import trimesh

WIDTH, DEPTH, WALL, HEIGHT = 12.0, 8.0, 0.2, 2.5
FRONT_DOOR = (5.0, 6.0)  # x range of the gap in the south wall
STOREROOM = (WIDTH - 4.5, DEPTH - 4.5, WIDTH, DEPTH)
COURTYARD = (6.0, 2.5, 9.0, 5.5)


def _box(x0: float, y0: float, x1: float, y1: float, h: float = HEIGHT) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=(x1 - x0, y1 - y0, h))
    b.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, h / 2))
    return b


def _shell() -> list[trimesh.Trimesh]:
    floor = trimesh.creation.box(extents=(WIDTH, DEPTH, 0.05))
    floor.apply_translation((WIDTH / 2, DEPTH / 2, -0.025))
    return [
        floor,
        _box(0, 0, FRONT_DOOR[0], WALL),
        _box(FRONT_DOOR[1], 0, WIDTH, WALL),
        _box(0, DEPTH - WALL, WIDTH, DEPTH),
        _box(0, 0, WALL, DEPTH),
        _box(WIDTH - WALL, 0, WIDTH, DEPTH),
        _box(4.0, WALL, 4.0 + WALL, 3.0),  # partition, doorway y 3-4 m
        _box(4.0, 4.0, 4.0 + WALL, DEPTH - WALL),
    ]


def flat_mesh() -> trimesh.Trimesh:
    x0, y0, x1, y1 = STOREROOM
    walls = [_box(x0, y0, x1, y0 + WALL), _box(x0, y0, x0 + WALL, y1)]
    return trimesh.util.concatenate([*_shell(), *walls])


def patio_mesh() -> trimesh.Trimesh:
    x0, y0, x1, y1 = COURTYARD
    walls = [
        _box(x0, y0, x1, y0 + WALL),
        _box(x0, y1 - WALL, x1, y1),
        _box(x0, y0, x0 + WALL, y1),
        _box(x1 - WALL, y0, x1, y0 + 1.0),  # door y 3.5-4.5 m on the east side
        _box(x1 - WALL, y0 + 2.0, x1, y1),
    ]
    return trimesh.util.concatenate([*_shell(), *walls])


def write_meshes(folder: Path) -> dict[str, Path]:
    """my_flat.obj and my_patio.obj in `folder` (the names the README's commands use)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"flat": folder / "my_flat.obj", "patio": folder / "my_patio.obj"}
    flat_mesh().export(str(paths["flat"]))
    patio_mesh().export(str(paths["patio"]))
    return paths


def inside_footprint(x: float, y: float) -> bool:
    """Inside the outer walls and not in the storeroom (where a flat's episodes may start)."""
    return WALL < x < WIDTH - WALL and WALL < y < DEPTH - WALL


if __name__ == "__main__":  # `python tests/house_meshes.py FOLDER`: the README's "Your own house" plans
    import sys

    for path in write_meshes(Path(sys.argv[1] if len(sys.argv) > 1 else ".")).values():
        print(f"wrote {path}")
