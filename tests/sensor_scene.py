"""A small hand-built test scene for the depth / detector sensors (tests/test_sensors.py).

It follows the DESIGN.md naming and geom-group conventions that `tasks/sensors.py` relies on, and
nothing else: a finite floor plane (group FLOOR), box walls (group STRUCTURE), a visual-only mesh in
group VISUAL_MESH standing right in front of the camera (sensors must see through it), a robot
(`robot`, joints `robot_x`/`robot_y`/`robot_yaw`, camera `robot_camera` at ROBOT_CAMERA_HEIGHT
looking along the body +x, geoms in group ROBOT, including a "visor" box right in front of the
lens on a child body) and SCENE_HUMANS mocap capsule humanoids `human_k` (group HUMAN).

Layout (robot at the origin, yaw 0, looking along world +x):
  - `wall_0`: its near face is the plane x = WALL_X, spanning y in [-5, 5];
  - `wall_1`: a short wall at x = OCCLUDER_X covering y in OCCLUDER_Y (to hide human 2);
  - `mesh_0`: visual-only mesh box at x = 1.5 covering the view centre;
  - humans: 0 and 1 in the open in front of wall_0, 2 hidden behind wall_1.
Behind the robot (world -x) there are no walls, only floor up to x = -FLOOR_HALF.
"""

from __future__ import annotations

import mujoco
import numpy as np

from commnav.scenes import config as scene_cfg

#: x of the plane of wall_0's near face (m).
WALL_X = 3.0
#: Half extent of the square floor plane (m).
FLOOR_HALF = 10.0
#: Short occluding wall: near-face x and y span (m).
OCCLUDER_X = 1.5
OCCLUDER_Y = (-1.6, -0.3)
#: Human ground positions (x, y); human 2 stands behind the occluder.
HUMAN_XY = ((2.0, 0.6), (2.2, 1.3), (2.5, -1.2))
#: Visual-only mesh centre x (m): between the robot and wall_0, covering the view centre.
MESH_X = 1.2


def _box_mesh_vertices(half: tuple[float, float, float]) -> list[float]:
    hx, hy, hz = half
    return [float(v) for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz) for v in (x, y, z)]


def build_sensor_spec(num_humans: int = scene_cfg.SCENE_HUMANS) -> mujoco.MjSpec:
    """The test scene as an MjSpec (not compiled)."""
    spec = mujoco.MjSpec()
    spec.modelname = "sensor_test"
    spec.option.timestep = scene_cfg.PHYSICS_TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world = spec.worldbody
    world.add_light(name="sun", pos=[0, 0, 6], dir=[0, 0, -1])

    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[FLOOR_HALF, FLOOR_HALF, 0.1],
        group=scene_cfg.GROUP_FLOOR,
        rgba=[0.8, 0.8, 0.8, 1],
    )
    half_t = scene_cfg.WALL_THICKNESS / 2
    half_h = scene_cfg.WALL_HEIGHT / 2
    occ_cy, occ_hy = np.mean(OCCLUDER_Y), (OCCLUDER_Y[1] - OCCLUDER_Y[0]) / 2
    walls = [
        ((WALL_X + half_t, 0.0, half_h), (half_t, 5.0, half_h)),
        ((OCCLUDER_X + half_t, float(occ_cy), half_h), (half_t, float(occ_hy), half_h)),
    ]
    for i, (pos, size) in enumerate(walls):
        world.add_geom(
            name=f"wall_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(size),
            group=scene_cfg.GROUP_STRUCTURE,
            rgba=[0.6, 0.5, 0.4, 1],
        )

    # Visual-only floorplan-mesh stand-in: a box mesh right across the line of sight.
    spec.add_mesh(name="floorplan", uservert=_box_mesh_vertices((0.1, 0.8, 1.5)))
    world.add_geom(
        name="mesh_0",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname="floorplan",
        pos=[MESH_X, 0, 1.5],
        group=scene_cfg.GROUP_VISUAL_MESH,
        contype=0,
        conaffinity=0,
        rgba=[0.9, 0.9, 0.9, 1],
    )

    robot = world.add_body(name="robot")
    robot.add_joint(name="robot_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    robot.add_joint(name="robot_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
    robot.add_joint(name="robot_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    robot.add_geom(
        name="robot_base",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[scene_cfg.ROBOT_RADIUS, 0.15, 0],
        pos=[0, 0, 0.16],
        group=scene_cfg.GROUP_ROBOT,
        mass=20.0,
    )
    # Camera frame: x = body -y (image right), y = body +z (image up), so it looks along body +x.
    robot.add_camera(
        name="robot_camera",
        pos=[0, 0, scene_cfg.ROBOT_CAMERA_HEIGHT],
        xyaxes=[0, -1, 0, 0, 0, 1],
    )
    mast = robot.add_body(name="robot_mast")
    mast.add_geom(
        name="robot_mast",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.03, 0.55, 0],
        pos=[0, 0, 0.85],
        group=scene_cfg.GROUP_ROBOT,
        mass=1.0,
        contype=0,
        conaffinity=0,
    )
    # A visor 10 cm in front of the lens: blocks every ray unless robot geoms are skipped.
    mast.add_geom(
        name="robot_visor",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.01, 0.5, 0.4],
        pos=[0.1, 0, scene_cfg.ROBOT_CAMERA_HEIGHT],
        group=scene_cfg.GROUP_ROBOT,
        mass=0.1,
        contype=0,
        conaffinity=0,
    )

    r, h = scene_cfg.HUMAN_RADIUS, scene_cfg.HUMAN_HEIGHT
    head_r = 0.6 * r
    for k in range(num_humans):
        x, y = HUMAN_XY[k % len(HUMAN_XY)]
        body = world.add_body(name=f"human_{k}", mocap=True, pos=[x, y, 0])
        body.add_geom(
            name=f"human_{k}_torso",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, r, 0, 0, h - 2 * head_r - r],
            size=[r, 0, 0],
            group=scene_cfg.GROUP_HUMAN,
            rgba=[0.2, 0.3, 0.8, 1],
        )
        body.add_geom(
            name=f"human_{k}_head",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[head_r, 0, 0],
            pos=[0, 0, h - head_r],
            group=scene_cfg.GROUP_HUMAN,
            rgba=[0.9, 0.7, 0.6, 1],
        )
    return spec


def build_sensor_model(num_humans: int = scene_cfg.SCENE_HUMANS) -> mujoco.MjModel:
    return build_sensor_spec(num_humans).compile()


def human_body_ids(model: mujoco.MjModel) -> list[int]:
    ids = []
    k = 0
    while (bid := mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"human_{k}")) >= 0:
        ids.append(bid)
        k += 1
    return ids


def set_robot_pose(model: mujoco.MjModel, data: mujoco.MjData, x: float, y: float, yaw: float) -> None:
    """Place the robot and recompute poses (sensors read geom_xpos and cam_xpos)."""
    for name, value in (("robot_x", x), ("robot_y", y), ("robot_yaw", yaw)):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = value
    update_poses(model, data)


def update_poses(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    # mj_kinematics alone leaves cam_xpos / cam_xmat stale: cameras are placed by mj_camlight.
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)


def set_human_xy(model: mujoco.MjModel, data: mujoco.MjData, k: int, x: float, y: float) -> None:
    mocap = model.body_mocapid[model.body(f"human_{k}").id]
    data.mocap_pos[mocap] = (x, y, 0.0)
    update_poses(model, data)
