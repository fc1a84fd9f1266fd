"""Third-party-style floor plans through `commnav scenes build --from-mesh`, as a user runs them: front
doors, closed storerooms, hollow columns, courtyards, yards, wrong up axes and units, several formats.
Each test here failed on an earlier importer (see the comments)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from commnav.scenes.catalog import build_scenes, load_scene
from commnav.scenes.config import GROUP_STRUCTURE, ROBOT_RADIUS, WALL_HEIGHT
from commnav.scenes.importer import SceneError
from commnav_cli.main import app
from tests import plans

_Z_TO_Y_UP = trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0])
#: The 12 x 8 m house: its footprint, its interior (inside the 0.2 m outer walls).
HOUSE_AREA = 12 * 8
FRONT_DOOR = (6.0, 0.1)


def _cli_build(out, *paths, extra=()):
    result = CliRunner().invoke(
        app, ["scenes", "build", "--out", str(out), "--workers", "1", "--from-mesh", *map(str, paths), *extra]
    )
    return result


def _built(tmp_path, mesh, name="house", ext="obj", extra=()):
    path = tmp_path / f"{name}.{ext}"
    mesh.export(str(path))
    out = tmp_path / "scenes"
    result = _cli_build(out, path, extra=extra)
    assert result.exit_code == 0, result.output
    return load_scene(out / f"import_{name}")


def _free(grid, *points) -> list[bool]:
    return [bool(v) for v in grid.is_free(np.array(points, dtype=float))]


# --- inside vs outside ----------------------------------------------------------------------------
def test_front_door_and_closed_storeroom_keep_the_house(tmp_path):
    """Before: every border-touching region was outside, so the front door made the interior
    'outside' and the house was built as just the storeroom (13 m^2 navigable)."""
    scene = _built(tmp_path, plans.front_door_house("storeroom"))
    meta, nav = scene.meta, scene.navgrid
    assert 50.0 < meta["free_area"] < 60.0  # both rooms less the storeroom, 0.3 m from walls
    assert _free(nav, (2.0, 4.0), (6.0, 2.0), (10.0, 2.0)) == [True, True, True]  # both rooms
    assert _free(nav, (9.75, 5.75)) == [False]  # the sealed storeroom: inside, not navigable
    assert _free(scene.occupancy, (9.75, 5.75)) == [True]
    assert meta["area"] == pytest.approx(HOUSE_AREA, abs=0.5)  # the building, not the bounding box
    assert meta["free_regions"] == 2 and "disconnected" in meta["warnings"][0]
    assert meta["outline"]["outer_doors_closed"] == 1


def test_hollow_column_keeps_the_house(tmp_path):
    """Before: 'navigable free space is 0.00 m^2 ... check --scale' (only the column's cavity was in)."""
    scene = _built(tmp_path, plans.front_door_house("column"))
    assert scene.meta["free_area"] > 65.0 and scene.meta["free_regions"] == 1
    assert not _free(scene.navgrid, (2.25, 5.75))[0]


def test_yard_is_outside_and_the_front_door_is_closed(tmp_path):
    """Before: with nothing enclosed, the yard was navigable, area was the bounding box and robots
    spawned outdoors."""
    scene = _built(tmp_path, plans.front_door_house(None, yard=True))
    meta, nav = scene.meta, scene.navgrid
    assert meta["bounds"][0][1] == pytest.approx(-3.2, abs=1e-3)  # the garden wall is in the mesh
    assert meta["area"] == pytest.approx(HOUSE_AREA, abs=0.5)
    assert _free(nav, (6.0, -1.5), (2.0, -2.0)) == [False, False]
    assert not scene.occupancy.is_free(np.array([[6.0, -1.5]]))[0]
    inside = lambda p: 0.2 < p[0] < 11.8 and 0.2 < p[1] < 7.8  # noqa: E731
    assert inside(meta["spawn"]["robot"]) and all(inside(h) for h in meta["spawn"]["humans"])
    # The front door is a collision box of the structure group in house.xml.
    doors = [b for b in scene.boxes if b["kind"] == "door"]
    assert len(doors) == 1
    (cx, cy, _), (hx, hy, hz) = doors[0]["pos"], doors[0]["size"]
    assert abs(cx - FRONT_DOOR[0]) < 0.05 and hx == pytest.approx(0.5, abs=0.03) and hy >= 0.02
    assert 0.0 <= cy - hy and cy + hy <= 0.21 and 2 * hz == pytest.approx(WALL_HEIGHT)  # in the wall
    geoms = ET.parse(scene.house_xml_path).getroot().iter("geom")
    door_geoms = [g for g in geoms if g.get("name", "").startswith("door_")]
    assert len(door_geoms) == 1 and door_geoms[0].get("group") == str(GROUP_STRUCTURE)
    outer = [d for d in meta["doors"] if d["kind"] == "outer"]
    assert len(outer) == 1 and outer[0]["center"][0] == pytest.approx(6.0, abs=0.05)


def test_courtyard_through_an_interior_door_is_inside(tmp_path):
    scene = _built(tmp_path, plans.courtyard_house("inside"))
    assert _free(scene.navgrid, (7.0, 6.0), (2.0, 2.0)) == [True, True]  # courtyard and a room
    assert scene.meta["area"] == pytest.approx(14 * 12, abs=0.5)
    assert scene.meta["outline"]["regions_reached_only_from_outside"] == 0


def test_courtyard_reached_only_from_the_street_is_outside(tmp_path):
    """A courtyard whose only way in is a passage from the street is outdoors: not navigable, not in
    the area, its passage left open; the house (front door closed) is kept."""
    scene = _built(tmp_path, plans.courtyard_house("outside"))
    meta, nav = scene.meta, scene.navgrid
    assert _free(nav, (7.0, 6.0), (12.0, 6.0)) == [False, False]  # courtyard, passage
    assert _free(nav, (2.0, 2.0), (12.0, 10.0)) == [True, True]
    assert meta["area"] == pytest.approx(14 * 12 - 5.6 * 3.6 - 1.0 * 4.2, abs=0.5)  # courtyard walls stay
    assert meta["outline"] == {
        **meta["outline"],
        "outer_doors_closed": 1,
        "regions_reached_only_from_outside": 1,
    }
    assert [b["pos"][0] < 5 for b in scene.boxes if b["kind"] == "door"] == [True]  # only the front door


def test_open_plan_without_enclosure_is_rejected(tmp_path):
    """A U of walls (one side fully open) encloses nothing: before, it built with the open air inside."""
    u = plans.wall_ring(0, 0, 10, 8).difference(plans.sbox(0.5, -1, 9.5, 1))
    path = tmp_path / "u.obj"
    plans.extrude(u).export(str(path))
    with pytest.raises(SceneError, match="enclose no interior"):
        build_scenes(tmp_path / "s", from_mesh=[path], workers=1, progress=False)


def test_episode_in_an_imported_house_starts_inside_and_the_robot_cannot_leave(tmp_path):
    """Before: a robot could drive out of the front door and leave the map (geodesic inf)."""
    from commnav.tasks.env import CommNavEnv
    from commnav.tasks.world import Episode

    scene = _built(tmp_path, plans.front_door_house(None, yard=True))
    env = CommNavEnv(split="import", scenes_root=scene.folder.parent, num_humans=2)
    try:
        for seed in range(3):
            _, info = env.reset(seed=seed)
            x, y, _ = env._task.world.robot_pose_tuple()
            assert 0.2 < x < 11.8 and 0.2 < y < 7.8 and math.isfinite(info["geodesic"])
        episode = Episode(
            episode_id="door-run",
            scene=scene.name,
            robot_start=(FRONT_DOOR[0], 1.2, -math.pi / 2),  # facing the front door, 1.1 m from it
            human_starts=[(2.0, 6.0, 0.0), (10.0, 6.0, 0.0)],
            target_index=0,
            ignore_robot=[True, True],
            human_seed=0,
        )
        env.reset(options={"episode": episode})
        lowest = math.inf
        for _ in range(60):  # full speed at the door for 6 s
            _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
            lowest = min(lowest, env._task.world.robot_pose_tuple()[1])
            assert math.isfinite(info["geodesic"])
            if terminated or truncated:
                break
        assert lowest > 0.2 + ROBOT_RADIUS - 0.05, f"robot reached y = {lowest:.2f} (door at y 0..0.2)"
    finally:
        env.close()


# --- up axis and units ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("case", "fix"),
    [
        ("y_up_obj", "--up-axis y"),
        ("z_up_glb", "--up-axis z"),
        ("feet_obj", "--scale 0.3048"),
        ("mm_stl", "--scale 0.001"),
    ],
)
def test_wrong_up_axis_or_units_name_the_fix(tmp_path, case, fix):
    """Before: a Y-up OBJ, a Z-up GLB and a plan in feet all built junk houses silently."""
    mesh = plans.front_door_house("storeroom", yard=False)
    ext = {"y_up_obj": "obj", "z_up_glb": "glb", "feet_obj": "obj", "mm_stl": "stl"}[case]
    if case == "y_up_obj":
        mesh.apply_transform(_Z_TO_Y_UP)
    elif case == "feet_obj":
        mesh.apply_scale(1 / 0.3048)
    elif case == "mm_stl":
        mesh.apply_scale(1000.0)
    path = tmp_path / f"plan.{ext}"
    mesh.export(str(path))  # the GLB holds the plan Z-up, against the glTF convention
    result = _cli_build(tmp_path / "s", path)
    assert result.exit_code == 2
    line = result.output.strip().splitlines()[-1]
    assert line.startswith("error: ") and fix in line, result.output
    fixed = _cli_build(tmp_path / "s", path, extra=fix.split())
    assert fixed.exit_code == 0, fixed.output
    assert json.loads((tmp_path / "s" / "import_plan" / "meta.json").read_text())["free_area"] > 50.0


