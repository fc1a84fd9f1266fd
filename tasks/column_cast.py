"""The compiled 2.5D column caster behind `depth_backend="column"` (`tasks.sensors.ColumnDepth`,
the default depth + detector sensor).

Same output contract as `tasks.sensors.RaycastDepth`, and the same values, bit for bit: every pixel
ray is tested with MuJoCo's own ray-geom arithmetic (`engine_ray.c` of MuJoCo 4.0.1, transcribed
operation for operation below: `ray_map`, `ray_quad`, `ray_plane`, `ray_sphere`, `ray_capsule`,
`ray_cylinder`, `ray_ellipsoid`, `ray_box`), against the same geoms `mj_multiRay` keeps (same group
mask, body exclusion and alpha rule), keeping the nearest hit with MuJoCo's tie rule (the lowest geom
id). The ray vectors themselves are RaycastDepth's `np.matmul` doubles: numpy's BLAS kernel here
computes them as fma(a2, b2, fma(a1, b1, a0 b0)), which `ray_vectors` reproduces inside the kernel;
`matmul_matches_numpy` checks that on each machine (BLAS kernels differ between CPUs), else the sensor
keeps calling np.matmul. The true 3-D shapes are tested per ray (sphere heads, capsule end caps, the humans'
yawed and flipped capsule frames), so nothing is approximated; what is 2.5D is only the culling that
makes it fast:

- With a level camera (no roll, no pitch) every image column is a vertical plane: all its rays share
  one horizontal direction. So each column does one 2-D ray against the footprints of the geoms: the
  oriented rectangle of a static box rotated about z only (walls, furniture), the horizontal bounding
  circle of everything else (humans, other primitives). The survivors, sorted by where the 2-D ray
  enters them, are the only geoms that column's rays can hit.
- Each row then tests those candidates in order of entry and stops at the first one the 2-D ray enters
  beyond the best hit so far; a box is also skipped when the ray passes wholly above or below it.
  Planes (the floor) are tested on every ray.

Culling is conservative by a margin (`CULL_MARGIN`, far above float error), so it never removes a geom
a ray can hit, and the exact per-ray tests decide. Hits beyond max_range (plane depth) read as misses
in both backends, so geoms that lie wholly beyond the ray cutoff are skipped too.

Where the 2.5D culling does not apply: a tilted camera (roll or pitch) raises ValueError at the call;
a mesh, height field or SDF geom in the sensor groups raises ValueError at construction (use
`depth_backend="raycast"`). A box rotated about x or y, and any non-box primitive, falls back to its
bounding circle: still exact, only slower.

Like `RaycastDepth` it reads poses from ``data.geom_xpos`` / ``data.geom_xmat`` / ``data.cam_xpos`` /
``data.cam_xmat`` (call mj_forward, or mj_kinematics + mj_camlight, first) and assumes the model's
geom set, groups, sizes and colours do not change after construction.

Compiled with numba (``cache=True``): the first use on a machine compiles for a few seconds and writes
the cache (``tasks/__pycache__`` next to this file, or numba's user-wide cache directory when the
package folder is read-only, or ``NUMBA_CACHE_DIR``); every later process loads it in a fraction of a
second. `tasks.sensors.warm_up_column_caster()` triggers that explicitly.

The scan observation (obs_mode "scan"): per image column the nearest normalised depth (min over the
rows) and the detector class (max over the rows: 2 where the identified target covers a pixel of the
column, else 1 where any human does, else 0), accumulated while casting.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

import commnav.jit  # noqa: F401  (prints the one-time compile notice; commnav/jit.py)

#: MuJoCo's mjMINVAL (mjmodel.h): the threshold its ray functions compare against.
MJMINVAL = 1e-15
#: Footprints and circles are widened by this much (m) before culling; float error is ~1e-15 m.
CULL_MARGIN = 1e-6
#: The camera counts as level when the z components of its right and viewing axes are below this.
LEVEL_TOLERANCE = 1e-9

_G_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_G_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_G_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_G_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_G_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_G_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_SUPPORTED = {_G_PLANE, _G_SPHERE, _G_CAPSULE, _G_ELLIPSOID, _G_CYLINDER, _G_BOX}


# --------------------------------------------------------------------------------------------------
# MuJoCo's ray-geom functions (engine_ray.c), same operations in the same order: same doubles.
# Python evaluates a*b + c*d + e*f left to right like C, and numba (no fastmath) fuses nothing.


# Kernels take whole arrays plus indices and scalars (no array views: passing views between compiled
# functions costs reference counting, ~5x the arithmetic), are inlined, and use numpy's error model
# (no zero-division checks; every division here has a non-zero divisor, as in engine_ray.c).
_JIT = {"cache": True, "error_model": "numpy", "nogil": True}
_INLINE = {**_JIT, "inline": "always"}


@intrinsic
def _fma(typingctx, a, b, c):
    """x * y + z rounded once (LLVM's llvm.fma: the hardware instruction, or an exact fallback)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        return builder.call(
            builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d])), args
        )

    return sig, codegen


