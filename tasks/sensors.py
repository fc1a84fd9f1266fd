"""Egocentric depth + humanoid detector (docs/TASK.md §7), and cheap visibility tests for scripted agents.

Three depth backends with one output contract, selected by `make_depth_sensor`:

- `ColumnDepth` (backend "column", the default; kernels in `tasks.column_cast`): a compiled 2.5D caster
  that gives exactly `RaycastDepth`'s images (bit for bit) about 5-8x faster; it needs a level camera
  and primitive geoms (no meshes) in the sensor groups, else it says to use "raycast".
- `RaycastDepth` ("raycast", GL-free, the reference): one `mj_multiRay` per image. The hit geom ids give
  the detector for free through a precomputed geom -> human table. The call releases the GIL, so a
  thread pool of environments (one MjData each) runs in parallel.
- `GLDepth`: OpenGL offscreen rendering (MuJoCo's classic renderer; EGL or OSMesa headless). One
  segmentation render gives both the geom ids (colour buffer) and the depth buffer.

Output contract (all): ``depth`` float32 (H, W) = camera-plane depth / max_range clipped to [0, 1],
1.0 where nothing is hit within range; ``detector`` uint8 (H, W): 0 = no human, 1 = a human,
2 = the target (only when ``target_index`` is given, i.e. once identified). A human surface beyond
max_range (plane depth) is not detected. Row 0 is the top of the image, column 0 its left.
``scan(data, target_index)`` gives the 1-D scan of the same image: per column the nearest depth (min
over the rows) and the detector class (max over the rows), float32 (W,) and uint8 (W,).

Shared intrinsics: an ideal pinhole with square pixels, horizontal FOV ``hfov_deg`` across the image
width, so ``tan(vfov/2) = tan(hfov/2) * H / W``; pixel (r, c) samples through its centre. The
raycaster builds its rays from that; the GL backend overwrites the scene's GL camera frustum after
`mjv_updateScene` with exactly the same frustum (so the MJCF camera's own fovy / intrinsics are
ignored by both, and the model is not modified). Both read the camera pose from ``data.cam_xpos`` /
``data.cam_xmat`` and the scene from ``data.geom_xpos``: call ``mj_forward`` (or ``mj_kinematics``
then ``mj_camlight``: kinematics alone does not move cameras) after the last ``mj_step`` and after
writing mocap poses, since mj_step leaves all poses one substep stale.

What the sensors see: geom groups FLOOR, STRUCTURE and HUMAN only (never the visual floorplan mesh
or the robot). Pitfalls handled here: geoms with alpha 0 are skipped by rays (MuJoCo rule): do not
hide collision geoms with alpha 0. `mj_multiRay` culls geoms whose bounding sphere lies beyond its
cutoff; the cutoff used here (max_range / cos of the corner ray) only drops geoms that lie wholly
beyond max_range in plane depth. (Planes have bounding radius 0 but MuJoCo 4.0.1 never culls them;
a test guards the far-centred floor case.)

GL needs ``MUJOCO_GL`` (egl or osmesa) set before ``import mujoco`` anywhere in the process: mujoco
picks its GL platform at import. If it is unset and there is no display, `GLDepth` uses EGL directly.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence

import mujoco
import numpy as np

from commnav.scenes import config as scene_cfg
from commnav.tasks import column_cast
from commnav.tasks.config import TaskConfig
from commnav.tasks.frames import wrap_angle

_DEFAULTS = TaskConfig()

#: Geom groups the depth sensors and visibility tests see.
SENSOR_GROUPS = (scene_cfg.GROUP_FLOOR, scene_cfg.GROUP_STRUCTURE, scene_cfg.GROUP_HUMAN)


def geomgroup_mask(groups: Sequence[int]) -> np.ndarray:
    """mjNGROUP uint8 include-mask for the ray functions (1 = include)."""
    mask = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
    for g in groups:
        if not 0 <= g < mujoco.mjNGROUP:
            raise ValueError(f"geom group {g} is outside [0, {mujoco.mjNGROUP}): use a valid MJCF group")
        mask[g] = 1
    return mask


#: The geom groups the sensors see (depth, detector, visible humans; `world.CommNavWorld.target_in_view`).
SENSOR_MASK = geomgroup_mask(SENSOR_GROUPS)
#: The geom groups line of sight tests (the house structure): `line_of_sight`, the world's contact checks
#: and the crowd-only simulator (tasks.comm_sampled).
STRUCTURE_MASK = geomgroup_mask((scene_cfg.GROUP_STRUCTURE,))
SENSOR_MASK.flags.writeable = False
STRUCTURE_MASK.flags.writeable = False


class GLUnavailableError(RuntimeError):
    """No OpenGL context could be created for the GL depth backend."""


# --------------------------------------------------------------------------------------------------
# shared helpers


def vertical_fov_deg(width: int, height: int, hfov_deg: float) -> float:
    """Vertical FOV of a square-pixel pinhole with the given horizontal FOV."""
    return math.degrees(2.0 * math.atan(math.tan(math.radians(hfov_deg) / 2.0) * height / width))


def camera_ray_directions(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the MuJoCo camera frame (+x right, +y up, looking along -z).

    Row-major, row 0 = top of the image; each ray passes through its pixel centre.
    """
    _check_image_args(width, height, hfov_deg)
    tan_h = math.tan(math.radians(hfov_deg) / 2.0)
    tan_v = tan_h * height / width
    u = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_h
    v = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_v
    uu, vv = np.meshgrid(u, v)
    dirs = np.stack([uu.ravel(), vv.ravel(), -np.ones(width * height)], axis=1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs


def _check_image_args(width: int, height: int, hfov_deg: float, max_range: float = 1.0) -> None:
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"depth image size must be >= 1x1 (got {width}x{height})")
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"hfov_deg must be in (0, 180) for a pinhole camera (got {hfov_deg})")
    if not max_range > 0.0:
        raise ValueError(f"max_range must be > 0 m (got {max_range})")