# --- the same house in every format and unit --------------------------------------------------------
def test_same_geometry_any_format_or_unit_gives_the_same_house(tmp_path):
    """Before: the same plan as OBJ/PLY/GLB/STL or in mm/cm gave free areas 119.70 to 120.82 m^2."""
    base = plans.front_door_house("storeroom")
    base.apply_translation([0.0123, 0.0371, 0.0])  # off the grid, as real exports are
    variants = {"obj": (1.0, False), "ply": (1.0, False), "stl": (1.0, False), "glb": (1.0, True)}
    variants.update({"mm.obj": (1000.0, False), "cm.ply": (100.0, False)})
    hashes, grids = {}, {}
    for key, (factor, y_up) in variants.items():
        mesh = base.copy()
        mesh.apply_scale(factor)
        if y_up:
            mesh.apply_transform(_Z_TO_Y_UP)
        folder = tmp_path / key.replace(".", "_")
        folder.mkdir()
        path = folder / f"house.{key.split('.')[-1]}"
        mesh.export(str(path))
        out = folder / "scenes"
        build_scenes(out, from_mesh=[path], scale=1.0 / factor, workers=1, progress=False)
        house = out / "import_house"
        hashes[key] = json.loads((house / "meta.json").read_text())["content_hash"]
        grids[key] = (house / "navgrid.npy").read_bytes() + (house / "floorplan.obj").read_bytes()
    assert len(set(grids.values())) == 1, "grids or meshes differ between formats"
    assert len(set(hashes.values())) == 1, hashes