@njit(**_JIT)
def ray_vectors(dirs, xmat, out):
    """World ray directions dirs @ xmat.reshape(3, 3).T, with the operations numpy's matmul uses here
    (OpenBLAS's dgemm kernel: fma(a2, b2, fma(a1, b1, a0 * b0))), so the doubles are the same; whether
    they are on this machine is checked by `matmul_matches_numpy`, else the caller uses numpy."""
    for i in range(dirs.shape[0]):
        a0, a1, a2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        for j in range(3):
            out[i, j] = _fma(a2, xmat[3 * j + 2], _fma(a1, xmat[3 * j + 1], a0 * xmat[3 * j]))


def matmul_matches_numpy(dirs: np.ndarray, trials: int = 16) -> bool:
    """True when `ray_vectors` gives np.matmul's exact doubles for these directions (random rotations;
    numpy's BLAS kernel depends on the machine)."""
    rng = np.random.default_rng(0)
    ref, out, mat = np.empty_like(dirs), np.empty_like(dirs), np.zeros(9)
    for _ in range(trials):
        q = rng.normal(size=4)
        mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
        np.matmul(dirs, mat.reshape(3, 3).T, out=ref)
        ray_vectors(dirs, mat, out)
        if not np.array_equal(ref.view(np.uint64), out.view(np.uint64)):
            return False
    return True


@njit(**_INLINE)
def _ray_quad(a, b, c):
    """Smallest non-negative root of a x^2 + 2 b x + c = 0 (or -1), and both roots."""
    det = b * b - a * c
    if det < 0.0 or a < MJMINVAL:
        return -1.0, -1.0, -1.0
    det = math.sqrt(det)
    x0 = (-b - det) / a
    x1 = (-b + det) / a
    if x0 >= 0.0:
        return x0, x0, x1
    if x1 >= 0.0:
        return x1, x0, x1
    return -1.0, x0, x1


@njit(**_INLINE)
def _ray_sphere(c0, c1, c2, dist_sqr, p0, p1, p2, w0, w1, w2):
    d0, d1, d2 = p0 - c0, p1 - c1, p2 - c2
    a = w0 * w0 + w1 * w1 + w2 * w2
    b = w0 * d0 + w1 * d1 + w2 * d2
    c = d0 * d0 + d1 * d1 + d2 * d2 - dist_sqr
    return _ray_quad(a, b, c)[0]


@njit(**_INLINE)
def _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2):
    d0, d1, d2 = p0 - xpos[g, 0], p1 - xpos[g, 1], p2 - xpos[g, 2]
    m0, m1, m2 = xmat[g, 0], xmat[g, 1], xmat[g, 2]
    m3, m4, m5 = xmat[g, 3], xmat[g, 4], xmat[g, 5]
    m6, m7, m8 = xmat[g, 6], xmat[g, 7], xmat[g, 8]
    l0 = m0 * d0 + m3 * d1 + m6 * d2
    l1 = m1 * d0 + m4 * d1 + m7 * d2
    l2 = m2 * d0 + m5 * d1 + m8 * d2
    v0 = m0 * w0 + m3 * w1 + m6 * w2
    v1 = m1 * w0 + m4 * w1 + m7 * w2
    v2 = m2 * w0 + m5 * w1 + m8 * w2
    return l0, l1, l2, v0, v1, v2


