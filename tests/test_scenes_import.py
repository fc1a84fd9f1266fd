"""Floorplan mesh import (scenes/importer.py + the builder): formats round trip, scale/up axis, errors."""

from __future__ import annotations

import json
import warnings

import mujoco
import numpy as np
import pytest
import trimesh
from shapely.geometry import box as shapely_box

from commnav.scenes.builder import slice_footprint
from commnav.scenes.catalog import build_scenes, load_scene
from commnav.scenes.config import ROBOT_CTRL_LIMIT, ROBOT_RADIUS, WALL_HEIGHT
from commnav.scenes.generator import generate_floorplan
from commnav.scenes.importer import SceneError, SceneWarning, load_floorplan_mesh

#: Y-up -> Z-up is +90 deg about x; a Z-up mesh is written Y-up with the inverse.
_Z_TO_Y_UP = trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def house_mesh():
    return generate_floorplan(3).mesh()


@pytest.fixture(scope="module")
def reference(house_mesh):
    return slice_footprint(house_mesh)


def _iou(a, b) -> float:
    assert a.origin == pytest.approx(b.origin) and a.slices.shape == b.slices.shape
    return float((a.occupied & b.occupied).sum() / (a.occupied | b.occupied).sum())


def _write(mesh: trimesh.Trimesh, path, y_up: bool = False, scale: float = 1.0):
    mesh = mesh.copy()
    if scale != 1.0:
        mesh.apply_scale(scale)
    if y_up:
        mesh.apply_transform(_Z_TO_Y_UP)
    mesh.export(str(path))
    return path


@pytest.mark.parametrize(
    ("ext", "y_up"), [("obj", False), ("stl", False), ("ply", False), ("glb", True), ("gltf", True)]
)
def test_formats_import_to_the_same_footprint(tmp_path, house_mesh, reference, ext, y_up):
    path = _write(house_mesh, tmp_path / f"house.{ext}", y_up=y_up)
    mesh = load_floorplan_mesh(path)
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-6) and mesh.bounds[1, 2] == pytest.approx(
        WALL_HEIGHT, abs=1e-4
    )
    footprint = slice_footprint(mesh)
    assert _iou(footprint, reference) > 0.999
    assert np.array_equal(footprint.tall, reference.tall)


def test_scale_and_up_axis_overrides(tmp_path, house_mesh, reference):
    cm = _write(house_mesh, tmp_path / "house_cm.obj", scale=100.0)
    with pytest.raises(SceneError, match="--scale"):
        load_floorplan_mesh(cm)
    assert _iou(slice_footprint(load_floorplan_mesh(cm, scale=0.01)), reference) > 0.999
    # A Z-up GLB (against the glTF convention) needs --up-axis z; a Y-up OBJ needs --up-axis y.
    glb_z = _write(house_mesh, tmp_path / "house_z.glb")
    assert _iou(slice_footprint(load_floorplan_mesh(glb_z, up_axis="z")), reference) > 0.999
    obj_y = _write(house_mesh, tmp_path / "house_y.obj", y_up=True)
    assert _iou(slice_footprint(load_floorplan_mesh(obj_y, up_axis="y")), reference) > 0.999
    with pytest.raises(SceneError, match="looks Y-up: pass --up-axis y"):  # read as Z-up: on its side
        load_floorplan_mesh(obj_y)


def test_import_builds_a_house(tmp_path, house_mesh):
    path = _write(house_mesh, tmp_path / "My House.glb", y_up=True)
    out = tmp_path / "scenes"
    manifest = build_scenes(out, from_mesh=[path], workers=1, progress=False)
    assert [h["name"] for h in manifest["houses"]] == ["import_my_house"]
    scene = load_scene(out / "import_my_house")
    assert scene.meta["split"] == "import" and scene.meta["source"]["kind"] == "imported"
    assert scene.meta["source"]["up_axis"] == "auto" and scene.meta["free_regions"] == 1
    model = mujoco.MjModel.from_xml_path(str(scene.xml_path))
    assert model.nu == 3
    assert build_scenes(out, from_mesh=[path], workers=1, progress=False)["skipped"] == ["import_my_house"]
    # Same name, different content: rebuilt.
    _write(house_mesh, path, y_up=True, scale=1.01)
    assert build_scenes(out, from_mesh=[path], workers=1, progress=False)["built"] == ["import_my_house"]