# --- inputs that are not plans ---------------------------------------------------------------------
def test_text_file_directory_and_slab_are_named(tmp_path):
    notes = tmp_path / "notes.obj"
    notes.write_text("my house: three rooms and a garden\n")
    slab = tmp_path / "slab.glb"
    mesh = plans.slab_with_table()
    mesh.apply_transform(_Z_TO_Y_UP)  # GLB is Y-up
    mesh.export(str(slab))
    folder = tmp_path / "plans.obj"
    folder.mkdir()
    cases = [
        (notes, "is not a mesh"),  # before: "empty (no triangles)"
        (tmp_path, "is a directory"),  # before: "not found"
        (folder, "is a directory"),
        (slab, "no walls"),  # before: built a wall-less house
    ]
    for path, fragment in cases:
        with pytest.raises(SceneError, match=fragment) as info:
            build_scenes(tmp_path / "s", from_mesh=[path], workers=1, progress=False)
        assert "\n" not in str(info.value)


# --- batches and the command line --------------------------------------------------------------------
def test_bad_mesh_in_a_batch_keeps_the_others_and_the_manifest(tmp_path):
    """Before: the run stopped at the bad mesh and, with one worker, left no manifest.json."""
    good_a, bad, good_b = tmp_path / "a.obj", tmp_path / "b.obj", tmp_path / "c.obj"
    plans.front_door_house(None).export(str(good_a))
    plans.slab_with_table().export(str(bad))
    plans.courtyard_house("inside").export(str(good_b))
    out = tmp_path / "scenes"
    with pytest.raises(SceneError, match=r"1 of 3 houses failed.*import_b.*no walls"):
        build_scenes(out, from_mesh=[good_a, bad, good_b], workers=1, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert [h["name"] for h in manifest["houses"]] == ["import_a", "import_c"]
    assert sorted(p.name for p in out.iterdir()) == ["import_a", "import_c", "manifest.json"]
    # A missing file is caught before anything is built.
    with pytest.raises(SceneError, match="not found"):
        build_scenes(tmp_path / "other", from_mesh=[good_a, tmp_path / "nope.obj"], workers=1, progress=False)
    assert not (tmp_path / "other" / "import_a").exists()


def test_cli_from_mesh_takes_several_paths_and_show_takes_scenes(tmp_path):
    """Before: `--from-mesh a.obj b.obj` failed ("unexpected extra argument"); `scenes show` only
    took --root."""
    a, b = tmp_path / "a.obj", tmp_path / "b.ply"
    plans.front_door_house(None).export(str(a))
    plans.courtyard_house("inside").export(str(b))
    out = tmp_path / "scenes"
    result = _cli_build(out, a, b)
    assert result.exit_code == 0, result.output
    assert sorted(h["name"] for h in json.loads((out / "manifest.json").read_text())["houses"]) == [
        "import_a",
        "import_b",
    ]
    runner = CliRunner()
    for flag in ("--scenes", "--root"):  # --root stays as a hidden alias
        shown = runner.invoke(app, ["scenes", "show", "import_a", flag, str(out)])
        assert shown.exit_code == 0, shown.output
        assert '"name": "import_a"' in shown.output
    missing = runner.invoke(app, ["scenes", "show", "import_zz", "--scenes", str(out)])
    assert missing.exit_code == 2 and missing.output.startswith("error: ")


# --- rooms and doors ---------------------------------------------------------------------------------
def test_rooms_and_doors_are_detected_on_imports(tmp_path):
    """Before: meta.json had empty rooms/doors lists for every import and the preview showed no door."""
    scene = _built(tmp_path, plans.front_door_house("storeroom"))
    rooms, doors = scene.meta["rooms"], scene.meta["doors"]
    assert len(rooms) == 3  # west room, east room, the sealed storeroom
    by_area = sorted(rooms, key=lambda r: r["area"])
    assert by_area[0]["navigable_fraction"] == 0.0 and by_area[0]["area"] == pytest.approx(4.1 * 4.1, abs=0.3)
    inner = [d for d in doors if d["kind"] == "door"]
    assert len(inner) == 1
    assert inner[0]["center"] == pytest.approx([4.0, 2.5], abs=0.06) and inner[0]["wall_axis"] == "y"
    assert inner[0]["width"] == pytest.approx(1.0, abs=0.06)
    # The preview draws it (door green across the partition's gap).
    from PIL import Image

    from commnav.scenes.preview import _COLORS

    image = np.asarray(Image.open(scene.folder / "preview.png").convert("RGB"))
    occ = scene.occupancy
    ppc = image.shape[1] // occ.shape[1]
    col = int((4.0 - occ.origin[0]) / occ.resolution * ppc)
    row = int((occ.shape[0] - (2.5 - occ.origin[1]) / occ.resolution) * ppc)
    assert tuple(image[row, col]) == _COLORS["door"]


@pytest.mark.parametrize(("seed", "extra"), [(1_000_005, 0), (0, 1)])
def test_detected_doors_match_a_generated_plan(tmp_path, seed, extra):
    """A generated house imported as a mesh: its doors (<= MAX_DOORWAY_WIDTH) are found where the
    generator put them; `extra` false doors allowed (house 0: a pinch beside its 5 m wide opening)."""
    from commnav.scenes.config import MAX_DOORWAY_WIDTH
    from commnav.scenes.generator import generate_floorplan

    plan = generate_floorplan(seed)
    truth = [d for d in plan.to_meta()["doors"] if d["width"] <= MAX_DOORWAY_WIDTH]
    scene = _built(tmp_path, plan.mesh())
    found = [d for d in scene.meta["doors"] if d["kind"] == "door"]
    assert len(truth) <= len(found) <= len(truth) + extra
    for door in truth:
        gaps = [math.dist(door["center"], f["center"]) for f in found]
        assert min(gaps) < 0.3, (door, found)


def test_patio_and_terrace_doors_keep_every_room(tmp_path):
    """Before: the 2.6 m patio and 2.0 m terrace doors were wider than a door (1.5 m), so the living
    room behind them was outdoors and the build exited 0, even with --strict (34 of 84 m^2 lost)."""
    import warnings

    from commnav.scenes.importer import SceneWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)
        scene = _built(tmp_path, plans.ground_floor(patio=2.6, terrace=2.0, front=0.9), extra=["--strict"])
    meta = scene.meta
    assert _free(scene.navgrid, *plans.GROUND_FLOOR_ROOMS.values()) == [True] * 5
    assert len(meta["rooms"]) == 5 and meta["area"] == pytest.approx(12 * 10, abs=1.0)
    outer = sorted((d for d in meta["doors"] if d["kind"] == "outer"), key=lambda d: d["width"])
    assert [d["width"] for d in outer] == pytest.approx([0.9, 2.0, 2.6], abs=0.06)
    assert meta["outline"]["outer_doors_closed"] == 3 and meta["warnings"] == []
    # Every outer door is a wall-height collision box: nothing drives out of the patio door.
    doors = [b for b in scene.boxes if b["kind"] == "door"]
    assert any(abs(b["pos"][0] - 3.3) < 0.05 and b["size"][0] == pytest.approx(1.3, abs=0.03) for b in doors)
    assert not scene.occupancy.is_free(np.array([[3.3, 0.15], [0.15, 2.5], [5.95, 9.85]])).any()


