"""MJCF for the agents: the robot (from `assets/robot.urdf` via yourdfpy) and capsule humanoids.

MJCF names come from `scenes.config` (ROBOT_BODY, ROBOT_JOINTS, ...; re-exported here).
Robot: body `robot` with planar joints `robot_x`, `robot_y` (slide) and `robot_yaw` (hinge), velocity
actuators `robot_vx`, `robot_vy` (world-frame m/s) and `robot_wz` (rad/s), camera `robot_camera` at
the URDF's camera_link looking along the body's +x; all geoms in GROUP_ROBOT. Joint values equal
world coordinates: the body sits at the spawn point and each joint's `ref` is that spawn value, so
`qpos[robot_x] == x` in both scene.xml and the standalone model (spawned at the origin).

Humanoid k: mocap body `human_{k}` with legs, torso, arms and head capsules (GROUP_HUMAN, visual)
reaching HUMAN_RADIUS around its vertical axis and HUMAN_HEIGHT tall, facing +x; the robot collides
with its invisible HUMAN_RADIUS cylinder `human_{k}_collider` (same group, alpha 0: no ray hits it).

Two forms of each: `ElementTree` elements for the scene builder (`robot_body_element`,
`robot_actuator_elements`, `humanoid_body_element`) and standalone MJCF strings with a single top
body for dm_control (`robot_mjcf_xml()`, `humanoid_mjcf_xml(k)`; `mjcf.from_xml_string` loads them).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from commnav.scenes.config import (
    COLLISION_BIT_AGENT,
    COLLISION_BIT_WORLD,
    GROUP_HUMAN,
    GROUP_ROBOT,
    HUMAN_COLLIDER_SUFFIX,
    HUMAN_HEIGHT,
    HUMAN_RADIUS,
    PHYSICS_TIMESTEP,
    ROBOT_ACTUATORS,
    ROBOT_BODY,
    ROBOT_CAMERA,
    ROBOT_CAMERA_HEIGHT,
    ROBOT_CTRL_LIMIT,
    ROBOT_JOINTS,
    ROBOT_KV_LINEAR,
    ROBOT_KV_YAW,
    ROBOT_RADIUS,
    human_body_name,
)

ROBOT_URDF_PATH = Path(__file__).resolve().parent / "assets" / "robot.urdf"
#: The URDF link whose origin is the camera (REP 103: x forward).
_CAMERA_LINK = "camera_link"
#: MuJoCo cameras look along their -z with +y up: x = body -y, y = body +z makes -z = body +x.
_CAMERA_XYAXES = (0.0, -1.0, 0.0, 0.0, 0.0, 1.0)
#: Shirt colours, cycled by human index, so people are told apart in renders.
_SHIRTS = (
    (0.80, 0.25, 0.20),
    (0.20, 0.45, 0.80),
    (0.25, 0.65, 0.30),
    (0.85, 0.65, 0.15),
    (0.55, 0.30, 0.70),
    (0.15, 0.65, 0.65),
    (0.85, 0.45, 0.60),
    (0.45, 0.45, 0.45),
)
_SKIN = (0.87, 0.72, 0.60)
_TROUSERS = (0.20, 0.22, 0.30)

#: Agents collide with the structure and with each other, never with the floor.
AGENT_CONTYPE = COLLISION_BIT_AGENT
AGENT_CONAFFINITY = COLLISION_BIT_AGENT
STRUCTURE_CONTYPE = COLLISION_BIT_WORLD | COLLISION_BIT_AGENT
STRUCTURE_CONAFFINITY = COLLISION_BIT_WORLD | COLLISION_BIT_AGENT


def fmt(values) -> str:
    """MJCF number list: short, exact enough, and byte-stable."""
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    return " ".join(f"{v:.6g}" if abs(v) > 1e-12 else "0" for v in arr)


# --- robot -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Geom:
    kind: str  # "cylinder" | "box" | "sphere"
    size: tuple[float, ...]  # MJCF size
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    rgba: tuple[float, float, float, float]
    collide: bool
    name: str


@dataclass(frozen=True)
class RobotDescription:
    """What the MJCF needs from the URDF: geoms, composite inertia and the camera position (base frame)."""

    geoms: tuple[_Geom, ...]
    mass: float
    com: tuple[float, float, float]
    fullinertia: tuple[float, ...]  # ixx iyy izz ixy ixz iyz about the com
    camera_pos: tuple[float, float, float]


@functools.lru_cache(maxsize=4)
def load_robot_description(urdf_path: str | Path = ROBOT_URDF_PATH) -> RobotDescription:
    """Load the robot URDF with yourdfpy and check it agrees with scenes.config."""
    import yourdfpy

    path = Path(urdf_path)
    if not path.is_file():
        raise FileNotFoundError(
            f"robot URDF {path} missing: reinstall the package (it ships scenes/assets/robot.urdf)"
        )
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    base = urdf.base_link
    colors = {m.name: m.color.rgba for m in urdf.robot.materials if m.color is not None}
    geoms: list[_Geom] = []
    masses, coms, inertias = [], [], []
    for link in urdf.robot.links:
        link_tf = urdf.get_transform(link.name, base)
        for items, collide in ((link.visuals, False), (link.collisions, True)):
            for j, item in enumerate(items):
                tf = link_tf @ (item.origin if item.origin is not None else np.eye(4))
                rgba = (0.0, 0.0, 0.0, 0.0)  # collision shapes are invisible; visuals carry the looks
                if not collide:
                    mat = item.material
                    color = mat.color.rgba if mat is not None and mat.color is not None else None
                    if color is None and mat is not None:
                        color = colors.get(mat.name)
                    rgba = tuple(float(c) for c in (color if color is not None else (0.5, 0.5, 0.5, 1.0)))
                role = "collision" if collide else "visual"
                geoms.append(
                    _geom_from_urdf(item.geometry, tf, rgba, collide, f"{link.name}_{role}_{j}", path)
                )
        if link.inertial is not None and link.inertial.mass > 0:
            tf = link_tf @ link.inertial.origin
            masses.append(float(link.inertial.mass))
            coms.append(tf[:3, 3])
            inertias.append(tf[:3, :3] @ np.asarray(link.inertial.inertia) @ tf[:3, :3].T)
    if not masses:
        raise ValueError(f"robot URDF {path} has no inertial: give base_link a mass and inertia")
    mass = float(sum(masses))
    com = sum(m * c for m, c in zip(masses, coms, strict=True)) / mass
    inertia = np.zeros((3, 3))
    for m, c, inner in zip(masses, coms, inertias, strict=True):
        d = c - com
        inertia += inner + m * (d @ d * np.eye(3) - np.outer(d, d))  # parallel-axis theorem

    _check_against_config(geoms, urdf.get_transform(_CAMERA_LINK, base), path)
    camera_pos = tuple(float(v) for v in urdf.get_transform(_CAMERA_LINK, base)[:3, 3])
    full = (inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2])
    return RobotDescription(
        geoms=tuple(geoms),
        mass=mass,
        com=tuple(float(v) for v in com),
        fullinertia=tuple(float(v) for v in full),
        camera_pos=camera_pos,
    )


def _geom_from_urdf(geometry, tf: np.ndarray, rgba, collide: bool, name: str, path: Path) -> _Geom:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(tf[:3, :3]).ravel())
    pos = tuple(float(v) for v in tf[:3, 3])
    if geometry.cylinder is not None:
        kind, size = "cylinder", (geometry.cylinder.radius, 0.5 * geometry.cylinder.length)
    elif geometry.box is not None:
        kind, size = "box", tuple(0.5 * np.asarray(geometry.box.size))
    elif geometry.sphere is not None:
        kind, size = "sphere", (geometry.sphere.radius,)
    else:
        raise ValueError(
            f"robot URDF {path}: link geometry {name} is not a box, cylinder or sphere: use primitives"
        )
    return _Geom(kind, tuple(float(s) for s in size), pos, tuple(float(q) for q in quat), rgba, collide, name)


def _check_against_config(geoms: list[_Geom], camera_tf: np.ndarray, path: Path) -> None:
    footprint = max(
        (
            g.size[0] + float(np.hypot(g.pos[0], g.pos[1]))
            for g in geoms
            if g.collide and g.kind == "cylinder"
        ),
        default=None,
    )
    if footprint is None or abs(footprint - ROBOT_RADIUS) > 1e-6:
        raise ValueError(
            f"robot URDF {path}: collision footprint radius {footprint} != ROBOT_RADIUS {ROBOT_RADIUS}: "
            "make the URDF and scenes/config.py agree"
        )
    if abs(camera_tf[2, 3] - ROBOT_CAMERA_HEIGHT) > 1e-6:
        raise ValueError(
            f"robot URDF {path}: {_CAMERA_LINK} at height {camera_tf[2, 3]:.4f} != ROBOT_CAMERA_HEIGHT "
            f"{ROBOT_CAMERA_HEIGHT}: make the URDF and scenes/config.py agree"
        )


def robot_body_element(x: float = 0.0, y: float = 0.0) -> ET.Element:
    """The robot body at (x, y) facing +x, with joint refs so that joint values are world coordinates."""
    desc = load_robot_description()
    body = ET.Element("body", name=ROBOT_BODY, pos=fmt([x, y, 0.0]))
    ET.SubElement(body, "inertial", pos=fmt(desc.com), mass=fmt(desc.mass), fullinertia=fmt(desc.fullinertia))
    ET.SubElement(body, "joint", name=ROBOT_JOINTS[0], type="slide", axis="1 0 0", ref=fmt(x))
    ET.SubElement(body, "joint", name=ROBOT_JOINTS[1], type="slide", axis="0 1 0", ref=fmt(y))
    ET.SubElement(body, "joint", name=ROBOT_JOINTS[2], type="hinge", axis="0 0 1", armature="0.01")
    for g in desc.geoms:
        attrs = {
            "name": f"{ROBOT_BODY}_{g.name}",
            "type": g.kind,
            "size": fmt(g.size),
            "pos": fmt(g.pos),
            "quat": fmt(g.quat),
            "rgba": fmt(g.rgba),
            "group": str(GROUP_ROBOT),
        }
        if g.collide:
            attrs.update(contype=str(AGENT_CONTYPE), conaffinity=str(AGENT_CONAFFINITY), condim="1")
        else:
            attrs.update(contype="0", conaffinity="0")
        ET.SubElement(body, "geom", attrs)
    ET.SubElement(body, "camera", name=ROBOT_CAMERA, pos=fmt(desc.camera_pos), xyaxes=fmt(_CAMERA_XYAXES))
    return body


def robot_actuator_elements() -> list[ET.Element]:
    """Velocity servos on the planar joints (children of <actuator>)."""
    limit = fmt([-ROBOT_CTRL_LIMIT, ROBOT_CTRL_LIMIT])
    gains = (ROBOT_KV_LINEAR, ROBOT_KV_LINEAR, ROBOT_KV_YAW)
    return [
        ET.Element("velocity", name=act, joint=joint, kv=fmt(kv), ctrlrange=limit, ctrllimited="true")
        for act, joint, kv in zip(ROBOT_ACTUATORS, ROBOT_JOINTS, gains, strict=True)
    ]


def robot_mjcf_xml() -> str:
    """Standalone MJCF of the robot (single top body `robot` at the origin, its actuators)."""
    root = _model_root("commnav_robot")
    root.find("worldbody").append(robot_body_element(0.0, 0.0))
    actuator = ET.SubElement(root, "actuator")
    actuator.extend(robot_actuator_elements())
    return to_xml_string(root)


def robot_spec() -> mujoco.MjSpec:
    """The standalone robot as an MjSpec (for MjSpec-based assembly)."""
    return mujoco.MjSpec.from_string(robot_mjcf_xml())


# --- humanoids -------------------------------------------------------------------------------------
def humanoid_body_element(index: int, x: float = 0.0, y: float = 0.0, mocap: bool = True) -> ET.Element:
    """A capsule humanoid `human_{index}` standing at (x, y), facing +x."""
    if index < 0:
        raise ValueError(f"humanoid index must be >= 0 (got {index})")
    name = human_body_name(index)
    h, r = HUMAN_HEIGHT, HUMAN_RADIUS
    shirt = (*_SHIRTS[index % len(_SHIRTS)], 1.0)
    skin, trousers = (*_SKIN, 1.0), (*_TROUSERS, 1.0)
    head_r, leg_r, arm_r, torso_r = 0.07 * h, 0.045 * h, 0.03 * h, 0.09 * h
    hip, shoulder, hand = 0.53 * h, 0.80 * h, 0.48 * h
    leg_y, arm_y = 0.055 * h, r - arm_r  # arms' outer edge at HUMAN_RADIUS: the footprint
    attrs = {"name": name, "pos": fmt([x, y, 0.0])}
    if mocap:
        attrs["mocap"] = "true"
    body = ET.Element("body", attrs)
    parts = [
        ("leg_l", [0, leg_y, leg_r, 0, leg_y, hip], leg_r, trousers),
        ("leg_r", [0, -leg_y, leg_r, 0, -leg_y, hip], leg_r, trousers),
        ("torso", [0, 0, hip + 0.02 * h, 0, 0, shoulder], torso_r, shirt),
        ("arm_l", [0, arm_y, shoulder, 0, arm_y, hand], arm_r, shirt),
        ("arm_r", [0, -arm_y, shoulder, 0, -arm_y, hand], arm_r, shirt),
    ]
    visual = {"group": str(GROUP_HUMAN), "contype": "0", "conaffinity": "0"}
    for part, fromto, radius, rgba in parts:
        ET.SubElement(
            body,
            "geom",
            name=f"{name}_{part}",
            type="capsule",
            fromto=fmt(fromto),
            size=fmt(radius),
            rgba=fmt(rgba),
            **visual,
        )
    ET.SubElement(
        body,
        "geom",
        name=f"{name}_head",
        type="sphere",
        pos=fmt([0, 0, h - head_r]),
        size=fmt(head_r),
        rgba=fmt(skin),
        **visual,
    )
    # A nose shows which way the person faces.
    ET.SubElement(
        body,
        "geom",
        name=f"{name}_nose",
        type="sphere",
        pos=fmt([head_r, 0, h - head_r]),
        size=fmt(0.2 * head_r),
        rgba=fmt(skin),
        **visual,
    )
    # The contact shape: a HUMAN_RADIUS cylinder (the ORCA disc), so robot contact starts exactly where
    # the task's radius says; alpha 0 keeps it out of renders and mj_ray depth (MuJoCo skips alpha-0 geoms).
    ET.SubElement(
        body,
        "geom",
        name=f"{name}{HUMAN_COLLIDER_SUFFIX}",
        type="cylinder",
        pos=fmt([0, 0, 0.5 * h]),
        size=fmt([r, 0.5 * h]),
        rgba="0 0 0 0",
        group=str(GROUP_HUMAN),
        contype=str(AGENT_CONTYPE),
        conaffinity=str(AGENT_CONAFFINITY),
        condim="1",
    )
    return body


def humanoid_mjcf_xml(index: int, mocap: bool = True) -> str:
    """Standalone MJCF of humanoid `index` (single top body `human_{index}` at the origin)."""
    root = _model_root(f"commnav_{human_body_name(index)}")
    root.find("worldbody").append(humanoid_body_element(index, mocap=mocap))
    return to_xml_string(root)


# --- shared XML helpers ----------------------------------------------------------------------------
def _model_root(model: str) -> ET.Element:
    root = ET.Element("mujoco", model=model)
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=fmt(PHYSICS_TIMESTEP), integrator="implicitfast")
    ET.SubElement(root, "worldbody")
    return root


def to_xml_string(root: ET.Element) -> str:
    """Indented XML text (deterministic: attribute order is insertion order)."""
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"