@njit(**_INLINE)
def _ray_plane(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    l0, l1, l2, v0, v1, v2 = _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2)
    if v2 > -MJMINVAL:
        return -1.0
    x = -l2 / v2
    if x < 0.0:
        return -1.0
    q0 = l0 + x * v0
    q1 = l1 + x * v1
    s0, s1 = size[g, 0], size[g, 1]
    if (s0 <= 0.0 or abs(q0) <= s0) and (s1 <= 0.0 or abs(q1) <= s1):
        return x
    return -1.0


@njit(**_INLINE)
def _ray_capsule(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    r, h = size[g, 0], size[g, 1]
    ssz = r + h
    if _ray_sphere(xpos[g, 0], xpos[g, 1], xpos[g, 2], ssz * ssz, p0, p1, p2, w0, w1, w2) < 0.0:
        return -1.0
    l0, l1, l2, v0, v1, v2 = _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2)
    x = -1.0
    # round side
    a = v0 * v0 + v1 * v1
    b = v0 * l0 + v1 * l1
    c = l0 * l0 + l1 * l1 - r * r
    sol = _ray_quad(a, b, c)[0]
    if sol >= 0.0 and abs(l2 + sol * v2) <= h:
        if x < 0.0 or sol < x:
            x = sol
    # top cap
    e2 = l2 - h
    a = v0 * v0 + v1 * v1 + v2 * v2
    b = v0 * l0 + v1 * l1 + v2 * e2
    c = l0 * l0 + l1 * l1 + e2 * e2 - r * r
    _, x0, x1 = _ray_quad(a, b, c)
    if x0 >= 0.0 and l2 + x0 * v2 >= h:
        if x < 0.0 or x0 < x:
            x = x0
    if x1 >= 0.0 and l2 + x1 * v2 >= h:
        if x < 0.0 or x1 < x:
            x = x1
    # bottom cap
    e2 = l2 + h
    b = v0 * l0 + v1 * l1 + v2 * e2
    c = l0 * l0 + l1 * l1 + e2 * e2 - r * r
    _, x0, x1 = _ray_quad(a, b, c)
    if x0 >= 0.0 and l2 + x0 * v2 <= -h:
        if x < 0.0 or x0 < x:
            x = x0
    if x1 >= 0.0 and l2 + x1 * v2 <= -h:
        if x < 0.0 or x1 < x:
            x = x1
    return x


@njit(**_JIT)
def _ray_ellipsoid(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    l0, l1, l2, v0, v1, v2 = _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2)
    s0 = 1.0 / (size[g, 0] * size[g, 0])
    s1 = 1.0 / (size[g, 1] * size[g, 1])
    s2 = 1.0 / (size[g, 2] * size[g, 2])
    a = s0 * v0 * v0 + s1 * v1 * v1 + s2 * v2 * v2
    b = s0 * v0 * l0 + s1 * v1 * l1 + s2 * v2 * l2
    c = s0 * l0 * l0 + s1 * l1 * l1 + s2 * l2 * l2 - 1.0
    return _ray_quad(a, b, c)[0]


@njit(**_JIT)
def _ray_cylinder(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    r, h = size[g, 0], size[g, 1]
    ssz = r * r + h * h
    if _ray_sphere(xpos[g, 0], xpos[g, 1], xpos[g, 2], ssz, p0, p1, p2, w0, w1, w2) < 0.0:
        return -1.0
    l0, l1, l2, v0, v1, v2 = _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2)
    x = -1.0
    if abs(v2) > MJMINVAL:
        for side in (-1.0, 1.0):
            sol = (side * h - l2) / v2
            if sol >= 0.0:
                q0 = l0 + sol * v0
                q1 = l1 + sol * v1
                if q0 * q0 + q1 * q1 <= r * r:
                    if x < 0.0 or sol < x:
                        x = sol
    a = v0 * v0 + v1 * v1
    b = v0 * l0 + v1 * l1
    c = l0 * l0 + l1 * l1 - r * r
    sol = _ray_quad(a, b, c)[0]
    if sol >= 0.0 and abs(l2 + sol * v2) <= h:
        if x < 0.0 or sol < x:
            x = sol
    return x