@pytest.mark.parametrize("angle", [15.0, 45.0])
def test_rotated_ground_floor_keeps_every_room(tmp_path, angle):
    """The same ground floor off the grid's axes (staircase walls, chords 11.25 degrees apart)."""
    mesh = plans.ground_floor()
    turn = trimesh.transformations.rotation_matrix(np.radians(angle), [0.0, 0.0, 1.0])
    mesh.apply_transform(turn)
    scene = _built(tmp_path, mesh, extra=["--strict"])
    rooms = np.array(list(plans.GROUND_FLOOR_ROOMS.values())) @ turn[:2, :2].T
    assert _free(scene.navgrid, *rooms) == [True] * 5
    assert scene.meta["outline"]["outer_doors_closed"] == 3


def test_floor_lost_through_a_too_wide_opening_warns_or_fails_strict(tmp_path):
    """A 4 m gap is wider than a door (3.2 m): the room behind it is left outdoors, with a warning
    naming the opening (centre, width) and the flag that closes it; --strict fails and writes nothing.
    Before: at most a vague "walled on most sides" warning, and --strict built the house."""
    path = tmp_path / "patio.obj"
    plans.patio_house(opening=4.0).export(str(path))
    out = tmp_path / "s"
    strict = _cli_build(out, path, extra=["--strict"])
    line = strict.output.strip().splitlines()[-1]
    assert strict.exit_code == 2 and line.startswith("error: "), strict.output
    assert "the 4.0 m opening at (9.0, 0.1)" in line and "--max-door-width 4.1" in line, line
    assert "(67%) is left outdoors" in line and "strict mode" in line
    assert not out.exists()
    loose = _cli_build(out, path)
    assert loose.exit_code == 0, loose.output
    meta = json.loads((out / "import_patio" / "meta.json").read_text())
    assert "the 4.0 m opening at (9.0, 0.1)" in meta["warnings"][0]
    assert meta["free_area"] < 30.0  # only the west room
    wider = _cli_build(out, path, extra=["--strict", "--max-door-width", "4.1"])
    assert wider.exit_code == 0, wider.output
    meta = json.loads((out / "import_patio" / "meta.json").read_text())
    assert meta["free_area"] > 65.0 and meta["warnings"] == [] and meta["source"]["max_door_width"] == 4.1
    # The old rule on a real ground floor: both wide doors are named.
    plan = tmp_path / "ground.obj"
    plans.ground_floor().export(str(plan))
    old_rule = _cli_build(tmp_path / "g", plan, extra=["--strict", "--max-door-width", "1.5"])
    line = old_rule.output.strip().splitlines()[-1]
    assert old_rule.exit_code == 2, old_rule.output
    assert "the 2.6 m opening at (3.3, 0.2) and the 2.0 m opening at (0.2, 2.5)" in line, line
    assert "--max-door-width 2.7" in line