def _ring(outer, wall=0.15, height=WALL_HEIGHT) -> trimesh.Trimesh:
    x0, y0, x1, y1 = outer
    ring = shapely_box(x0, y0, x1, y1).difference(shapely_box(x0 + wall, y0 + wall, x1 - wall, y1 - wall))
    return trimesh.creation.extrude_polygon(ring, height)


def _bad_inputs(tmp_path):
    """(file, SceneError message fragment) for every rejected input."""
    cases = {}
    cases["missing"] = (tmp_path / "nope.obj", "not found")
    (tmp_path / "plan.fbx").write_bytes(b"x")
    cases["format"] = (tmp_path / "plan.fbx", "unsupported floorplan format")
    (tmp_path / "garbage.glb").write_bytes(bytes(range(256)) * 8)
    cases["unreadable"] = (tmp_path / "garbage.glb", "cannot read")
    (tmp_path / "notes.glb").write_text("this is not a GLB file\n" * 8)
    cases["text_glb"] = (tmp_path / "notes.glb", "is a text file, not a GLB mesh")
    (tmp_path / "notes.stl").write_text("rooms: kitchen, bath\n")
    cases["text_stl"] = (tmp_path / "notes.stl", "is not a mesh")
    (tmp_path / "zero.obj").write_bytes(b"")
    cases["zero_bytes"] = (tmp_path / "zero.obj", "empty file")
    cases["directory"] = (tmp_path, "is a directory")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 3\n")
    cases["empty"] = (tmp_path / "points.obj", "empty")
    flat = trimesh.Trimesh([[0, 0, 0], [8, 0, 0], [8, 6, 0], [0, 6, 0]], [[0, 1, 2], [0, 2, 3]])
    cases["flat"] = (_write(flat, tmp_path / "flat.ply"), "flat")
    cases["no_walls"] = (
        _write(_ring((0, 0, 8, 6), height=0.2), tmp_path / "low.stl"),
        "no walls",  # its 0.2 m top is an obstacle (a low bed would be), but nothing is wall-high
    )
    cases["too_small"] = (_write(_ring((0, 0, 1.6, 1.6)), tmp_path / "closet.obj"), "free space")
    two = trimesh.util.concatenate([_ring((0, 0, 5, 5)), _ring((5.5, 0, 10.5, 5))])
    cases["strict_disconnected"] = (_write(two, tmp_path / "two.obj"), "disconnected")
    return cases


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "format",
        "unreadable",
        "text_glb",
        "text_stl",
        "zero_bytes",
        "directory",
        "empty",
        "flat",
        "no_walls",
        "too_small",
        "strict_disconnected",
    ],
)
def test_bad_input_is_a_clear_error_and_leaves_nothing(tmp_path, case):
    path, fragment = _bad_inputs(tmp_path)[case]
    out = tmp_path / "scenes"
    with pytest.raises(SceneError, match=fragment) as info:
        build_scenes(out, from_mesh=[path], workers=1, progress=False, strict=True)
    message = str(info.value)
    assert "\n" not in message and ":" in message  # one line: the problem, then the fix
    assert not out.exists(), f"left behind: {list(out.iterdir())}"  # before: an empty folder stayed


def test_disconnected_regions_keep_the_largest_with_a_warning(tmp_path):
    small = _ring((0, 0, 4, 4))
    large = _ring((4.5, 0, 11.5, 5))
    path = _write(trimesh.util.concatenate([small, large]), tmp_path / "two.obj")
    out = tmp_path / "scenes"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        build_scenes(out, from_mesh=[path], workers=1, progress=False)
    assert any(issubclass(w.category, SceneWarning) and "disconnected" in str(w.message) for w in caught)
    meta = json.loads((out / "import_two" / "meta.json").read_text())
    assert meta["free_regions"] == 2 and meta["warnings"]
    nav = load_scene(out / "import_two").navgrid
    assert nav.num_components() == 1
    assert nav.is_free(np.array([[8.0, 2.5]]))[0] and not nav.is_free(np.array([[2.0, 2.0]]))[0]


def test_bad_arguments(tmp_path, house_mesh):
    path = _write(house_mesh, tmp_path / "h.obj")
    with pytest.raises(SceneError, match="scale must be a positive"):
        load_floorplan_mesh(path, scale=0.0)
    with pytest.raises(SceneError, match="unknown up axis"):
        load_floorplan_mesh(path, up_axis="x")
    (tmp_path / "sub").mkdir()
    other = _write(house_mesh, tmp_path / "sub" / "h.obj")
    with pytest.raises(SceneError, match="would both be house"):
        build_scenes(tmp_path / "o", from_mesh=[path, other], workers=1, progress=False)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="--max-door-width must be a positive number of metres .*: e.g."):
            build_scenes(tmp_path / "o", from_mesh=[path], workers=1, progress=False, max_door_width=bad)
    with pytest.raises(ValueError, match="imported meshes only"):
        build_scenes(tmp_path / "o", count=1, workers=1, progress=False, max_door_width=2.0)
    assert not (tmp_path / "o").exists()