def _camera_id(model: mujoco.MjModel, camera: str | int) -> int:
    if isinstance(camera, str):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} not in the model (cameras: {names}): check the MJCF name")
        return cid
    if not 0 <= camera < model.ncam:
        raise ValueError(f"camera id {camera} out of range [0, {model.ncam})")
    return int(camera)


def default_human_body_ids(model: mujoco.MjModel) -> list[int]:
    """Body ids of `human_0`, `human_1`, ... (DESIGN.md naming), in index order.

    A body `human_k/` (the PyMJCF attachment frame of an entity named `human_k`, parent of its
    geoms) stands in when there is no plain `human_k`.
    """
    ids: list[int] = []
    while True:
        k = len(ids)
        name = scene_cfg.human_body_name(k)
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{name}/")
        if bid < 0:
            return ids
        ids.append(bid)


def _geom_to_human(model: mujoco.MjModel, human_body_ids: Sequence[int]) -> np.ndarray:
    """int32 table over (geom id + 1): human index + 1 for geoms in a human's subtree, else 0.

    Index 0 stands for "no geom" (geomid -1), so the table is indexed with ``geomid + 1``.
    """
    body_to_human = np.zeros(model.nbody, dtype=np.int32)
    for k, bid in enumerate(human_body_ids):
        if not 0 < bid < model.nbody:
            raise ValueError(f"human body id {bid} out of range (0, {model.nbody}): pass model body ids")
        body_to_human[bid] = k + 1
    # Child bodies inherit their ancestor's human (parents precede children in MuJoCo's body order).
    for b in range(1, model.nbody):
        if body_to_human[b] == 0:
            body_to_human[b] = body_to_human[model.body_parentid[b]]
    table = np.zeros(model.ngeom + 1, dtype=np.int32)
    table[1:] = body_to_human[model.geom_bodyid]
    return table


def _detector_tables(num_humans: int) -> np.ndarray:
    """uint8 (N+1, N+1): row 0 maps human index + 1 -> {0, 1}; row t+1 also marks human t as 2."""
    tables = np.ones((num_humans + 1, num_humans + 1), dtype=np.uint8)
    tables[:, 0] = 0
    for t in range(num_humans):
        tables[t + 1, t + 1] = 2
    return tables


def _check_out(arr: np.ndarray | None, shape: tuple[int, int], dtype, name: str) -> np.ndarray:
    if arr is None:
        return np.empty(shape, dtype=dtype)
    if arr.shape != shape or arr.dtype != dtype or not arr.flags.c_contiguous:
        raise ValueError(
            f"{name} must be a C-contiguous {np.dtype(dtype).name} array of shape {shape} "
            f"(got {arr.dtype.name} {arr.shape})"
        )
    return arr