def test_wall_cavity_is_not_a_room(tmp_path):
    """Before: the sealed 11.8 x 0.1 m void inside the thick north wall (1.18 m^2) was a room with 0
    navigable area."""
    scene = _built(tmp_path, plans.cavity_wall_house())
    rooms = scene.meta["rooms"]
    assert len(rooms) == 2 and min(r["area"] for r in rooms) > 40.0
    assert [d["rooms"] for d in scene.meta["doors"]] == [[0, 1]]


def test_doorway_ending_on_an_outer_wall_splits_the_rooms(tmp_path):
    """The 0.9 m doorway across a 1.2 m corridor, between a cross wall's end and the outer wall.
    Before: missed (the run beside it is 1.2 m, no longer than a door), so the corridor was one room."""
    scene = _built(tmp_path, plans.doorway_on_outer_wall())
    rooms, doors = scene.meta["rooms"], scene.meta["doors"]
    assert len(rooms) == 4  # two corridor halves, two rooms
    across = [d for d in doors if d["center"][1] < 1.2]
    assert len(across) == 1 and len(doors) == 3
    assert across[0]["width"] == pytest.approx(0.9, abs=0.06)
    assert across[0]["center"] == pytest.approx([6.05, 0.75], abs=0.06)


def test_failed_build_leaves_nothing_behind(tmp_path):
    """Before: a build whose only house failed left an empty --out folder."""
    slab = tmp_path / "slab.obj"
    plans.slab_with_table().export(str(slab))
    out = tmp_path / "new" / "scenes"
    result = _cli_build(out, slab)
    assert result.exit_code == 2 and "no walls" in result.output
    assert not (tmp_path / "new").exists()
    # A folder that was there before stays, with what was in it.
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine\n")
    assert _cli_build(tmp_path / "kept", slab).exit_code == 2
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["notes.txt"]


