"""Tests for tasks/sensors.py on the hand-built scene in tests/sensor_scene.py.

MUJOCO_GL must be set before mujoco is first imported in the process (mujoco picks its GL platform
at import), hence the setdefault above the imports; `GLDepth` also falls back to EGL by itself when
MUJOCO_GL is unset and there is no display. GL tests skip (with the reason) only if no GL context
can be created.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import threading  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from commnav.scenes import config as scene_cfg  # noqa: E402
from commnav.tasks.config import TaskConfig  # noqa: E402
from commnav.tasks.sensors import (  # noqa: E402
    GLDepth,
    GLUnavailableError,
    RaycastDepth,
    camera_ray_directions,
    default_human_body_ids,
    line_of_sight,
    make_depth_sensor,
    vertical_fov_deg,
    visible_humans,
)
from tests import sensor_scene as ss  # noqa: E402

CFG = TaskConfig()
R = CFG.depth_max_range
W, H = CFG.depth_width, CFG.depth_height
# Backend agreement tolerances. Depth: GL tessellates capsules/spheres (chord error ~2 mm) and the
# two disagree only on silhouette pixels where one hits a human and the other the wall behind it
# (a few pixels of ~0.2 each), so the mean stays ~1e-3; 0.02 leaves room for other GL drivers.
# Detector: only silhouette pixels can differ (about 1 of 60 per human at 32x24), so IoU > 0.9.
MAD_TOL = 0.02
IOU_TOL = 0.9
# A 24-bit reversed-Z buffer resolves plane depth to ~0.2 mm at 5 m; 1e-3 normalised = 5 mm.
GL_DEPTH_TOL = 1e-3


@pytest.fixture(scope="module")
def model():
    return ss.build_sensor_model()


@pytest.fixture()
def data(model):
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    return d


@pytest.fixture(scope="module")
def gl_available(model):
    try:
        GLDepth(model, width=4, height=3).close()
    except GLUnavailableError as err:
        pytest.skip(f"no OpenGL context: {err}")
    return True


@pytest.fixture(params=["column", "raycast", "gl"])
def make(request, model):
    """make(**kwargs) -> sensor of the parametrised backend (GL instances closed afterwards)."""
    if request.param == "gl":
        request.getfixturevalue("gl_available")
    made = []

    def _make(**kwargs):
        kwargs.setdefault("human_body_ids", ss.human_body_ids(model))
        s = make_depth_sensor(request.param, model, **kwargs)
        made.append(s)
        return s

    yield _make
    for s in made:
        if isinstance(s, GLDepth):
            s.close()


def _floor_depth(row: int, height: int = H, width: int = W, hfov: float = CFG.depth_hfov_deg) -> float:
    """Plane depth of the floor seen by image row `row` from ROBOT_CAMERA_HEIGHT (level camera)."""
    tan_v = np.tan(np.radians(vertical_fov_deg(width, height, hfov)) / 2)
    v = (1 - 2 * (row + 0.5) / height) * tan_v
    return scene_cfg.ROBOT_CAMERA_HEIGHT / -v


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return 1.0 if union == 0 else float((a & b).sum() / union)


# --- intrinsics ----------------------------------------------------------------------------------


def test_ray_directions_follow_hfov_and_square_pixels():
    dirs = camera_ray_directions(W, H, 90.0).reshape(H, W, 3)
    assert np.allclose(np.linalg.norm(dirs, axis=2), 1.0)
    assert np.all(dirs[..., 2] < 0)  # MuJoCo cameras look along -z
    # left/right edges at +-45 deg minus half a pixel, top row looks up (+y), left column left (-x)
    half_pixel = np.tan(np.radians(45.0)) * (1 - 1 / W)
    row = H // 2
    assert dirs[row, 0, 0] / -dirs[row, 0, 2] == pytest.approx(-half_pixel)
    assert dirs[row, -1, 0] / -dirs[row, -1, 2] == pytest.approx(half_pixel)
    assert dirs[0, W // 2, 1] > 0 > dirs[-1, W // 2, 1]
    # square pixels: equal angular pitch in tangent space along both axes
    du = np.diff(dirs[row, :, 0] / -dirs[row, :, 2])
    dv = -np.diff(dirs[:, 0, 1] / -dirs[:, 0, 2])
    assert np.allclose(du, du[0]) and np.allclose(dv, du[0])
    assert vertical_fov_deg(W, H, 90.0) == pytest.approx(np.degrees(2 * np.arctan(0.75)))


def test_bad_arguments_raise_clear_errors(model):
    with pytest.raises(ValueError, match="camera 'nope' not in the model"):
        RaycastDepth(model, camera="nope")
    with pytest.raises(ValueError, match="hfov_deg"):
        RaycastDepth(model, hfov_deg=180.0)
    with pytest.raises(ValueError, match="max_range"):
        RaycastDepth(model, max_range=0.0)
    with pytest.raises(ValueError, match="unknown depth backend 'lidar'"):
        make_depth_sensor("lidar", model)


# --- geometry: both backends ------------------------------------------------------------------------


def test_wall_plane_depth_centre_and_edges(make, data):
    sensor = make()
    depth, _ = sensor(data)
    tol = 1e-6 if isinstance(sensor, RaycastDepth) else GL_DEPTH_TOL
    row = H // 2
    # wall_0 is fronto-parallel: plane depth is WALL_X at the centre and at the left edge (where the
    # Euclidean ray length is ~1.4x larger); the right edge sees the occluder's face at OCCLUDER_X.
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert depth[row, W // 2] == pytest.approx(ss.WALL_X / R, abs=tol)
    assert depth[row, 0] == pytest.approx(ss.WALL_X / R, abs=tol)
    assert depth[row, W - 1] == pytest.approx(ss.OCCLUDER_X / R, abs=tol)
    assert depth[H - 1, W // 2] == pytest.approx(_floor_depth(H - 1) / R, abs=tol)


def test_misses_and_out_of_range_are_one(make, model, data):
    sensor = make()
    depth, det = sensor(data)
    assert np.all(depth[0, : W // 2] == 1.0)  # above wall_0 (no ceiling): sky
    assert np.all((depth >= 0) & (depth <= 1))
    # Facing -x there is only floor; far floor beyond max_range reads exactly 1 and near floor below.
    ss.set_robot_pose(model, data, 0.0, 0.0, np.pi)
    depth, det = sensor(data)
    assert np.all(depth[: H // 2] == 1.0)
    assert depth[H - 1, W // 2] == pytest.approx(_floor_depth(H - 1) / R, abs=GL_DEPTH_TOL)
    assert not det.any()


def test_floor_far_from_its_centre_is_seen(make, model, data):
    # The floor plane's centre is ~9 m away, past the ray cutoff; planes have bounding radius 0, so a
    # cutoff cull by bounding sphere would drop the floor (MuJoCo 4.0.1 exempts planes: guard it).
    sensor = make()
    ss.set_robot_pose(model, data, -9.0, 0.0, 0.0)
    depth, _ = sensor(data)
    assert depth[H - 1, W // 2] == pytest.approx(_floor_depth(H - 1) / R, abs=GL_DEPTH_TOL)


def test_visual_mesh_and_robot_geoms_are_ignored(make, model, data):
    # The visual mesh and the robot's visor both sit on the optical axis: a ray over all groups hits
    # them, so the sensor only reads the wall behind if it skips their groups.
    hit = np.empty(1, dtype=np.int32)
    eye, axis = data.cam_xpos[0].copy(), np.array([1.0, 0.0, 0.0])
    mujoco.mj_ray(model, data, eye, axis, None, 1, -1, hit)
    assert model.geom_group[hit[0]] == scene_cfg.GROUP_ROBOT  # the mast / visor
    no_robot = np.ones(mujoco.mjNGROUP, dtype=np.uint8)
    no_robot[scene_cfg.GROUP_ROBOT] = 0
    mujoco.mj_ray(model, data, eye, axis, no_robot, 1, -1, hit)
    assert model.geom(int(hit[0])).name == "mesh_0"
    sensor = make()
    depth, _ = sensor(data)
    assert depth[H // 2, W // 2] == pytest.approx(ss.WALL_X / R, abs=GL_DEPTH_TOL)
    assert depth.min() > (ss.MESH_X + 0.2) / R  # nothing nearer than the humans / occluder


def test_detector_marks_humans_and_target_only_when_given(make, data):
    sensor = make()
    _, det = sensor(data)
    assert set(np.unique(det)) == {0, 1}
    counts = sensor.last_pixel_counts
    assert counts[0] > 20 and counts[1] > 20 and counts[2] == 0  # human 2 is behind the occluder
    assert (det == 1).sum() == counts.sum()
    assert sensor.last_visible_humans.tolist() == [True, True, False]
    _, det_t = sensor(data, target_index=1)
    assert set(np.unique(det_t)) == {0, 1, 2}
    assert (det_t == 2).sum() == sensor.last_pixel_counts[1]
    assert np.array_equal(det_t > 0, det > 0)
    # the target is the left human (human 1 is at +y, i.e. image left of human 0)
    cols_target = np.flatnonzero((det_t == 2).any(axis=0))
    cols_other = np.flatnonzero((det_t == 1).any(axis=0))
    assert cols_target.max() < cols_other.min() + 2
    with pytest.raises(ValueError, match="target_index 3 out of range"):
        sensor(data, target_index=3)


def test_humans_beyond_range_not_detected(make, data):
    # Nearest plane depths: human 0 ~1.7 m, human 1 ~1.9 m; with a 1.8 m range only human 0 shows.
    sensor = make(max_range=1.8)
    depth, det = sensor(data)
    counts = sensor.last_pixel_counts
    assert counts[0] > 0 and counts[1] == 0
    assert np.all(depth[det > 0] < 1.0)
    assert depth[H // 2, 0] == 1.0 and depth[H // 2, W // 2] == 1.0  # wall_0 (3 m) is out of range too


def test_out_arrays_are_filled_in_place(make, data):
    sensor = make()
    depth = np.full((H, W), -5.0, dtype=np.float32)
    det = np.full((H, W), 9, dtype=np.uint8)
    d2, det2 = sensor(data, depth_out=depth, detector_out=det)
    assert d2 is depth and det2 is det
    ref_d, ref_det = sensor(data)
    assert np.array_equal(depth, ref_d) and np.array_equal(det, ref_det)
    with pytest.raises(ValueError, match="depth_out must be a C-contiguous float32"):
        sensor(data, depth_out=np.zeros((H, W), dtype=np.float64))


# --- raycast-specific ----------------------------------------------------------------------------------


def test_human_behind_wall_not_visible_until_it_steps_out(model, data):
    ids = ss.human_body_ids(model)
    sensor = RaycastDepth(model, human_body_ids=ids)
    robot = model.body("robot").id
    eye = data.cam_xpos[0].copy()

    def torso(k):
        return data.xpos[ids[k]] + np.array([0, 0, scene_cfg.HUMAN_TORSO_HEIGHT])

    sensor(data)
    aim = np.array([torso(k) for k in range(3)])
    assert sensor.last_visible_humans.tolist() == [True, True, False]
    assert visible_humans(model, data, eye, 0.0, aim, exclude_body=robot).tolist() == [True, True, False]
    assert not line_of_sight(model, data, eye, torso(2))
    ss.set_human_xy(model, data, 2, 1.0, -0.6)  # in front of the occluder
    sensor(data)
    ground_xy = data.xpos[ids][:, :2].copy()  # (N, 2): aimed at HUMAN_TORSO_HEIGHT
    assert sensor.last_visible_humans.tolist() == [True, True, True]
    assert visible_humans(model, data, eye, 0.0, ground_xy, exclude_body=robot).tolist() == [True, True, True]
    assert line_of_sight(model, data, eye, torso(2))


def test_multiray_matches_single_rays(model, data):
    # Guards MuJoCo's multiRay culling (bounding spheres / angles / cutoff) against the plain scan.
    sensor = RaycastDepth(model, width=16, height=12)
    ss.set_robot_pose(model, data, 0.3, -0.2, 0.35)
    geomid, dist = (a.copy() for a in sensor.cast(data))
    vec = sensor._vec
    one = np.empty(1, dtype=np.int32)
    mask = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
    mask[[scene_cfg.GROUP_FLOOR, scene_cfg.GROUP_STRUCTURE, scene_cfg.GROUP_HUMAN]] = 1
    for i in range(len(geomid)):
        x = mujoco.mj_ray(model, data, data.cam_xpos[0], vec[i], mask, 1, sensor.exclude_body, one)
        # beyond the range cutoff multiRay may cull; closer hits must agree exactly
        if x < 0 or x * sensor._cos[i] <= R:
            assert one[0] == geomid[i] and x == pytest.approx(dist[i])


def test_deterministic_and_thread_safe_with_separate_data(model):
    sensors = [RaycastDepth(model, width=32, height=24) for _ in range(2)]
    datas = [mujoco.MjData(model) for _ in range(2)]
    for k, d in enumerate(datas):
        ss.set_robot_pose(model, d, 0.1 * k, 0.0, 0.2 * k)
    ref = [tuple(a.copy() for a in s(d)) for s, d in zip(sensors, datas, strict=True)]
    results: list[list] = [[], []]

    def work(k):
        for _ in range(50):
            results[k].append(sensors[k](datas[k]))

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(2):
        for depth, det in results[k]:
            assert np.array_equal(depth, ref[k][0]) and np.array_equal(det, ref[k][1])


# --- visibility helpers ----------------------------------------------------------------------------


def test_visible_humans_range_fov_and_occlusion_by_humans(model, data):
    ids = ss.human_body_ids(model)
    robot = model.body("robot").id
    eye = data.cam_xpos[0].copy()
    xy = data.xpos[ids][:, :2].copy()
    assert not visible_humans(model, data, eye, np.pi, xy, exclude_body=robot).any()
    assert not visible_humans(model, data, eye, 0.0, xy, max_range=1.5, exclude_body=robot).any()
    assert visible_humans(model, data, eye, 0.0, xy, hfov_deg=360 - 1e-9, exclude_body=robot)[:2].all()
    # aiming above a human's head sees nothing of it (the ray must hit that human's own geoms)
    high = np.concatenate([xy, np.full((3, 1), scene_cfg.HUMAN_HEIGHT + 0.3)], axis=1)
    assert not visible_humans(model, data, eye, 0.0, high, exclude_body=robot).any()
    # human 1 directly behind human 0 on the same bearing: the ray hits human 0 first
    x0, y0 = ss.HUMAN_XY[0]
    ss.set_human_xy(model, data, 1, 1.4 * x0, 1.4 * y0)
    xy = data.xpos[ids][:, :2].copy()
    assert visible_humans(model, data, eye, 0.0, xy, exclude_body=robot).tolist() == [True, False, False]
    with pytest.raises(ValueError, match=r"human_positions must be \(N, 2\) or \(N, 3\)"):
        visible_humans(model, data, eye, 0.0, xy[0], exclude_body=robot)


def test_default_human_ids_accept_pymjcf_attachment_frames():
    spec = mujoco.MjSpec()
    for k in range(2):
        frame = spec.worldbody.add_body(name=f"human_{k}/", mocap=True)
        frame.add_body(name=f"human_{k}/human_{k}").add_geom(size=[0.1, 0, 0], group=scene_cfg.GROUP_HUMAN)
    m = spec.compile()
    assert default_human_body_ids(m) == [m.body("human_0/").id, m.body("human_1/").id]


def test_line_of_sight_walls_only_or_everything(model, data):
    ids = ss.human_body_ids(model)
    a = np.array([0.0, 0.0, 1.0])
    assert not line_of_sight(model, data, a, np.array([5.0, 0.0, 1.0]))  # through wall_0
    assert line_of_sight(model, data, a, np.array([-5.0, 0.0, 1.0]))  # open floor behind the robot
    assert line_of_sight(model, data, a, a)
    through_human = data.xpos[ids[0]] * np.array([1.3, 1.3, 0.0]) + np.array([0, 0, 1.0])
    assert line_of_sight(model, data, a, through_human)  # humans are not walls
    assert not line_of_sight(model, data, a, through_human, structure_only=False)


# --- GL backend ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(32, 24), (64, 48)])
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (0.4, 0.3, 0.5), (0.2, -0.4, -0.3)])
def test_backends_agree(model, data, gl_available, size, pose):
    w, h = size
    ids = ss.human_body_ids(model)
    ray = RaycastDepth(model, width=w, height=h, human_body_ids=ids)
    with GLDepth(model, width=w, height=h, human_body_ids=ids) as gl:
        ss.set_robot_pose(model, data, *pose)
        d_ray, det_ray = ray(data, target_index=0)
        d_gl, det_gl = gl(data, target_index=0)
        assert float(np.abs(d_ray - d_gl).mean()) < MAD_TOL
        assert _iou(det_ray > 0, det_gl > 0) > IOU_TOL
        assert _iou(det_ray == 2, det_gl == 2) > IOU_TOL or not (det_ray == 2).any()
        assert np.array_equal(ray.last_visible_humans, gl.last_visible_humans)


def test_gl_unavailable_error_names_the_fix(model, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(GLUnavailableError) as err:
        make_depth_sensor("gl", model)
    msg = str(err.value)
    for needle in ("MUJOCO_GL=egl", "MUJOCO_GL=osmesa", "libegl1", "libgl1-mesa-dri", "libosmesa6"):
        assert needle in msg


def test_gl_does_not_change_camera_intrinsics_in_model(model, gl_available):
    fovy = float(model.cam_fovy[0])
    with GLDepth(model, hfov_deg=60.0, width=16, height=16):
        pass
    assert float(model.cam_fovy[0]) == fovy


def test_scan_is_the_column_min_depth_and_max_class(make, model, data):
    sensor = make()
    for pose in ((0.0, 0.0, 0.0), (0.4, 0.3, 0.5), (0.2, -0.4, -0.6)):
        ss.set_robot_pose(model, data, *pose)
        depth, det = (a.copy() for a in sensor(data, target_index=1))
        scan_depth, scan_det = sensor.scan(data, target_index=1)
        assert scan_depth.shape == (W,) and scan_depth.dtype == np.float32 and scan_det.dtype == np.uint8
        np.testing.assert_array_equal(scan_depth, depth.min(axis=0))
        np.testing.assert_array_equal(scan_det, det.max(axis=0))
    assert set(np.unique(scan_det)) <= {0, 1, 2}