def test_pinched_section_curves_fill_exactly():
    """Two squares sharing a corner (a pinch, as where furniture meets a wall corner) plus an open tail."""
    from commnav.scenes.builder import rasterise_closed, split_closed_segments

    def square(x0, y0, x1, y1):
        pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)

    tail = np.array([[[2.0, 2.0], [2.5, 2.5]]])
    seg = np.concatenate([square(0, 0, 1, 1), square(1, 1, 2, 2), tail])
    closed, open_ = split_closed_segments(seg)
    assert closed.tolist() == [True] * 8 + [False] and open_.tolist() == [False] * 8 + [True]
    grid = rasterise_closed(seg[closed], (0.0, 0.0), (50, 50), 0.05)
    expected = np.zeros((50, 50), dtype=bool)
    expected[:20, :20] = True
    expected[20:40, 20:40] = True
    assert np.array_equal(grid, expected)


def test_single_sided_walls_import(tmp_path):
    """Zero-thickness wall quads (a common floorplan export) become 1-cell walls that still stop agents."""
    quads = []
    for (x0, y0), (x1, y1) in [
        ((0, 0), (8, 0)),
        ((8, 0), (8, 6)),
        ((8, 6), (0, 6)),
        ((0, 6), (0, 0)),
        ((4, 0), (4, 2.5)),
        ((4, 3.5), (4, 6)),
    ]:  # a partition with a 1 m gap
        base = len(quads) * 4
        quads.append(
            (
                [[x0, y0, 0], [x1, y1, 0], [x1, y1, WALL_HEIGHT], [x0, y0, WALL_HEIGHT]],
                [[base, base + 1, base + 2], [base, base + 2, base + 3]],
            )
        )
    mesh = trimesh.Trimesh(np.concatenate([q[0] for q in quads]), np.concatenate([q[1] for q in quads]))
    path = _write(mesh, tmp_path / "thin.obj")
    out = tmp_path / "scenes"
    build_scenes(out, from_mesh=[path], workers=1, progress=False, strict=True)
    scene = load_scene(out / "import_thin")
    assert scene.meta["free_regions"] == 1
    assert scene.navgrid.is_free(np.array([[2.0, 3.0], [6.0, 3.0], [4.0, 3.0]])).all()  # both rooms + the gap
    assert not scene.navgrid.is_free(np.array([[4.0, 1.0]]))[0]
    walls = [b for b in scene.boxes if b["kind"] == "wall"]
    assert walls and min(min(b["size"][:2]) for b in walls) > 0
    # Driven flat out at a thin wall, the robot stops at it (no tunnelling through a 1-cell box).
    model = mujoco.MjModel.from_xml_path(str(scene.xml_path))
    data = mujoco.MjData(model)
    data.mocap_pos[:, 2] = -10.0  # humans out of the way
    x, y = model.joint("robot_x").qposadr[0], model.joint("robot_y").qposadr[0]
    data.qpos[[x, y]] = [2.0, 1.0]  # joint values are world coordinates: the left room, off the gap
    data.ctrl[model.actuator("robot_vx").id] = ROBOT_CTRL_LIMIT
    peak = 0.0
    for _ in range(300):
        mujoco.mj_step(model, data)
        peak = max(peak, data.qpos[x])
    stop = 4.0 - ROBOT_RADIUS  # the partition's line cell starts at x = 4
    assert data.qpos[x] == pytest.approx(stop, abs=0.02) and peak < stop + 0.05


def test_dense_float32_mesh_slices_like_the_exact_one(tmp_path):
    """A subdivided mesh stored as float32 (GLB) has vertices on row centres and micro section
    segments from float noise; its footprint must still match the exact mesh cell for cell.
    (House 5 subdivided twice had one row of 17 wrong cells before micro segments kept their parity.)"""
    exact = generate_floorplan(5).mesh()
    path = _write(exact.subdivide().subdivide(), tmp_path / "dense.glb", y_up=True)
    footprint = slice_footprint(load_floorplan_mesh(path))
    assert np.array_equal(footprint.slices, slice_footprint(exact).slices)