@njit(**_INLINE)
def _box_face(x, lp_i, lv_i, s_i, lp_j, lv_j, s_j, lp_k, lv_k, s_k):
    """The two faces of one box axis (engine_ray.c ray_box's inner loop): updated nearest x."""
    if abs(lv_i) > MJMINVAL:
        for side in (-1.0, 1.0):
            sol = (side * s_i - lp_i) / lv_i
            if sol >= 0.0:
                q0 = lp_j + sol * lv_j
                q1 = lp_k + sol * lv_k
                if abs(q0) <= s_j and abs(q1) <= s_k:
                    if x < 0.0 or sol < x:
                        x = sol
    return x


@njit(**_INLINE)
def _ray_box(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    s0, s1, s2 = size[g, 0], size[g, 1], size[g, 2]
    ssz = s0 * s0 + s1 * s1 + s2 * s2
    if _ray_sphere(xpos[g, 0], xpos[g, 1], xpos[g, 2], ssz, p0, p1, p2, w0, w1, w2) < 0.0:
        return -1.0
    l0, l1, l2, v0, v1, v2 = _ray_map(xpos, xmat, g, p0, p1, p2, w0, w1, w2)
    x = _box_face(-1.0, l0, v0, s0, l1, v1, s1, l2, v2, s2)
    x = _box_face(x, l1, v1, s1, l0, v0, s0, l2, v2, s2)
    return _box_face(x, l2, v2, s2, l0, v0, s0, l1, v1, s1)


@njit(**_INLINE)
def ray_geom(gtype, xpos, xmat, size, g, p0, p1, p2, w0, w1, w2):
    """mju_rayGeom for the primitive types (the constructor refuses the others)."""
    if gtype == 6:  # mjGEOM_BOX
        return _ray_box(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2)
    if gtype == 3:  # mjGEOM_CAPSULE
        return _ray_capsule(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2)
    if gtype == 2:  # mjGEOM_SPHERE
        r = size[g, 0]
        return _ray_sphere(xpos[g, 0], xpos[g, 1], xpos[g, 2], r * r, p0, p1, p2, w0, w1, w2)
    if gtype == 5:  # mjGEOM_CYLINDER
        return _ray_cylinder(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2)
    if gtype == 4:  # mjGEOM_ELLIPSOID
        return _ray_ellipsoid(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2)
    if gtype == 0:  # mjGEOM_PLANE
        return _ray_plane(xpos, xmat, size, g, p0, p1, p2, w0, w1, w2)
    return -1.0


# --------------------------------------------------------------------------------------------------
# the column caster


@njit(**_INLINE)
def _circle_radius(gtype, size, xmat, rbound, g):
    """Radius of a horizontal circle around the geom's xy centre that holds its whole footprint."""
    axis_xy = math.sqrt(xmat[g, 2] * xmat[g, 2] + xmat[g, 5] * xmat[g, 5])  # geom z axis, horizontal part
    if gtype == 2:  # sphere
        return size[g, 0]
    if gtype == 3 or gtype == 5:  # capsule, cylinder: the disc radius plus the tilted axis
        return size[g, 0] + size[g, 1] * axis_xy
    return rbound[g]  # box, ellipsoid: the bounding sphere


@njit(**_INLINE)
def _slab(o, e, half, s0, s1):
    """Clip the parameter interval [s0, s1] of the 2-D ray o + s e to the slab |.| <= half."""
    if abs(e) < 1e-300:
        return abs(o) <= half, s0, s1
    ta = (-half - o) / e
    tb = (half - o) / e
    if ta > tb:
        ta, tb = tb, ta
    return True, (ta if ta > s0 else s0), (tb if tb < s1 else s1)


@njit(**_INLINE)
def _entry_face(o0, o1, e0, e1, h0, h1, margin):
    """Where the 2-D ray o + s e (box frame, half sizes h0, h1) enters the footprint, if it enters
    through the middle of one side: (distance s, axis 0 or 1, side -1 or +1), else (-1, 0, 0).

    "The middle": the entry point is at least `margin` from the side's ends, the camera at least
    `margin` outside, and the ray not grazing the side (direction component >= 1e-3). Then, for every
    row whose ray meets that side's plane clear of the box's top and bottom, ray_box picks exactly
    that face: every other face's solution is rejected or larger by far more than rounding error.
    """
    t0 = (-h0 - o0) / e0 if e0 > 1e-3 else ((h0 - o0) / e0 if e0 < -1e-3 else -np.inf)
    t1 = (-h1 - o1) / e1 if e1 > 1e-3 else ((h1 - o1) / e1 if e1 < -1e-3 else -np.inf)
    if t0 >= t1:
        s, axis, side, other = t0, 0, (-1.0 if e0 > 0.0 else 1.0), abs(o1 + t0 * e1) <= h1 - margin
    else:
        s, axis, side, other = t1, 1, (-1.0 if e1 > 0.0 else 1.0), abs(o0 + t1 * e0) <= h0 - margin
    if s >= margin and other:
        return s, axis, side
    return -1.0, 0, 0.0


@njit(**_INLINE)
def _face_hit(xpos, xmat, size, g, a, side, p0, p1, p2, w0, w1, w2):
    """ray_box's solution on face (axis a, side) of box g: ray_map's row a, then
    (side * size[a] - lpnt[a]) / lvec[a], the same operations in the same order."""
    d0, d1, d2 = p0 - xpos[g, 0], p1 - xpos[g, 1], p2 - xpos[g, 2]
    lp = xmat[g, a] * d0 + xmat[g, 3 + a] * d1 + xmat[g, 6 + a] * d2
    lv = xmat[g, a] * w0 + xmat[g, 3 + a] * w1 + xmat[g, 6 + a] * w2
    return (side * size[g, a] - lp) / lv


@njit(**_INLINE)
def _column_range(cf, cr, ext_f, af, ar, bf, br, tan_half, width):
    """Image columns a footprint can cover: centre (cf, cr) in the camera's (forward, right) frame,
    corners at +-(af, ar) +-(bf, br); ext_f bounds its forward extent. (ok, first, last)."""
    if cf + ext_f <= 0.0:
        return False, 0, -1  # wholly behind the camera plane: no ray goes there
    if cf - ext_f <= 1e-9:
        return True, 0, width - 1  # straddles the camera plane
    u_lo, u_hi = np.inf, -np.inf
    for sa in (-1.0, 1.0):
        for sb in (-1.0, 1.0):
            u = (cr + sa * ar + sb * br) / (cf + sa * af + sb * bf)
            u_lo = u if u < u_lo else u_lo
            u_hi = u if u > u_hi else u_hi
    # column c looks along u_c = (2 (c + 0.5) / W - 1) tan_half; one column of slack each side
    c_lo = math.floor((u_lo / tan_half + 1.0) * 0.5 * width - 0.5) - 1
    c_hi = math.ceil((u_hi / tan_half + 1.0) * 0.5 * width - 0.5) + 1
    if c_hi < 0 or c_lo > width - 1:
        return False, 0, -1
    return True, max(c_lo, 0), min(c_hi, width - 1)


@njit(**_JIT)
def cast_columns(
    pnt,
    vec,
    width,
    height,
    geom_xpos,
    geom_xmat,
    geom_size,
    geom_type,
    geom_rbound,
    planes,
    zbox_gid,
    zbox_geo,
    circ_gid,
    geom_human,
    cos_over_range,
    ray_kh,
    ray_slope,
    det_row,
    cutoff,
    margin,
    cam_xmat,
    fill_vec,
    dirs,
    tan_half,
    near_idx,
    near_col,
    circ_col,
    cand_gid,
    cand_s,
    circ_sel,
    circ_geo,
    depth,
    detector,
    counts,
    scan_depth,
    scan_det,
):
    if fill_vec:  # else the caller filled vec with np.matmul
        ray_vectors(dirs, cam_xmat, vec)
    px, py, pz = pnt[0], pnt[1], pnt[2]
    reach = cutoff + margin
    for k in range(counts.shape[0]):
        counts[k] = 0

    # The camera's horizontal forward and right axes (level camera: it looks along its -z).
    fx, fy = -cam_xmat[2], -cam_xmat[5]
    qx, qy = cam_xmat[0], cam_xmat[3]
    # Static z-aligned boxes within reach of the camera (footprint distance), with the columns their
    # footprint can cover.
    n_near = 0
    for b in range(zbox_gid.shape[0]):
        rx, ry = px - zbox_geo[b, 0], py - zbox_geo[b, 1]
        cb, sb = zbox_geo[b, 2], zbox_geo[b, 3]
        hx, hy = zbox_geo[b, 4] + margin, zbox_geo[b, 5] + margin
        lx = abs(rx * cb + ry * sb) - hx
        ly = abs(-rx * sb + ry * cb) - hy
        lx = lx if lx > 0.0 else 0.0
        ly = ly if ly > 0.0 else 0.0
        if lx * lx + ly * ly > reach * reach:
            continue
        # footprint corners in the camera's (forward, right) frame
        cf = -(rx * fx + ry * fy)
        cr = -(rx * qx + ry * qy)
        af, ar = hx * (cb * fx + sb * fy), hx * (cb * qx + sb * qy)  # half x axis
        bf, br = hy * (-sb * fx + cb * fy), hy * (-sb * qx + cb * qy)  # half y axis
        ok, c_lo, c_hi = _column_range(cf, cr, abs(af) + abs(bf), af, ar, bf, br, tan_half, width)
        if ok:
            near_idx[n_near], near_col[n_near, 0], near_col[n_near, 1] = b, c_lo, c_hi
            n_near += 1
    # Circles (humans, other primitives) at their current poses, with a z range from the bounding sphere.
    n_circ = 0
    for q in range(circ_gid.shape[0]):
        gid = circ_gid[q]
        cx, cy = geom_xpos[gid, 0], geom_xpos[gid, 1]
        r = _circle_radius(geom_type[gid], geom_size, geom_xmat, geom_rbound, gid) + margin
        dx, dy = cx - px, cy - py
        if math.sqrt(dx * dx + dy * dy) - r > reach:
            continue
        # the circle's bounding square in the camera frame
        ok, c_lo, c_hi = _column_range(
            dx * fx + dy * fy, dx * qx + dy * qy, r, r, 0.0, 0.0, r, tan_half, width
        )
        if ok:
            circ_geo[n_circ, 0], circ_geo[n_circ, 1], circ_geo[n_circ, 2] = cx, cy, r
            circ_geo[n_circ, 3] = geom_xpos[gid, 2] - geom_rbound[gid]
            circ_geo[n_circ, 4] = geom_xpos[gid, 2] + geom_rbound[gid]
            circ_sel[n_circ], circ_col[n_circ, 0], circ_col[n_circ, 1] = gid, c_lo, c_hi
            n_circ += 1

    for c in range(width):
        # The column's horizontal direction (every row shares it with a level camera).
        hx, hy = vec[c, 0], vec[c, 1]
        hn = math.sqrt(hx * hx + hy * hy)
        ux, uy = hx / hn, hy / hn
        n = 0
        for t in range(n_near + n_circ):
            if t < n_near:
                if c < near_col[t, 0] or c > near_col[t, 1]:
                    continue
                b = near_idx[t]
                rx, ry = px - zbox_geo[b, 0], py - zbox_geo[b, 1]
                cb, sb = zbox_geo[b, 2], zbox_geo[b, 3]
                h0, h1 = zbox_geo[b, 4], zbox_geo[b, 5]
                o0, o1 = rx * cb + ry * sb, -rx * sb + ry * cb  # camera in the box frame
                e0, e1 = ux * cb + uy * sb, -ux * sb + uy * cb  # column direction in the box frame
                ok, s0, s1 = _slab(o0, e0, h0 + margin, -np.inf, np.inf)
                if ok:
                    ok, s0, s1 = _slab(o1, e1, h1 + margin, s0, s1)
                if not ok or s0 > s1:
                    continue
                gid, z_lo, z_hi = zbox_gid[b], zbox_geo[b, 6], zbox_geo[b, 7]
                face, axis, side = _entry_face(o0, o1, e0, e1, h0, h1, margin)
            else:
                q = t - n_near
                if c < circ_col[q, 0] or c > circ_col[q, 1]:
                    continue
                ox, oy = px - circ_geo[q, 0], py - circ_geo[q, 1]
                bb = ox * ux + oy * uy
                disc = bb * bb - (ox * ox + oy * oy - circ_geo[q, 2] * circ_geo[q, 2])
                if disc < 0.0:
                    continue
                sq = math.sqrt(disc)
                s0, s1 = -bb - sq, -bb + sq
                gid, z_lo, z_hi = circ_sel[q], circ_geo[q, 3], circ_geo[q, 4]
                face, axis, side = -1.0, 0, 0.0
            if s1 < 0.0 or s0 > reach:
                continue
            # insert by entry distance
            s_in = s0 if s0 > 0.0 else 0.0
            j = n
            while j > 0 and cand_s[c, j - 1, 0] > s_in:
                cand_gid[c, j] = cand_gid[c, j - 1]
                for k in range(8):
                    cand_s[c, j, k] = cand_s[c, j - 1, k]
                j -= 1
            cand_gid[c, j] = gid
            cand_s[c, j, 0], cand_s[c, j, 1] = s_in, s1
            cand_s[c, j, 2], cand_s[c, j, 3] = z_lo - margin, z_hi + margin
            cand_s[c, j, 4], cand_s[c, j, 5], cand_s[c, j, 6] = face, axis, side
            cand_s[c, j, 7] = z_hi - margin  # fast path: entry clearly below the top (z_lo: [2] + 2 m)
            n += 1

        col_min = np.float32(1.0)
        col_det = np.uint8(0)
        for r in range(height):
            i = r * width + c
            w0, w1, w2 = vec[i, 0], vec[i, 1], vec[i, 2]
            best, bestg = -1.0, -1
            if w0 * w0 + w1 * w1 + w2 * w2 >= MJMINVAL:  # mj_multiRay's zero-vector rule
                for p in range(planes.shape[0]):
                    gid = planes[p]
                    x = _ray_plane(geom_xpos, geom_xmat, geom_size, gid, px, py, pz, w0, w1, w2)
                    if x >= 0.0 and (best < 0.0 or x < best or (x == best and gid < bestg)):
                        best, bestg = x, gid
                kh, slope = ray_kh[i], ray_slope[i]
                for j in range(n):
                    s_in = cand_s[c, j, 0]
                    if best >= 0.0 and s_in - margin > best * kh:
                        break  # entered beyond the best hit: so are all later candidates
                    # wholly above or below the geom over its footprint: no hit possible
                    z_in = pz + slope * s_in
                    z_out = pz + slope * cand_s[c, j, 1]
                    if (z_in > cand_s[c, j, 3] and z_out > cand_s[c, j, 3]) or (
                        z_in < cand_s[c, j, 2] and z_out < cand_s[c, j, 2]
                    ):
                        continue
                    gid = cand_gid[c, j]
                    face = cand_s[c, j, 4]
                    z_face = pz + slope * face
                    if face > 0.0 and cand_s[c, j, 2] + 2.0 * margin < z_face < cand_s[c, j, 7]:
                        # The ray enters this box through the middle of a vertical face (clear of
                        # its edges by the margin): ray_box's answer is that face's solution, and it
                        # is computed here with ray_box's operations (see _face_hit).
                        a = int(cand_s[c, j, 5])
                        x = _face_hit(
                            geom_xpos, geom_xmat, geom_size, gid, a, cand_s[c, j, 6], px, py, pz, w0, w1, w2
                        )
                    else:
                        gt = geom_type[gid]
                        x = ray_geom(gt, geom_xpos, geom_xmat, geom_size, gid, px, py, pz, w0, w1, w2)
                    if x >= 0.0 and (best < 0.0 or x < best or (x == best and gid < bestg)):
                        best, bestg = x, gid
            # RaycastDepth's post-processing, same operations
            hum = 0
            if best < 0.0:
                d = 1.0
            else:
                d = best * cos_over_range[i]
                hum = geom_human[bestg + 1]
                if d > 1.0:
                    hum = 0
                    d = 1.0
            df = np.float32(d)
            depth[i] = df
            det = det_row[hum]
            detector[i] = det
            if hum > 0:
                counts[hum - 1] += 1
            if df < col_min:
                col_min = df
            if det > col_det:
                col_det = det
        scan_depth[c] = col_min + np.float32(0.0)  # -0.0 (a hit at distance 0) reads +0.0
        scan_det[c] = col_det


# --------------------------------------------------------------------------------------------------


def ray_excluded(model: mujoco.MjModel, g: int, mask: np.ndarray, exclude_body: int) -> bool:
    """engine_ray.c `ray_eliminate` with flg_static=1: body exclusion, alpha 0, geom group mask."""
    if model.geom_bodyid[g] == exclude_body:
        return True
    mat = model.geom_matid[g]
    if mat < 0 and model.geom_rgba[g, 3] == 0:
        return True
    if mat >= 0 and model.mat_rgba[mat, 3] == 0:
        return True
    group = min(mujoco.mjNGROUP - 1, max(0, int(model.geom_group[g])))
    return mask[group] == 0


def _is_z_rotation(mat: np.ndarray) -> bool:
    """A rotation about z only (z axis vertical, x and y axes horizontal)."""
    return bool(abs(mat[2]) < 1e-12 and abs(mat[5]) < 1e-12 and abs(mat[6]) < 1e-12 and abs(mat[7]) < 1e-12)


def column_geometry(model: mujoco.MjModel, mask: np.ndarray, exclude_body: int) -> dict:
    """The caster's static tables for a model: the geoms `mj_multiRay` keeps under `mask` and
    `exclude_body`, sorted into planes (tested on every ray), static boxes rotated about z only (culled
    by their footprint rectangle) and the rest (culled by a horizontal bounding circle).

    Raises ValueError for a mesh, height field or SDF among them (no exact ray test here)."""
    # Static poses (bodies welded to the world never move): one kinematics pass on scratch data.
    scratch = mujoco.MjData(model)
    mujoco.mj_kinematics(model, scratch)
    planes, zbox_gid, zbox_geo, circles = [], [], [], []
    for g in range(model.ngeom):
        if ray_excluded(model, g, mask, exclude_body):
            continue
        gtype = int(model.geom_type[g])
        if gtype not in _SUPPORTED:
            raise ValueError(
                f"depth_backend 'column' casts primitives only, but geom {model.geom(g).name or g!r} "
                f"(group {model.geom_group[g]}) is a {mujoco.mjtGeom(gtype).name}: use "
                "depth_backend='raycast'"
            )
        static = model.body_weldid[model.geom_bodyid[g]] == 0
        mat = scratch.geom_xmat[g]
        if gtype == _G_PLANE:
            planes.append(g)
        elif gtype == _G_BOX and static and _is_z_rotation(mat):
            cx, cy, cz = scratch.geom_xpos[g]
            hx, hy, hz = model.geom_size[g]
            # (centre, local x axis in the world, half sizes, z range) of the footprint
            zbox_gid.append(g)
            zbox_geo.append((cx, cy, mat[0], mat[3], hx, hy, cz - hz, cz + hz))
        else:
            circles.append(g)  # bounding-circle culling: exact, slower for long shapes
    return {
        "planes": np.array(planes, dtype=np.int32),
        "zbox_gid": np.array(zbox_gid, dtype=np.int32),
        "zbox_geo": np.array(zbox_geo, dtype=np.float64).reshape(-1, 8),
        "circ_gid": np.array(circles, dtype=np.int32),
        "geom_type": np.ascontiguousarray(model.geom_type, dtype=np.int32),
        "geom_size": np.ascontiguousarray(model.geom_size, dtype=np.float64),
        "geom_rbound": np.ascontiguousarray(model.geom_rbound, dtype=np.float64),
    }