def test_l_shaped_house_notch_is_outdoors_without_a_warning(tmp_path):
    from commnav.scenes.importer import SceneWarning

    path = tmp_path / "ell.obj"
    plans.l_house().export(str(path))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)
        build_scenes(tmp_path / "s", from_mesh=[path], workers=1, progress=False)
    scene = load_scene(tmp_path / "s" / "import_ell")
    assert _free(scene.navgrid, (9.0, 7.5), (13.5, 5.0)) == [False, False]  # notch, strip by the wall
    assert _free(scene.navgrid, (3.0, 7.5), (9.0, 2.5)) == [True, True]
    assert scene.meta["area"] == pytest.approx(12 * 10 - 6 * 5, abs=0.5)


# --- furniture between the slices, floor slabs ---------------------------------------------------------
def _solid(x0, y0, x1, y1, z0, z1) -> trimesh.Trimesh:
    return plans.extrude(plans.sbox(x0, y0, x1, y1), height=z1 - z0, z0=z0)


def _table_and_bed() -> list[trimesh.Trimesh]:
    """A 1.2 x 0.8 m table (top 0.72-0.76 m on four 5 cm legs) in the west room, a 0.25 m bed in the east."""
    x0, y0, x1, y1 = 1.5, 5.0, 2.7, 5.8
    legs = [_solid(x, y, x + 0.05, y + 0.05, 0.0, 0.72) for x in (x0, x1 - 0.05) for y in (y0, y1 - 0.05)]
    return [_solid(x0, y0, x1, y1, 0.72, 0.76), *legs, _solid(9.0, 0.6, 11.0, 2.4, 0.0, 0.25)]


