"""Angles and planar frames: the one home of angle wrapping and pose transforms.

Conventions (docs/TASK.md §1): yaw is counter-clockwise from world +x; an agent's egocentric frame has
its origin at the agent's ground position, +x along its heading, +y to its left, z unchanged.
"""

from __future__ import annotations

import math

__all__ = ["wrap_angle"]


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-pi, pi). Works elementwise on numpy arrays too."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
