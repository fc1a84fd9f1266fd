"""Angles and planar frames: the one home of angle wrapping and pose transforms.

Conventions (docs/TASK.md §1): yaw is counter-clockwise from world +x; an agent's egocentric frame has
its origin at the agent's ground position, +x along its heading, +y to its left, +z up (z is kept as
is). A frame or pose is (x, y, yaw) in world coordinates.

Every function keeps the arithmetic of the code it replaced operation for operation and leaves the
input types alone (float32 observations stay float32 in the products), so results are bit-identical.
The float versions exist for per-step hot paths, where numpy's per-call overhead dominates.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "facing_cos",
    "relative_pose",
    "relative_pose_floats",
    "rotate_from_frame",
    "rotate_to_frame",
    "to_egocentric",
    "to_world",
    "to_world_xy",
    "wrap_angle",
]


def wrap_angle(angle):
    """Angle wrapped to [-pi, pi). Works elementwise on numpy arrays too."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# --- plain values (floats, numpy scalars) -----------------------------------------------------------
def rotate_to_frame(dx, dy, yaw: float) -> tuple:
    """A world vector (dx, dy) expressed in a frame heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def rotate_from_frame(x, y, yaw: float) -> tuple:
    """Inverse of :func:`rotate_to_frame`: a vector in a frame heading ``yaw`` -> world."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


def to_world_xy(x, y, frame) -> np.ndarray:
    """A point (x, y) in ``frame`` (x, y, yaw) -> world (2,) array."""
    c, s = math.cos(frame[2]), math.sin(frame[2])
    return np.array([frame[0] + c * x - s * y, frame[1] + s * x + c * y])


def relative_pose_floats(pose, frame) -> tuple[float, float, float]:
    """One pose (x, y, yaw) expressed in the frame of pose ``frame``, on plain floats."""
    x, y, yaw = pose
    fx, fy, fyaw = frame
    rx, ry = rotate_to_frame(x - fx, y - fy, fyaw)
    return rx, ry, wrap_angle(yaw - fyaw)


def facing_cos(agent_xy, agent_yaw: float, point_xy) -> float:
    """Cosine of the angle between the agent's heading and the agent->point vector (0 if coincident)."""
    dx = float(point_xy[0]) - float(agent_xy[0])
    dy = float(point_xy[1]) - float(agent_xy[1])
    dist = math.hypot(dx, dy)
    if dist == 0.0:
        return 0.0
    return (math.cos(agent_yaw) * dx + math.sin(agent_yaw) * dy) / dist


# --- arrays ---------------------------------------------------------------------------------------------
def to_egocentric(points_world, origin_xy, yaw: float) -> np.ndarray:
    """World points (..., 3) -> the frame at ``origin_xy`` heading ``yaw``. z is unchanged.

    For direction vectors pass ``origin_xy = (0, 0)`` (rotation only).
    """
    p = np.asarray(points_world, dtype=np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    dx = p[..., 0] - origin_xy[0]
    dy = p[..., 1] - origin_xy[1]
    out = np.empty(p.shape, dtype=np.float64)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = c * dy - s * dx
    out[..., 2] = p[..., 2]
    return out


def to_world(points_ego, origin_xy, yaw: float) -> np.ndarray:
    """Inverse of :func:`to_egocentric`: egocentric points (..., 3) -> world."""
    p = np.asarray(points_ego, dtype=np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.empty(p.shape, dtype=np.float64)
    out[..., 0] = origin_xy[0] + c * p[..., 0] - s * p[..., 1]
    out[..., 1] = origin_xy[1] + s * p[..., 0] + c * p[..., 1]
    out[..., 2] = p[..., 2]
    return out


def relative_pose(pose: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(x, y, yaw) poses (..., 3) expressed in the frame of pose ``frame`` (3,); yaw wrapped."""
    c, s = math.cos(frame[2]), math.sin(frame[2])
    dx, dy = pose[..., 0] - frame[0], pose[..., 1] - frame[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[..., 2] - frame[2])], axis=-1)