def _box_top_at(meta, x, y) -> float:
    tops = [
        b["pos"][2] + b["size"][2]
        for b in meta["boxes"]
        if abs(x - b["pos"][0]) <= b["size"][0] and abs(y - b["pos"][1]) <= b["size"][1]
    ]
    return max(tops, default=0.0)


def test_table_on_legs_and_low_bed_are_obstacles(tmp_path):
    """Before (review R1): slicing at 0.3/0.9/1.5 m saw only the table's legs (its top lies between the
    slices) and nothing of a 0.25 m bed: walkers went through both, and the depth camera saw four posts."""
    house = trimesh.util.concatenate([plans.front_door_house("storeroom", yard=False), *_table_and_bed()])
    scene = _built(tmp_path, house)
    assert _free(scene.occupancy, (2.1, 5.4), (10.0, 1.5)) == [False, False]
    assert _free(scene.navgrid, (2.1, 5.4), (10.0, 1.5)) == [False, False]
    assert _free(scene.occupancy, (2.1, 4.5), (10.0, 3.0)) == [True, True]  # beside them: floor
    assert _box_top_at(scene.meta, 2.1, 5.4) == pytest.approx(0.76, abs=0.02)  # a table-high block
    assert 0.2 < _box_top_at(scene.meta, 10.0, 1.5) < 0.35


@pytest.mark.parametrize("slab", [0.05, 0.3, 0.5])
def test_floor_slab_thickness_does_not_change_the_house(tmp_path, slab):
    """Before (review R2): heights counted from the mesh's lowest point, so a floor slab shifted every
    slice: a 0.5 m slab (or foundation) put the 0.3 m slice inside it and the house was rejected ("the
    walls enclose no interior"); a 0.1 m slab's top would read as furniture filling every room."""
    (tmp_path / "ref").mkdir()
    (tmp_path / "slab").mkdir()
    house = plans.front_door_house("storeroom", yard=False)
    ref = _built(tmp_path / "ref", house)
    scene = _built(
        tmp_path / "slab", trimesh.util.concatenate([house, _solid(0.0, 0.0, 12.0, 8.0, -slab, 0.0)])
    )
    assert np.array_equal(scene.occupancy.free, ref.occupancy.free)
    assert np.array_equal(scene.navgrid.free, ref.navgrid.free)
    assert scene.meta["boxes"] == ref.meta["boxes"]