class _SensorBase:
    """Bookkeeping shared by both backends: sizes, human tables, visibility results."""

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str | int,
        width: int,
        height: int,
        hfov_deg: float,
        max_range: float,
        human_body_ids: Sequence[int] | None,
    ) -> None:
        _check_image_args(width, height, hfov_deg, max_range)
        self.model = model
        self.camera_id = _camera_id(model, camera)
        self.width, self.height = int(width), int(height)
        self.hfov_deg = float(hfov_deg)
        self.vfov_deg = vertical_fov_deg(self.width, self.height, self.hfov_deg)
        self.max_range = float(max_range)
        ids = default_human_body_ids(model) if human_body_ids is None else [int(b) for b in human_body_ids]
        self.human_body_ids = tuple(ids)
        self.num_humans = len(ids)
        self._geom_human = _geom_to_human(model, ids)
        self._det_tables = _detector_tables(self.num_humans)
        self._pixel_counts = np.zeros(self.num_humans, dtype=np.int64)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def last_pixel_counts(self) -> np.ndarray:
        """Detector pixels per human (N,) in the last image."""
        return self._pixel_counts.copy()

    @property
    def last_visible_humans(self) -> np.ndarray:
        """bool (N,): human k covered at least one pixel of the last image."""
        return self._pixel_counts > 0

    def _detector_row(self, target_index: int | None) -> np.ndarray:
        if target_index is None:
            return self._det_tables[0]
        if not 0 <= target_index < self.num_humans:
            raise ValueError(f"target_index {target_index} out of range [0, {self.num_humans})")
        return self._det_tables[target_index + 1]

    def scan(self, data: mujoco.MjData, target_index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(nearest depth float32 (W,), detector class uint8 (W,)) per image column, from the image.

        Internal buffers, overwritten by the next call. (`ColumnDepth` accumulates them while casting.)
        """
        if not hasattr(self, "_scan_buffers"):
            self._scan_buffers = (
                np.empty(self.shape, dtype=np.float32),
                np.empty(self.shape, dtype=np.uint8),
                np.empty(self.width, dtype=np.float32),
                np.empty(self.width, dtype=np.uint8),
            )
        depth, detector, scan_depth, scan_det = self._scan_buffers
        self(data, target_index, depth_out=depth, detector_out=detector)
        np.min(depth, axis=0, out=scan_depth)
        scan_depth += 0.0  # -0.0 (a hit at distance 0, inside a geom) reads +0.0, as in ColumnDepth
        np.max(detector, axis=0, out=scan_det)
        return scan_depth, scan_det

    def _finish_detector(self, human: np.ndarray, target_index: int | None, detector: np.ndarray) -> None:
        """human: int (H*W,) human index + 1 (0 = none) -> detector image and pixel counts."""
        np.take(self._detector_row(target_index), human, out=detector.reshape(-1))
        self._pixel_counts = np.bincount(human, minlength=self.num_humans + 1)[1:]


# --------------------------------------------------------------------------------------------------
# raycast backend


class RaycastDepth(_SensorBase):
    """Depth + detector from one `mj_multiRay` call (GL-free; releases the GIL).

    One instance per MjData / thread: it owns scratch buffers. ``exclude_body`` (default: the
    camera's body) is skipped by the rays on top of the group mask, which already drops the robot
    group and the visual floorplan mesh.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str | int = scene_cfg.ROBOT_CAMERA,
        width: int = _DEFAULTS.depth_width,
        height: int = _DEFAULTS.depth_height,
        hfov_deg: float = _DEFAULTS.depth_hfov_deg,
        max_range: float = _DEFAULTS.depth_max_range,
        human_body_ids: Sequence[int] | None = None,
        exclude_body: int | None = None,
    ) -> None:
        super().__init__(model, camera, width, height, hfov_deg, max_range, human_body_ids)
        self.exclude_body = int(model.cam_bodyid[self.camera_id] if exclude_body is None else exclude_body)
        n = self.width * self.height
        self._dirs_cam = camera_ray_directions(self.width, self.height, self.hfov_deg)
        # plane depth = ray distance * cos(angle to the optical axis) = dist * (-dir_z) for unit rays
        self._cos = -self._dirs_cam[:, 2]
        self._cos_over_range = self._cos / self.max_range
        # Every hit with plane depth <= max_range is within this Euclidean distance (corner ray), so
        # culling geoms beyond it changes nothing in the output.
        self.cutoff = self.max_range / float(self._cos.min())
        self._vec = np.empty((n, 3), dtype=np.float64)
        self._vec_flat = self._vec.reshape(-1)
        self._geomid = np.empty(n, dtype=np.int32)
        self._dist = np.empty(n, dtype=np.float64)
        # The geom -> human table rotated by one, so that geomid -1 (a miss) indexes its last entry
        # (np.take mode="wrap"): saves the geomid + 1 pass.
        self._geom_human_wrap = np.roll(self._geom_human, -1)
        self._human = np.empty(n, dtype=np.int32)
        self._mask = np.empty(n, dtype=bool)
        self._depth64 = np.empty(n, dtype=np.float64)

    def cast(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Raw cast: (geomid int32 (H*W,), dist float64 (H*W,) metres along the ray, -1 = miss).

        Returns internal buffers, overwritten by the next call.
        """
        cid = self.camera_id
        np.matmul(self._dirs_cam, data.cam_xmat[cid].reshape(3, 3).T, out=self._vec)
        mujoco.mj_multiRay(
            self.model,
            data,
            data.cam_xpos[cid],
            self._vec_flat,
            SENSOR_MASK,
            1,
            self.exclude_body,
            self._geomid,
            self._dist,
            None,
            self._geomid.size,
            self.cutoff,
        )
        return self._geomid, self._dist

    def __call__(
        self,
        data: mujoco.MjData,
        target_index: int | None = None,
        depth_out: np.ndarray | None = None,
        detector_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        depth = _check_out(depth_out, self.shape, np.float32, "depth_out")
        detector = _check_out(detector_out, self.shape, np.uint8, "detector_out")
        self._detector_row(target_index)  # validate before casting
        geomid, dist = self.cast(data)
        d, mask, human = self._depth64, self._mask, self._human
        np.multiply(dist, self._cos_over_range, out=d)
        np.less(dist, 0.0, out=mask)
        np.copyto(d, 1.0, where=mask)  # misses
        np.take(self._geom_human_wrap, geomid, out=human, mode="wrap")
        np.greater(d, 1.0, out=mask)
        np.copyto(human, 0, where=mask)  # beyond range: not seen (as the GL far plane clips it)
        np.minimum(d, 1.0, out=d)
        np.copyto(depth.reshape(-1), d, casting="same_kind")
        self._finish_detector(self._human, target_index, detector)
        return depth, detector


# --------------------------------------------------------------------------------------------------
# column backend (the default)


class ColumnDepth(RaycastDepth):
    """Depth + detector bit-identical to `RaycastDepth`, by the compiled 2.5D column caster of
    `tasks.column_cast` (how and why it is exact: that module's docstring).

    Also gives the per-column scan (`scan`). One instance per MjData / thread (scratch buffers); the
    compiled cast releases the GIL, so a thread pool of environments casts in parallel.
    """

    def __init__(self, model: mujoco.MjModel, *args, **kwargs) -> None:
        """The arguments of `RaycastDepth` (camera, width, height, hfov_deg, max_range, human_body_ids,
        exclude_body): the same rays, cast another way."""
        super().__init__(model, *args, **kwargs)
        geo = column_cast.column_geometry(model, SENSOR_MASK, self.exclude_body)
        # Per ray, for culling only (rotation about z keeps them): horizontal metres per unit of ray
        # length and rise per horizontal metre, from the camera-frame directions (level camera).
        dirs = self._dirs_cam
        self._ray_kh = np.hypot(dirs[:, 0], dirs[:, 2])
        self._ray_slope = dirs[:, 1] / self._ray_kh
        self._planes, self._zbox_gid, self._zbox_geo = geo["planes"], geo["zbox_gid"], geo["zbox_geo"]
        self._circ_gid, self._geom_type = geo["circ_gid"], geo["geom_type"]
        self._geom_size, self._geom_rbound = geo["geom_size"], geo["geom_rbound"]
        w, nb, nc = self.width, len(self._zbox_gid), len(self._circ_gid)
        ncand = max(1, nb + nc)
        self._near_idx = np.empty(max(1, nb), dtype=np.int64)
        self._near_col = np.empty((max(1, nb), 2), dtype=np.int64)  # first and last column it may cover
        self._circ_col = np.empty((max(1, nc), 2), dtype=np.int64)
        self._tan_half = math.tan(math.radians(self.hfov_deg) / 2.0)
        self._kernel_vec = column_cast.matmul_matches_numpy(self._dirs_cam)
        # per column: candidate geom ids, and (entry, exit) along the 2-D ray, (z_lo, z_hi) widened
        self._cand_gid = np.empty((w, ncand), dtype=np.int32)
        # (+ the entry face for the fast path: distance, axis, side, and the top it must stay below)
        self._cand_s = np.empty((w, ncand, 8), dtype=np.float64)
        self._circ_sel = np.empty(max(1, nc), dtype=np.int32)
        self._circ_geo = np.empty((max(1, nc), 5), dtype=np.float64)  # cx, cy, r, z_lo, z_hi
        self._depth_flat = np.empty(w * self.height, dtype=np.float32)
        self._det_flat = np.empty(w * self.height, dtype=np.uint8)
        self._scan_depth = np.empty(w, dtype=np.float32)
        self._scan_det = np.empty(w, dtype=np.uint8)

    def _run(self, data: mujoco.MjData, target_index: int | None, depth: np.ndarray, det: np.ndarray) -> None:
        cid = self.camera_id
        xmat = data.cam_xmat[cid]
        # Level camera: its right (x) and viewing (-z) axes horizontal, so every column is vertical.
        if abs(xmat[6]) > column_cast.LEVEL_TOLERANCE or abs(xmat[8]) > column_cast.LEVEL_TOLERANCE:
            raise ValueError(
                f"depth_backend 'column' needs a level camera, but camera {cid} is rolled or pitched "
                f"(axis z components {xmat[6]:.3g}, {xmat[8]:.3g}): use depth_backend='raycast'"
            )
        row = self._detector_row(target_index)
        # The ray directions with RaycastDepth's exact doubles: computed in the kernel where that is
        # checked to equal np.matmul here, else by the same numpy call.
        if not self._kernel_vec:
            np.matmul(self._dirs_cam, xmat.reshape(3, 3).T, out=self._vec)
        column_cast.cast_columns(
            data.cam_xpos[cid],
            self._vec,
            self.width,
            self.height,
            data.geom_xpos,
            data.geom_xmat,
            self._geom_size,
            self._geom_type,
            self._geom_rbound,
            self._planes,
            self._zbox_gid,
            self._zbox_geo,
            self._circ_gid,
            self._geom_human,
            self._cos_over_range,
            self._ray_kh,
            self._ray_slope,
            row,
            self.cutoff,
            column_cast.CULL_MARGIN,
            xmat,
            self._kernel_vec,
            self._dirs_cam,
            self._tan_half,
            self._near_idx,
            self._near_col,
            self._circ_col,
            self._cand_gid,
            self._cand_s,
            self._circ_sel,
            self._circ_geo,
            depth.reshape(-1),
            det.reshape(-1),
            self._pixel_counts,
            self._scan_depth,
            self._scan_det,
        )

    def __call__(
        self,
        data: mujoco.MjData,
        target_index: int | None = None,
        depth_out: np.ndarray | None = None,
        detector_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        depth = _check_out(depth_out, self.shape, np.float32, "depth_out")
        detector = _check_out(detector_out, self.shape, np.uint8, "detector_out")
        self._run(data, target_index, depth, detector)
        return depth, detector

    def scan(self, data: mujoco.MjData, target_index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(nearest depth float32 (W,), detector class uint8 (W,)) per column: internal buffers."""
        self._run(data, target_index, self._depth_flat, self._det_flat)
        return self._scan_depth, self._scan_det


def warm_up_column_caster() -> float:
    """Compile the column caster (or load it from numba's on-disk cache) on a tiny scene; returns the
    seconds it took."""
    start = time.perf_counter()
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="eye")
    body.add_camera(name="eye", xyaxes=[0, -1, 0, 0, 0, 1])
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], group=0)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[3, 0, 1], size=[0.1, 2, 1], group=1)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=[2, 1, 1], size=[0.2, 0, 0], group=3)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ColumnDepth(model, camera="eye", width=4, height=3, human_body_ids=[])(data)
    return time.perf_counter() - start


