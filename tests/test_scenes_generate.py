"""Procedural floorplans (scenes/generator): determinism, size/shape (docs/TASK.md §2.1), doors, furniture."""

from __future__ import annotations

import numpy as np
import pytest

from commnav.scenes.builder import navigable_grid, obj_bytes, room_navigable_fractions, slice_footprint
from commnav.scenes.config import (
    DOOR_WIDTH,
    FURNITURE_COUNT_RANGE,
    HOUSE_X_RANGE,
    HOUSE_Y_RANGE,
    MIN_ROOM_NAVIGABLE_FRACTION,
    ROOM_COUNT_RANGE,
    ROOM_MIN_SIDE,
    SLICE_HEIGHTS,
    WALL_HEIGHT,
    WALL_THICKNESS,
)
from commnav.scenes.generator import Rect, generate_floorplan

#: Seeds sampled for the layout checks (generation costs ~10 ms a house).
SAMPLE_SEEDS = list(range(40)) + [500_000, 1_000_000, 1_000_011]


@pytest.fixture(scope="module")
def plans():
    return {seed: generate_floorplan(seed) for seed in SAMPLE_SEEDS}


def test_same_seed_gives_identical_mesh_and_layout():
    a, b = generate_floorplan(17), generate_floorplan(17)
    assert obj_bytes(a.mesh()) == obj_bytes(b.mesh())
    assert a.to_meta() == b.to_meta()
    assert obj_bytes(generate_floorplan(18).mesh()) != obj_bytes(a.mesh())


def test_bad_seed_is_a_clear_error():
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_floorplan(-1)


def test_footprint_size_and_room_count(plans):
    room_counts = set()
    for seed, plan in plans.items():
        sx, sy = plan.size
        assert HOUSE_X_RANGE[0] - 0.05 <= sx <= HOUSE_X_RANGE[1] + 0.05, seed
        assert HOUSE_Y_RANGE[0] - 0.05 <= sy <= HOUSE_Y_RANGE[1] + 0.05, seed
        kinds = [r.kind for r in plan.rooms]
        assert kinds.count("corridor") + kinds.count("hall") == 1, seed  # one circulation area
        n_rooms = kinds.count("room")
        assert ROOM_COUNT_RANGE[0] <= n_rooms <= ROOM_COUNT_RANGE[1], seed
        room_counts.add(n_rooms)
        for room in plan.rooms:
            if room.kind == "room":
                assert min(room.rect.width, room.rect.height) >= ROOM_MIN_SIDE - 1e-6, (seed, room)
        # Rooms tile the inside of the outer walls without overlapping.
        inner = Rect(0, 0, sx, sy).shrink(0.5 * WALL_THICKNESS)
        assert sum(r.rect.area for r in plan.rooms) == pytest.approx(inner.area, rel=1e-6), seed
        for i, a in enumerate(plan.rooms):
            for b in plan.rooms[i + 1 :]:
                assert not a.rect.intersects(b.rect), (seed, a.name, b.name)
    assert len(room_counts) >= 3, f"room counts barely vary: {room_counts}"
    assert {"corridor", "hall"} <= {r.kind for p in plans.values() for r in p.rooms}


def test_doors_are_wide_and_connect_every_room(plans):
    for seed, plan in plans.items():
        parent = list(range(len(plan.rooms)))

        def find(i, parent=parent):
            while parent[i] != i:
                i = parent[i]
            return i

        for door in plan.doors:
            assert door.width >= 0.9 and door.width >= DOOR_WIDTH - 1e-9, (seed, door)
            if door.kind == "door":
                assert door.width == pytest.approx(DOOR_WIDTH)
            # The door sits on the wall the two rooms share.
            a, b = (plan.rooms[k].rect for k in door.rooms)
            gap = door.gap_rect()
            for r in (a, b):
                assert r.expand(1e-6).intersects(gap), (seed, door)
            parent[find(door.rooms[0])] = find(door.rooms[1])
        assert len({find(i) for i in range(len(plan.rooms))}) == 1, f"seed {seed}: room graph not connected"


def test_furniture_stays_clear_of_doors_and_inside_rooms(plans):
    counts = []
    for seed, plan in plans.items():
        counts.append(len(plan.furniture))
        assert len(plan.furniture) <= FURNITURE_COUNT_RANGE[1], seed
        for piece in plan.furniture:
            assert 0 < piece.height < max(SLICE_HEIGHTS) < WALL_HEIGHT
            room = plan.rooms[piece.room].rect.shrink(0.5 * WALL_THICKNESS)
            r = piece.rect
            assert (
                room.x0 - 1e-6 <= r.x0 < r.x1 <= room.x1 + 1e-6
                and room.y0 - 1e-6 <= r.y0 < r.y1 <= room.y1 + 1e-6
            )
            for door in plan.doors:
                assert not r.intersects(door.clearance_rect()), (seed, piece, door)
    assert np.mean(counts) >= FURNITURE_COUNT_RANGE[0] - 1, f"too little furniture placed: {counts}"


def test_mesh_slices_reproduce_the_layout_exactly(plans):
    """The builder's raster of the mesh equals the layout's own raster: walls, door gaps, furniture."""
    for seed in SAMPLE_SEEDS[:8]:
        plan = plans[seed]
        mesh = plan.mesh()
        assert mesh.bounds[1, 2] == pytest.approx(WALL_HEIGHT)
        footprint = slice_footprint(mesh)
        expected = ~plan.footprint_grid().free
        assert footprint.occupied.shape == expected.shape, seed
        assert np.array_equal(footprint.occupied, expected), (
            f"seed {seed}: {np.sum(footprint.occupied ^ expected)} cells differ"
        )


def test_every_room_is_reachable_by_a_human(plans):
    for seed, plan in plans.items():
        nav, regions = navigable_grid(plan.footprint_grid())
        assert regions == 1, seed
        fractions = room_navigable_fractions(nav, plan.to_meta()["rooms"])
        assert min(fractions) >= MIN_ROOM_NAVIGABLE_FRACTION, (seed, fractions)
        for door in plan.doors:  # a 0.3 m-radius human fits through the middle of every doorway
            cx, cy = door.center
            across = np.array([0.0, 0.6]) if door.wall_axis == "x" else np.array([0.6, 0.0])
            assert nav.segment_free(np.array([cx, cy]) - across, np.array([cx, cy]) + across), (seed, door)
