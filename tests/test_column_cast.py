"""depth_backend="column" (tasks/column_cast.py) against the reference `raycast` (mj_multiRay).

The contract is bit-identity: the same float32 depth bits, detector, per-human pixel counts and scan on
every image. Views are drawn to stress the cases where a 2.5D shortcut would go wrong: humans close
(their head spheres and capsule caps fill the view), partly hidden by walls, at the image edges,
robots pressed against walls and into corners, 2 and 3 humans, generated and imported houses, and
shapes the column culling does not cover natively (tilted boxes, cylinders, ellipsoids).
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import commnav.tasks  # noqa: F401
from commnav.scenes.config import HUMAN_RADIUS, ROBOT_RADIUS
from commnav.tasks.env import CommNavEnv
from commnav.tasks.sensors import ColumnDepth, RaycastDepth, make_depth_sensor
from tests import sensor_scene as ss


def _sensors(world):
    kw = dict(camera=world.camera_name, human_body_ids=world.human_body_ids, exclude_body=world.robot_body)
    return RaycastDepth(world.model, **kw), ColumnDepth(world.model, **kw)


def _place(world, robot, humans) -> None:
    """Teleport the robot (x, y, yaw) and the humans [(x, y, yaw)], then refresh poses and cameras."""
    m, d = world.model, world.data
    d.qpos[world.qpos_adr] = robot
    for k, (hx, hy, hyaw) in enumerate(humans):
        mid = world.human_mocap[k]
        d.mocap_pos[mid] = (hx, hy, 0.0)
        d.mocap_quat[mid] = (math.cos(hyaw / 2), 0.0, 0.0, math.sin(hyaw / 2))
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)


def _assert_same(ref, col, data, target) -> int:
    """Both sensors on the current state: identical images, counts and scans. Returns human pixels."""
    d0, t0 = ref(data, target_index=target)
    c0 = ref.last_pixel_counts
    d1, t1 = col(data, target_index=target)
    np.testing.assert_array_equal(d0.view(np.uint32), d1.view(np.uint32))
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_array_equal(c0, col.last_pixel_counts)
    s0, k0 = (a.copy() for a in ref.scan(data, target))
    s1, k1 = col.scan(data, target)
    np.testing.assert_array_equal(s0.view(np.uint32), s1.view(np.uint32))
    np.testing.assert_array_equal(k0, k1)
    np.testing.assert_array_equal(s1, d1.min(axis=0))
    np.testing.assert_array_equal(k1, t1.max(axis=0))
    return int((t0 > 0).sum())


def _random_views(world, scene, rng, n):
    """Yield after placing: random free poses, views aimed at a human (near, far, edge of the image),
    humans right in front of the lens, and the robot pressed against walls."""
    nav, occ = scene.navgrid, scene.occupancy
    free = nav.cell_to_world(np.argwhere(nav.free))
    # Cells where the robot's disc just fits (touching a wall): free in the occupancy grid and
    # within one cell of ROBOT_RADIUS from an obstacle.
    from scipy import ndimage

    clearance = ndimage.distance_transform_edt(occ.free) * occ.resolution
    tight = occ.cell_to_world(np.argwhere(np.abs(clearance - ROBOT_RADIUS) < occ.resolution))
    nh = world.num_humans
    half_fov = math.radians(45.0)
    for i in range(n):
        kind = i % 4
        if kind == 3 and len(tight):
            rx, ry = tight[rng.integers(len(tight))]
        else:
            rx, ry = free[rng.integers(len(free))]
        humans = []
        for _ in range(nh):
            hx, hy = free[rng.integers(len(free))]
            humans.append((hx, hy, rng.uniform(-np.pi, np.pi)))
        yaw = rng.uniform(-np.pi, np.pi)
        if kind in (1, 2):
            # aim at human 0, from close up (inside its radius + the robot's) to 5 m, on or off axis
            dist = rng.uniform(HUMAN_RADIUS + ROBOT_RADIUS - 0.1, 5.5) if kind == 1 else rng.uniform(0.5, 2.0)
            bearing = rng.uniform(-np.pi, np.pi)
            rx, ry = humans[0][0] - dist * math.cos(bearing), humans[0][1] - dist * math.sin(bearing)
            off = rng.uniform(-1.0, 1.0) * half_fov * (1.15 if kind == 2 else 0.5)  # edge: half out
            yaw = bearing + off
            if nh > 1 and kind == 2:  # a second human just behind the first: partly hidden
                humans[1] = (
                    humans[0][0] + 0.5 * math.cos(bearing),
                    humans[0][1] + 0.5 * math.sin(bearing),
                    0.0,
                )
        _place(world, (rx, ry, yaw), humans)
        yield


@pytest.fixture(scope="module")
def scenes_root(built_scenes_root):
    return built_scenes_root


@pytest.mark.parametrize("num_humans", [2, 3])
def test_bit_identical_to_raycast_on_generated_houses(scenes_root, num_humans):
    env = CommNavEnv(scenes_root=scenes_root, split="all", num_humans=num_humans)
    rng = np.random.default_rng(num_humans)
    human_px = images = 0
    for name in env._scene_names:
        env.reset(seed=0, options={"scene": name})
        world = env.world
        ref, col = _sensors(world)
        for _ in _random_views(world, env.task.scene, rng, 150):
            target = int(rng.integers(num_humans)) if rng.random() < 0.5 else None
            human_px += _assert_same(ref, col, world.data, target)
            images += 1
        # and along a real trajectory (the env's own sensor is the column caster: the default)
        assert isinstance(env.task.obs_builder.depth, ColumnDepth)
        for _ in range(60):
            obs, *_ = env.step(rng.uniform(-1, 1, 2))
            human_px += _assert_same(ref, col, world.data, world.episode.target_index)
            images += 1
    env.close()
    assert images >= 400 and human_px > 2000  # the views did look at people


def test_bit_identical_on_an_imported_house(tmp_path):
    """A floorplan mesh (walls, a doorway, a 24-sided round table, an L counter) through the builder."""
    from commnav.scenes.catalog import load_scene
    from commnav.tasks.bench import build_import_house

    root = tmp_path / "scenes"
    name = build_import_house(root)
    env = CommNavEnv(scenes_root=root, scene_names=[name], num_humans=3)
    env.reset(seed=0)
    world = env.world
    scene = load_scene(root / name)
    ref, col = _sensors(world)
    rng = np.random.default_rng(7)
    human_px = 0
    for _ in _random_views(world, scene, rng, 240):
        human_px += _assert_same(ref, col, world.data, int(rng.integers(3)))
    env.close()
    assert human_px > 1000


# --- the hand-built sensor scene: odd shapes ---------------------------------------------------------


def _odd_shapes_model(mesh_in_structure: bool = False) -> mujoco.MjModel:
    """The sensor test scene plus structure geoms the column culling has no footprint for: a box
    tilted about x, a cylinder, an ellipsoid, a capsule lying down, a sphere, a z-rotated box."""
    from commnav.scenes import config as scene_cfg

    spec = ss.build_sensor_spec()
    world = spec.worldbody
    g = scene_cfg.GROUP_STRUCTURE
    T = mujoco.mjtGeom
    q_tilt = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q_tilt, np.array([1.0, 0.3, 0.0]), 0.4)
    q_yaw = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q_yaw, np.array([0.0, 0.0, 1.0]), 0.7)
    q_lie = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q_lie, np.array([0.0, 1.0, 0.0]), np.pi / 2)
    for kind, pos, size, quat in (
        (T.mjGEOM_BOX, [2.4, 1.9, 0.6], [0.3, 0.2, 0.6], q_tilt),
        (T.mjGEOM_BOX, [2.6, -2.2, 0.5], [0.4, 0.15, 0.5], q_yaw),
        (T.mjGEOM_CYLINDER, [1.1, 1.2, 0.4], [0.25, 0.4, 0], [1, 0, 0, 0]),
        (T.mjGEOM_ELLIPSOID, [2.0, -0.4, 1.5], [0.2, 0.3, 0.15], q_tilt),
        (T.mjGEOM_CAPSULE, [1.6, 0.2, 0.3], [0.12, 0.5, 0], q_lie),
        (T.mjGEOM_SPHERE, [0.9, -0.7, 1.1], [0.15, 0, 0], [1, 0, 0, 0]),
    ):
        world.add_geom(type=kind, pos=pos, size=size, quat=quat, group=g, rgba=[0.5, 0.5, 0.5, 1])
    if mesh_in_structure:
        world.add_geom(name="bad_mesh", type=T.mjGEOM_MESH, meshname="floorplan", group=g, pos=[4, 4, 0])
    return spec.compile()


def test_bit_identical_with_shapes_outside_the_footprint_model():
    model = _odd_shapes_model()
    data = mujoco.MjData(model)
    ids = ss.human_body_ids(model)
    ref = RaycastDepth(model, human_body_ids=ids)
    col = make_depth_sensor("column", model, human_body_ids=ids)
    assert isinstance(col, ColumnDepth) and len(col._circ_gid) > 0
    rng = np.random.default_rng(3)
    for _ in range(300):
        ss.set_robot_pose(
            model, data, rng.uniform(-1.5, 1.0), rng.uniform(-2.0, 2.0), rng.uniform(-np.pi, np.pi)
        )
        _assert_same(ref, col, data, int(rng.integers(len(ids))))


def test_mesh_in_sensor_groups_and_tilted_camera_refused():
    with pytest.raises(ValueError, match="casts primitives only.*bad_mesh.*MESH.*depth_backend='raycast'"):
        ColumnDepth(_odd_shapes_model(mesh_in_structure=True), human_body_ids=[])
    model = ss.build_sensor_model()
    data = mujoco.MjData(model)
    col = ColumnDepth(model, human_body_ids=ss.human_body_ids(model))
    mujoco.mj_forward(model, data)
    col(data)  # level: fine
    cid = col.camera_id
    xmat = data.cam_xmat[cid].reshape(3, 3)
    pitch = np.array([[1, 0, 0], [0, math.cos(0.1), -math.sin(0.1)], [0, math.sin(0.1), math.cos(0.1)]])
    data.cam_xmat[cid] = (xmat @ pitch).ravel()  # pitched about the camera's x axis
    with pytest.raises(ValueError, match="needs a level camera.*depth_backend='raycast'"):
        col(data)


# --- scan observation ---------------------------------------------------------------------------------


def test_scan_obs_mode_spaces_and_env_checker(scenes_root):
    from gymnasium.utils.env_checker import check_env

    for obs_mode in ("scan", "scan+state", "depth+scan+state"):
        env = gym.make("CommNav-v0", scenes_root=str(scenes_root), split="all", obs_mode=obs_mode)
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        space = env.observation_space
        assert ("depth" in obs and "detector" in obs) == obs_mode.startswith("depth")
        assert space["scan_depth"].shape == (32,) and space["scan_detector"].dtype == np.uint8
        assert ("humans" in obs) == obs_mode.endswith("state")
        if obs_mode.startswith("depth"):  # the scan is the image's column min / max
            np.testing.assert_array_equal(obs["scan_depth"], obs["depth"][..., 0].min(axis=0))
            np.testing.assert_array_equal(obs["scan_detector"], obs["detector"][..., 0].max(axis=0))
        env.close()


def test_scan_agrees_across_backends_and_with_the_image(scenes_root):
    """The scan of every backend equals the min / max over the columns of the depth run's images."""
    kw = dict(scenes_root=str(scenes_root), split="all")
    depth_env = gym.make("CommNav-v0", obs_mode="depth", **kw)
    scan_envs = {
        b: gym.make("CommNav-v0", obs_mode="scan", depth_backend=b, **kw) for b in ("column", "raycast")
    }
    rng = np.random.default_rng(0)
    obs = depth_env.reset(seed=4)[0]
    scans = {b: e.reset(seed=4)[0] for b, e in scan_envs.items()}
    seen_target = seen_human = False
    for _ in range(300):
        for b, s in scans.items():
            np.testing.assert_array_equal(s["scan_depth"], obs["depth"][..., 0].min(axis=0), err_msg=b)
            np.testing.assert_array_equal(s["scan_detector"], obs["detector"][..., 0].max(axis=0), err_msg=b)
        seen_human |= bool((obs["detector"] == 1).any())
        seen_target |= bool((obs["detector"] == 2).any())
        action = rng.uniform(-1, 1, 2)
        obs, _, term, trunc, _ = depth_env.step(action)
        scans = {b: e.step(action)[0] for b, e in scan_envs.items()}
        if term or trunc:
            break
    for e in (depth_env, *scan_envs.values()):
        e.close()
    assert seen_human