# --------------------------------------------------------------------------------------------------
# GL backend

_GL_HELP = (
    "set MUJOCO_GL=egl (or MUJOCO_GL=osmesa) before Python imports mujoco, and install the Debian "
    "packages libegl1 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa); or use the 'raycast' backend"
)


def _gl_context_class():
    """The GL context class for the current MUJOCO_GL (EGL when unset and there is no display).

    Chosen here from the environment rather than from `mujoco.gl_context`, which froze its choice
    when mujoco was first imported (possibly before MUJOCO_GL was set).
    """
    mode = os.environ.get("MUJOCO_GL", "").strip().lower()
    if mode in ("disable", "disabled", "off", "false", "0"):
        raise GLUnavailableError(f"MUJOCO_GL={mode!r} disables OpenGL: {_GL_HELP}")
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if mode == "egl" or (mode in ("", "enable", "enabled", "on", "true", "1") and headless):
        # GLFW (mujoco's default) cannot open a window without a display; EGL needs none.
        from mujoco.egl import GLContext
    elif mode == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.gl_context import GLContext
    return GLContext


class GLDepth(_SensorBase):
    """Depth + detector by OpenGL offscreen rendering (one segmentation render per image).

    Intrinsics: after `mjv_updateScene` the GL camera frustum is overwritten with the pinhole of
    `camera_ray_directions` (near plane NEAR_CLIP, far plane max_range), so both backends sample the
    same rays; the model's camera fovy is not used and the model is not modified, except that the
    offscreen framebuffer (``model.vis.global_.offwidth/offheight``) is enlarged if the image is
    larger. The GL context is made current on the calling thread at every call.
    """

    #: Near clipping plane in metres: nothing a sensor must see is this close to the lens.
    NEAR_CLIP = 0.01

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str | int = scene_cfg.ROBOT_CAMERA,
        width: int = _DEFAULTS.depth_width,
        height: int = _DEFAULTS.depth_height,
        hfov_deg: float = _DEFAULTS.depth_hfov_deg,
        max_range: float = _DEFAULTS.depth_max_range,
        human_body_ids: Sequence[int] | None = None,
    ) -> None:
        super().__init__(model, camera, width, height, hfov_deg, max_range, human_body_ids)
        self._gl = None
        self._con = None
        # llvmpipe (Mesa's CPU rasteriser) splits every frame over a thread per core by default; for
        # sensor-sized images the hand-offs cost more than the rasterisation. Same images. Mesa reads
        # this when EGL starts, so it only helps if no EGL user (dm_control: tasks/__init__.py) came first.
        os.environ.setdefault("LP_NUM_THREADS", "0")
        vis = model.vis.global_
        vis.offwidth = max(int(vis.offwidth), self.width)
        vis.offheight = max(int(vis.offheight), self.height)
        try:
            self._gl = _gl_context_class()(self.width, self.height)
            self._gl.make_current()
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        except GLUnavailableError:
            self.close()
            raise
        except Exception as err:  # platform libraries raise many types (ImportError, GLError, FatalError)
            self.close()
            raise GLUnavailableError(
                f"cannot create an OpenGL context ({type(err).__name__}: {err}): {_GL_HELP}"
            ) from err
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)

        self._scene = mujoco.MjvScene(model, maxgeom=max(1, model.ngeom))
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = SENSOR_MASK
        for groups in (
            self._option.sitegroup,
            self._option.jointgroup,
            self._option.tendongroup,
            self._option.actuatorgroup,
            self._option.flexgroup,
            self._option.skingroup,
        ):
            groups[:] = 0
        self._option.flags[:] = 0
        self._option.flags[mujoco.mjtVisFlag.mjVIS_STATIC] = 1  # walls and floor are static bodies
        flags = self._scene.flags
        flags[:] = 0
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        self._catmask = int(mujoco.mjtCatBit.mjCAT_STATIC) | int(mujoco.mjtCatBit.mjCAT_DYNAMIC)
        self._mjv_camera = mujoco.MjvCamera()
        self._mjv_camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._mjv_camera.fixedcamid = self.camera_id

        near, far = self.NEAR_CLIP, self.max_range
        if not far > near:
            raise ValueError(f"max_range {far} must exceed GLDepth.NEAR_CLIP {near} m")
        self._frustum_half_h = near * math.tan(math.radians(self.vfov_deg) / 2.0)
        # Reversed-Z window depth w (mjDEPTH_ZEROFAR, far -> 0) to plane depth: z = d / (w + c). This is
        # MuJoCo's mapping with ARB_clip_control (Mesa, NVIDIA); the wall-depth test checks it.
        self._depth_c = np.float32(near / (far - near))
        self._depth_d = np.float32(near * far / (far - near))

        shape = self.shape
        self._rgb = np.empty((*shape, 3), dtype=np.uint8)
        self._zbuf = np.empty(shape, dtype=np.float32)
        self._segid = np.empty(shape, dtype=np.int32)
        self._tmp = np.empty(shape, dtype=np.int32)
        self._human = np.empty(shape, dtype=np.int32)
        self._human_flipped = np.empty(shape, dtype=np.int32)
        self._mask = np.empty(shape, dtype=bool)
        self._depth32 = np.empty(shape, dtype=np.float32)

    def _set_frustum(self) -> None:
        for cam in (self._scene.camera[0], self._scene.camera[1]):
            cam.frustum_center = 0.0
            cam.frustum_width = 0.0  # 0: half-width follows the viewport aspect (square pixels)
            cam.frustum_bottom = -self._frustum_half_h
            cam.frustum_top = self._frustum_half_h
            cam.frustum_near = self.NEAR_CLIP
            cam.frustum_far = self.max_range
            cam.orthographic = 0

    def render_raw(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(segid int32 (H, W) = scene geom index + 1, 0 = background; plane depth float32 metres).

        Image rows as read from GL (bottom row first). Internal buffers, overwritten next call.
        """
        if self._con is None:
            raise RuntimeError("GLDepth used after close(): create a new sensor")
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._mjv_camera, self._catmask, self._scene
        )
        self._set_frustum()
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._con)
        seg, tmp = self._segid, self._tmp
        np.copyto(seg, self._rgb[:, :, 0])
        np.left_shift(self._rgb[:, :, 1], 8, out=tmp, dtype=np.int32)
        seg |= tmp
        np.left_shift(self._rgb[:, :, 2], 16, out=tmp, dtype=np.int32)
        seg |= tmp
        np.add(self._zbuf, self._depth_c, out=self._depth32)
        np.divide(self._depth_d, self._depth32, out=self._depth32)
        return seg, self._depth32

    def _segid_to_human(self, seg: np.ndarray) -> None:
        """Fill self._human (human index + 1) from scene segment ids via the geom -> human table."""
        present = np.unique(seg)
        lut = np.zeros(int(present[-1]) + 1, dtype=np.int32)
        geoms = self._scene.geoms
        for s in present[present > 0]:
            g = geoms[int(s) - 1]
            if g.segid != s - 1:  # mjv assigns segid = scene index; anything else is a MuJoCo change
                raise RuntimeError(f"unexpected MjvScene segid layout ({g.segid} at index {s - 1})")
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[s] = self._geom_human[g.objid + 1]
        np.take(lut, seg, out=self._human)

    def __call__(
        self,
        data: mujoco.MjData,
        target_index: int | None = None,
        depth_out: np.ndarray | None = None,
        detector_out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        depth = _check_out(depth_out, self.shape, np.float32, "depth_out")
        detector = _check_out(detector_out, self.shape, np.uint8, "detector_out")
        self._detector_row(target_index)
        seg, metric = self.render_raw(data)
        np.multiply(metric, np.float32(1.0 / self.max_range), out=metric)
        np.equal(seg, 0, out=self._mask)
        np.copyto(metric, 1.0, where=self._mask)  # background: nothing within range
        np.clip(metric, 0.0, 1.0, out=metric)
        np.copyto(depth, metric[::-1])  # GL rows are bottom-up
        self._segid_to_human(seg)
        np.copyto(self._human_flipped, self._human[::-1])
        self._finish_detector(self._human_flipped.reshape(-1), target_index, detector)
        return depth, detector

    def close(self) -> None:
        """Free the GL resources (also on garbage collection)."""
        con, gl = self._con, self._gl
        self._con = self._gl = None
        if con is not None:
            if gl is not None:
                gl.make_current()
            con.free()
        if gl is not None:
            gl.free()

    def __enter__(self) -> GLDepth:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL libraries may already be gone
            pass


# --------------------------------------------------------------------------------------------------
# factory

#: Depth backends, the default first.
DEPTH_BACKENDS = ("column", "raycast", "gl")


def make_depth_sensor(backend: str, model: mujoco.MjModel, **kwargs) -> RaycastDepth | GLDepth:
    """`ColumnDepth` (backend "column"), `RaycastDepth` ("raycast") or `GLDepth` ("gl"); kwargs go to
    the constructor.

    Raises ValueError for an unknown backend or a model "column" cannot cast (meshes in the sensor
    groups), and GLUnavailableError when "gl" cannot get a context.
    """
    if backend == "column":
        return ColumnDepth(model, **kwargs)
    if backend == "raycast":
        return RaycastDepth(model, **kwargs)
    if backend == "gl":
        kwargs.pop("exclude_body", None)  # GL already drops the robot by geom group
        return GLDepth(model, **kwargs)
    raise ValueError(f"unknown depth backend {backend!r}: choose one of {DEPTH_BACKENDS}")


# --------------------------------------------------------------------------------------------------
# cheap state-based visibility (scripted policies, sightings, query trigger)


def _human_of_geom(model: mujoco.MjModel, geom: int, human_body_ids: Sequence[int]) -> int:
    """Index of the human whose subtree holds `geom`, or -1."""
    b = int(model.geom_bodyid[geom])
    while b > 0:
        for k, hb in enumerate(human_body_ids):
            if b == hb:
                return k
        b = int(model.body_parentid[b])
    return -1


def visible_humans(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    eye_xyz: np.ndarray,
    yaw: float,
    human_positions: np.ndarray,
    hfov_deg: float = _DEFAULTS.depth_hfov_deg,
    max_range: float = _DEFAULTS.depth_max_range,
    exclude_body: int = -1,
    human_body_ids: Sequence[int] | None = None,
) -> np.ndarray:
    """bool (N,): human k is within `max_range` (planar), within +-hfov/2 of `yaw` (planar bearing)
    and one `mj_ray` from the eye to its aim point hits its own geoms first (walls, floor and other
    humans occlude; `exclude_body` is skipped, e.g. the robot).

    `human_positions`: (N, 3) aim points, normally the torso centres (x, y, HUMAN_TORSO_HEIGHT);
    (N, 2) ground positions get z = HUMAN_TORSO_HEIGHT. `human_body_ids` defaults to the `human_k`
    bodies. Needs current poses in `data` (see the module docstring).
    """
    eye = np.asarray(eye_xyz, dtype=np.float64).reshape(3)
    pos = np.asarray(human_positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"human_positions must be (N, 2) or (N, 3) (got shape {pos.shape})")
    if pos.shape[1] == 2:
        pos = np.concatenate([pos, np.full((len(pos), 1), scene_cfg.HUMAN_TORSO_HEIGHT)], axis=1)
    pos = pos.tolist()
    ids = default_human_body_ids(model) if human_body_ids is None else list(human_body_ids)
    if len(ids) < len(pos):
        raise ValueError(f"{len(pos)} human positions but only {len(ids)} human bodies: pass human_body_ids")
    # Plain floats: N is a handful, and numpy's per-call overhead would dominate the mj_ray cost.
    half_fov = math.radians(hfov_deg) / 2.0
    ex, ey, ez = eye.tolist()
    out = np.zeros(len(pos), dtype=bool)
    geomid = np.empty(1, dtype=np.int32)
    vec = np.empty(3, dtype=np.float64)
    for k, (hx, hy, hz) in enumerate(pos):
        dx, dy = hx - ex, hy - ey
        if math.hypot(dx, dy) > max_range:
            continue
        off_axis = abs(wrap_angle(math.atan2(dy, dx) - yaw))
        if off_axis > half_fov:
            continue
        vec[:] = (dx, dy, hz - ez)
        if not vec.any():
            continue
        x = mujoco.mj_ray(model, data, eye, vec, SENSOR_MASK, 1, exclude_body, geomid)
        out[k] = x >= 0 and _human_of_geom(model, int(geomid[0]), ids) == k
    return out


def line_of_sight(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    a_xyz: np.ndarray,
    b_xyz: np.ndarray,
    structure_only: bool = True,
    exclude_body: int = -1,
) -> bool:
    """True when nothing blocks the segment a -> b: one `mj_ray` against walls and furniture
    (group STRUCTURE) only, or, with ``structure_only=False``, against everything the sensors see
    (then the endpoints' own bodies block unless excluded; only `exclude_body` can be skipped).
    """
    a = np.asarray(a_xyz, dtype=np.float64).reshape(3)
    vec = np.asarray(b_xyz, dtype=np.float64).reshape(3) - a
    if not vec.any():
        return True
    mask = STRUCTURE_MASK if structure_only else SENSOR_MASK
    x = mujoco.mj_ray(model, data, a, vec, mask, 1, exclude_body, None)
    return not 0.0 <= x < 1.0
