"""The builder, the agents' MJCF and the catalogue: every default house, determinism, resuming, physics."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
from shapely.geometry import box as shapely_box

from commnav.scenes import agents
from commnav.scenes.builder import HOUSE_FILES, build_house, cover_rectangles
from commnav.scenes.catalog import SceneAsset, build_scenes, house_seed, list_scenes, load_scene, show_scene
from commnav.scenes.config import (
    DEFAULT_SPLIT_COUNTS,
    GROUP_FLOOR,
    GROUP_HUMAN,
    GROUP_ROBOT,
    GROUP_STRUCTURE,
    GROUP_VISUAL_MESH,
    HUMAN_RADIUS,
    MIN_AGENT_SEPARATION,
    MIN_ROBOT_TARGET_GEODESIC,
    MIN_ROOM_NAVIGABLE_FRACTION,
    PHYSICS_TIMESTEP,
    ROBOT_CAMERA_HEIGHT,
    ROBOT_RADIUS,
    SCENE_HUMANS,
    WALL_HEIGHT,
)
from commnav.scenes.importer import SceneError

DEFAULT_NAMES = [f"{s}_{i:03d}" for s in ("train", "test") for i in range(DEFAULT_SPLIT_COUNTS[s])]
#: The issue's budget for the default build with 2 workers on the 2-core machine.
DEFAULT_BUILD_BUDGET_S = 60.0


@pytest.fixture(scope="module")
def default_root(tmp_path_factory):
    """All default houses (32 train + 12 test), built once with 2 workers; also times the build."""
    root = tmp_path_factory.mktemp("default_scenes")
    start = time.perf_counter()
    manifest = build_scenes(root, workers=2, progress=False)
    elapsed = time.perf_counter() - start
    return root, manifest, elapsed


def _files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# --- the default splits ------------------------------------------------------------------------------
def test_default_build_layout_and_speed(default_root):
    root, manifest, elapsed = default_root
    assert elapsed < DEFAULT_BUILD_BUDGET_S, f"default build took {elapsed:.1f} s"
    names = [h["name"] for h in manifest["houses"]]
    assert names == sorted(DEFAULT_NAMES)
    assert sorted(manifest["built"]) == sorted(DEFAULT_NAMES) and manifest["skipped"] == []
    seeds = {h["split"]: set() for h in manifest["houses"]}
    for h in manifest["houses"]:
        split, index = h["name"].rsplit("_", 1)
        assert h["seed"] == house_seed(split, int(index)) and h["split"] == split
        seeds[split].add(h["seed"])
    assert not seeds["train"] & seeds["test"], "train and test share seeds"
    on_disk = json.loads((root / "manifest.json").read_text())
    assert "built" not in on_disk and on_disk["houses"] == manifest["houses"]
    assert list_scenes(root, "test") == [n for n in DEFAULT_NAMES if n.startswith("test")]
    assert len({h["content_hash"] for h in manifest["houses"]}) == len(DEFAULT_NAMES)


@pytest.mark.parametrize("name", DEFAULT_NAMES)
def test_default_house_is_sound(default_root, name):
    """Compiles, collides with boxes only, one free region, passable doorways, start constraint."""
    from commnav.scenes.geodesic import GeodesicService

    root = default_root[0]
    scene = load_scene(root / name)
    assert isinstance(scene, SceneAsset) and scene.name == name
    for f in HOUSE_FILES:
        assert (scene.folder / f).is_file()
    house = mujoco.MjModel.from_xml_path(str(scene.house_xml_path))
    model = mujoco.MjModel.from_xml_path(str(scene.xml_path))
    assert model.opt.timestep == pytest.approx(PHYSICS_TIMESTEP)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert house.ngeom == 2 + len(scene.boxes)  # floor + boxes + visual mesh
    _check_geoms(model, scene)
    # Furniture boxes stand exactly on the generated pieces, at each piece's own height.
    pieces = scene.meta["furniture"]
    for b in (b for b in scene.boxes if b["kind"] == "furniture"):
        x, y, _ = b["pos"]
        under = [p for p in pieces if p["rect"][0] < x < p["rect"][2] and p["rect"][1] < y < p["rect"][3]]
        assert len(under) == 1 and 2 * b["size"][2] == pytest.approx(under[0]["height"], abs=1e-3), (name, b)
    assert len(pieces) <= scene.meta["counts"]["furniture"]

    nav = scene.navgrid
    assert nav.num_components() == 1 and scene.meta["free_regions"] == 1
    assert all(r["navigable_fraction"] >= MIN_ROOM_NAVIGABLE_FRACTION for r in scene.meta["rooms"])
    for door in scene.meta["doors"]:
        c = np.array(door["center"])
        across = np.array([0.0, 0.6]) if door["wall_axis"] == "x" else np.array([0.6, 0.0])
        assert nav.segment_free(c - across, c + across), f"{name}: a human cannot pass door {door}"

    spawn = scene.spawn
    robot = np.array(spawn["robot"][:2])
    humans = np.array(spawn["humans"])
    assert len(humans) >= SCENE_HUMANS
    points = np.vstack([robot, humans])
    assert nav.is_free(points).all()
    gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.eye(len(points)) * 1e9
    assert gaps.min() >= MIN_AGENT_SEPARATION
    # Start constraint: some navigable target start lies >= 5 m (geodesic) from the robot spawn.
    free_cells = np.argwhere(nav.free)
    cells = nav.cell_to_world(free_cells[:: max(1, len(free_cells) // 400)])  # ~400 candidate starts
    field = GeodesicService(nav).distances_from(robot)
    far = field.at(cells)
    assert np.isfinite(far).all(), f"{name}: navigable cells unreachable from the spawn"
    assert far.max() >= MIN_ROBOT_TARGET_GEODESIC, f"{name}: no start {MIN_ROBOT_TARGET_GEODESIC} m away"


def _check_geoms(model: mujoco.MjModel, scene: SceneAsset) -> None:
    human_bodies = {model.body(f"human_{k}").id for k in range(SCENE_HUMANS)}
    robot_body = model.body("robot").id
    assert all(model.body_mocapid[b] >= 0 for b in human_bodies)
    for g in range(model.ngeom):
        name, group, gtype = model.geom(g).name, model.geom_group[g], model.geom_type[g]
        collides = model.geom_contype[g] or model.geom_conaffinity[g]
        body = model.geom_bodyid[g]
        if body == robot_body:
            assert group == GROUP_ROBOT
        elif body in human_bodies:
            assert group == GROUP_HUMAN
        elif name == "floor":
            assert group == GROUP_FLOOR and gtype == mujoco.mjtGeom.mjGEOM_PLANE
        elif name == "floorplan_visual":
            assert group == GROUP_VISUAL_MESH and gtype == mujoco.mjtGeom.mjGEOM_MESH and not collides
        else:  # structure: boxes only, full-height walls
            assert group == GROUP_STRUCTURE and gtype == mujoco.mjtGeom.mjGEOM_BOX and collides, name
            assert name.startswith(("wall_", "furniture_")), name
            if name.startswith("wall_"):
                assert model.geom_size[g][2] * 2 == pytest.approx(WALL_HEIGHT)
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            assert not collides, "mesh geoms collide as their convex hull: visual only"
    for joint in agents.ROBOT_JOINTS:
        assert model.joint(joint).bodyid[0] == robot_body
    for act in agents.ROBOT_ACTUATORS:
        assert model.actuator(act).id >= 0
    assert model.camera(agents.ROBOT_CAMERA).bodyid[0] == robot_body


# --- determinism and resuming ------------------------------------------------------------------------
def test_two_builds_are_byte_identical(tmp_path):
    a = build_scenes(tmp_path / "a", split="train", count=3, seed=5, workers=1, progress=False)
    b = build_scenes(tmp_path / "b", split="train", count=3, seed=5, workers=2, progress=False)
    assert [h["content_hash"] for h in a["houses"]] == [h["content_hash"] for h in b["houses"]]
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    c = build_scenes(tmp_path / "c", split="train", count=1, seed=6, workers=1, progress=False)
    assert c["houses"][0]["content_hash"] != a["houses"][0]["content_hash"]


def test_build_resumes_and_repairs(built_scenes_root, tmp_path):
    root = tmp_path / "scenes"
    shutil.copytree(built_scenes_root, root)
    again = build_scenes(root, split="all", count=1, workers=1, progress=False)
    assert again["built"] == [] and again["skipped"] == ["test_000", "train_000"]
    reference = _files(root / "train_000")
    (root / "train_000" / "navgrid.npy").write_bytes(b"damaged")
    shutil.rmtree(root / "test_000")
    repaired = build_scenes(root, split="all", count=1, workers=1, progress=False)
    assert repaired["built"] == ["test_000", "train_000"]
    assert _files(root / "train_000") == reference
    forced = build_scenes(root, split="train", count=1, force=True, workers=1, progress=False)
    assert forced["built"] == ["train_000"]
    assert [h["name"] for h in forced["houses"]] == ["test_000", "train_000"]  # other splits stay listed
    assert not [p for p in root.iterdir() if p.name.startswith(".")], "temp folders left behind"


def test_bad_arguments_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown split"):
        build_scenes(tmp_path, split="holdout", progress=False)
    with pytest.raises(ValueError, match="workers"):
        build_scenes(tmp_path, workers=-1, progress=False)
    with pytest.raises(SceneError, match="missing: run `commnav scenes build`"):
        load_scene(tmp_path / "nope")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text("{")
    with pytest.raises(SceneError, match="incomplete|corrupt"):
        load_scene(broken)


def test_show_scene_and_preview(built_scenes_root):
    meta, png = show_scene("train_000", built_scenes_root)
    assert meta["name"] == "train_000" and png.is_file()
    from PIL import Image

    image = Image.open(png)
    assert image.format == "PNG" and image.width >= 200
    pixels = np.asarray(image.convert("RGB"))
    assert (pixels == (40, 170, 80)).all(axis=-1).any(), "doors are marked"
    assert (pixels == (38, 38, 44)).all(axis=-1).sum() > 1000, "walls are drawn"
    from commnav.scenes.preview import render_topdown_state

    scene = load_scene(built_scenes_root / "train_000")
    rgb = render_topdown_state(
        scene, np.array([*scene.spawn["robot"][:2], 0.5]), np.array(scene.spawn["humans"]), 0
    )
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3


# --- box cover -----------------------------------------------------------------------------------------
def test_cover_rectangles_covers_exactly():
    rng = np.random.default_rng(0)
    mask = np.zeros((40, 50), dtype=bool)
    for _ in range(12):
        r, c = rng.integers(0, 35), rng.integers(0, 45)
        mask[r : r + rng.integers(1, 6), c : c + rng.integers(1, 6)] = True
    covered = np.zeros_like(mask)
    rects = cover_rectangles(mask)
    for r0, c0, r1, c1 in rects:
        assert mask[r0:r1, c0:c1].all()
        covered[r0:r1, c0:c1] = True
    assert np.array_equal(covered, mask)
    assert len(rects) < mask.sum() / 3


# --- agents and physics ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def square_room(tmp_path_factory):
    """A 6 m x 5 m single room (outside faces), built by the same builder."""
    ring = shapely_box(0, 0, 6, 5).difference(shapely_box(0.15, 0.15, 5.85, 4.85))
    mesh = trimesh.creation.extrude_polygon(ring, WALL_HEIGHT)
    folder = tmp_path_factory.mktemp("room") / "room"
    build_house(mesh, folder, name="room", split="test")
    return folder


def _drive(folder: Path, ctrl, seconds: float, human_xy=None):
    model = mujoco.MjModel.from_xml_path(str(folder / "scene.xml"))
    data = mujoco.MjData(model)
    data.mocap_pos[:, 2] = -10.0  # humans out of the way (below the floor) unless placed
    if human_xy is not None:
        data.mocap_pos[0] = [*human_xy, 0.0]
    acts = [model.actuator(a).id for a in agents.ROBOT_ACTUATORS]
    data.ctrl[acts] = ctrl
    qadr = [model.joint(j).qposadr[0] for j in agents.ROBOT_JOINTS]
    traj = []
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
        traj.append(data.qpos[qadr].copy())
    return model, data, np.array(traj)


def test_robot_stops_at_wall_and_slides(square_room):
    meta = json.loads((square_room / "meta.json").read_text())
    x0, y0, _ = meta["spawn"]["robot"]
    _, _, traj = _drive(square_room, [0.8, 0.0, 0.0], 8.0)
    assert traj[0, 0] == pytest.approx(x0, abs=0.05) and traj[0, 1] == pytest.approx(y0, abs=1e-6)
    stop = 5.85 - ROBOT_RADIUS
    assert traj[:, 0].max() <= stop + 0.01, "robot went into the wall"
    assert traj[-1, 0] == pytest.approx(stop, abs=0.01), "robot did not reach the wall"
    assert np.all(np.isfinite(traj))
    # Diagonal push: pinned at the x wall, it keeps sliding along it in y (frictionless contact).
    _, _, diag = _drive(square_room, [0.8, 0.3, 0.0], 12.0)
    hit = int(np.argmax(diag[:, 0] >= stop - 0.01))
    assert hit > 0 and diag[hit, 1] < 4.85 - ROBOT_RADIUS - 0.3
    assert diag[-1, 1] == pytest.approx(4.85 - ROBOT_RADIUS, abs=0.01) and diag[-1, 0] == pytest.approx(
        stop, abs=0.01
    )
    assert abs(diag[-1, 2]) < 1e-3, "wall contact should not spin the robot"


def test_robot_collides_with_a_human(square_room):
    meta = json.loads((square_room / "meta.json").read_text())
    x0, y0, _ = meta["spawn"]["robot"]
    model, data, traj = _drive(square_room, [0.6, 0.0, 0.0], 5.0, human_xy=(x0 + 1.5, y0))
    assert traj[-1, 0] == pytest.approx(x0 + 1.5 - HUMAN_RADIUS - ROBOT_RADIUS, abs=0.01)
    human = model.body("human_0").id
    touching = {model.geom_bodyid[g] for c in data.contact[: data.ncon] for g in c.geom}
    assert human in touching and data.mocap_pos[0][0] == pytest.approx(x0 + 1.5)  # mocap: not pushed


def test_robot_urdf_and_camera():
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(agents.ROBOT_URDF_PATH), load_meshes=False)
    assert urdf.validate() and {"base_link", "mast_link", "camera_link"} <= set(urdf.link_map)
    desc = agents.load_robot_description()
    assert desc.camera_pos[2] == pytest.approx(ROBOT_CAMERA_HEIGHT) and desc.mass > 0
    model = mujoco.MjModel.from_xml_string(agents.robot_mjcf_xml())
    data = mujoco.MjData(model)
    for yaw, look in ((0.0, [1, 0, 0]), (np.pi / 2, [0, 1, 0])):
        data.qpos[model.joint("robot_yaw").qposadr[0]] = yaw
        mujoco.mj_forward(model, data)
        cam = model.camera(agents.ROBOT_CAMERA).id
        forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
        assert np.allclose(forward, look, atol=1e-9)
        assert data.cam_xpos[cam][2] == pytest.approx(ROBOT_CAMERA_HEIGHT)


def test_urdf_disagreeing_with_config_is_rejected(tmp_path):
    text = agents.ROBOT_URDF_PATH.read_text().replace(
        '<cylinder radius="0.25" length="0.4"/>', '<cylinder radius="0.3" length="0.4"/>'
    )
    bad = tmp_path / "robot.urdf"
    bad.write_text(text)
    with pytest.raises(ValueError, match="ROBOT_RADIUS"):
        agents.load_robot_description(bad)


def test_dm_control_loads_the_models(built_scenes_root):
    from dm_control import mjcf

    arena = mjcf.from_path(str(built_scenes_root / "train_000" / "house.xml"))
    robot = mjcf.from_xml_string(agents.robot_mjcf_xml())
    human = mjcf.from_xml_string(agents.humanoid_mjcf_xml(1))
    assert [b.name for b in robot.worldbody.body] == ["robot"]
    assert [b.name for b in human.worldbody.body] == ["human_1"]
    arena.attach(robot)
    physics = mjcf.Physics.from_mjcf_model(arena)
    physics.step()
    assert physics.model.nu == 3