# --- JIT cache -----------------------------------------------------------------------------------------


def test_compiled_caster_is_loaded_from_the_cache_in_a_new_process():
    """A second fresh process must load the compiled caster from numba's on-disk cache (cache=True),
    not recompile it (a recompile takes several seconds; a load a fraction of one). Wall time is not
    asserted: on a loaded machine it says nothing; numba's own hit/miss counters do."""
    code = textwrap.dedent(
        """
        import time
        t = time.perf_counter()
        from commnav.tasks.column_cast import cast_columns
        from commnav.tasks.sensors import warm_up_column_caster
        warm_up_column_caster()
        stats = cast_columns.stats
        print(time.perf_counter() - t, len(stats.cache_hits), len(stats.cache_misses))
        """
    )
    runs = [
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True) for _ in "ab"
    ]
    _, hits, misses = (float(v) for v in runs[1].stdout.split())
    assert hits >= 1 and misses == 0, runs[1].stdout


# --- commnav bench env pieces ----------------------------------------------------------------------------


def test_bench_worker_processes_run_and_a_dead_worker_is_an_error(scenes_root, monkeypatch):
    """The independent-process and memory probes of `commnav bench env` run in spawned workers: they
    must start (a positional-argument slip crashed every worker and the bench then waited forever)."""
    from commnav.tasks import bench

    rates = bench.time_independent(1, 3, "column", scenes_root, warmup=1, scene_names=["train_000"])
    assert len(rates) == 1 and rates[0] > 0
    rss = bench.rss_after_houses("column", scenes_root, steps=2, scene_names=["train_000", "test_000"])
    assert rss["houses"] == 2 and rss["rss_mb"] >= rss["rss_one_house_mb"] > 0
    with pytest.raises(RuntimeError, match="exited with code"):
        bench.time_independent(1, 3, "column", scenes_root / "nowhere", warmup=1)


def test_ray_vectors_kernel_and_numpy_fallback_agree():
    """The kernel's ray directions reproduce np.matmul's doubles where `matmul_matches_numpy` says so
    (numpy's BLAS kernel depends on the machine); either way the images equal raycast's."""
    from commnav.tasks import column_cast
    from commnav.tasks.sensors import camera_ray_directions

    dirs = camera_ray_directions(32, 24, 90.0)
    if column_cast.matmul_matches_numpy(dirs):
        mat, out = np.zeros(9), np.empty_like(dirs)
        mujoco.mju_axisAngle2Quat(q := np.zeros(4), np.array([0.3, -0.2, 1.0]), 2.1)
        mujoco.mju_quat2Mat(mat, q)
        column_cast.ray_vectors(dirs, mat, out)
        np.testing.assert_array_equal(out.view(np.uint64), (dirs @ mat.reshape(3, 3).T).view(np.uint64))
    model = ss.build_sensor_model()
    data = mujoco.MjData(model)
    ids = ss.human_body_ids(model)
    ref, kernel, fallback = (
        RaycastDepth(model, human_body_ids=ids),
        *(ColumnDepth(model, human_body_ids=ids) for _ in "ab"),
    )
    fallback._kernel_vec = False
    rng = np.random.default_rng(5)
    for _ in range(100):
        ss.set_robot_pose(
            model, data, rng.uniform(-1.5, 1.0), rng.uniform(-2.0, 2.0), rng.uniform(-np.pi, np.pi)
        )
        _assert_same(ref, kernel, data, None)
        _assert_same(ref, fallback, data, 1)
