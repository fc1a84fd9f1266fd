"""dm_control composer entities: the house arena, the robot and the capsule humanoids.

Each entity owns one MJCF model and knows only its own elements; the task composes them. The MJCF
comes from the scene pipeline (`scenes.agents`, the house folder's `house.xml`), so a built
scene and the task always agree on geometry.
"""

from __future__ import annotations

from dm_control import composer, mjcf

from commnav.scenes import agents
from commnav.scenes import config as scene_cfg


class HouseArena(composer.Arena):
    """A built house (walls, furniture, floor, lights) loaded from its `house.xml`."""

    def _build(self, house_xml_path, name: str = "house"):
        self._mjcf_root = mjcf.from_path(str(house_xml_path))
        self._mjcf_root.model = name

    @property
    def mjcf_model(self):
        return self._mjcf_root


class Robot(composer.Entity):
    """The planar mobile base (x, y, yaw slides/hinge, velocity actuators, mast camera)."""

    def _build(self, name: str = scene_cfg.ROBOT_BODY):
        self._mjcf_root = mjcf.from_xml_string(agents.robot_mjcf_xml())
        self._mjcf_root.model = name

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def joints(self):
        return [self._mjcf_root.find("joint", n) for n in scene_cfg.ROBOT_JOINTS]

    @property
    def actuators(self):
        return [self._mjcf_root.find("actuator", n) for n in scene_cfg.ROBOT_ACTUATORS]

    @property
    def camera(self):
        return self._mjcf_root.find("camera", scene_cfg.ROBOT_CAMERA)

    @property
    def base_body(self):
        return self._mjcf_root.find("body", scene_cfg.ROBOT_BODY)


class Humanoid(composer.Entity):
    """A kinematic capsule humanoid.

    MuJoCo only accepts mocap bodies as direct children of the world, and PyMJCF attaches an entity
    inside an attachment-frame body; so the humanoid's own body is a plain body and the task marks the
    attachment frame itself as the mocap body (see `attach_to`).
    """

    def _build(self, index: int):
        self.index = index
        self._mjcf_root = mjcf.from_xml_string(agents.humanoid_mjcf_xml(index))
        self._mjcf_root.model = scene_cfg.human_body_name(index)
        for body in self._mjcf_root.find_all("body"):
            body.mocap = None

    @property
    def mjcf_model(self):
        return self._mjcf_root

    def attach_to(self, arena: composer.Arena):
        frame = arena.attach(self)
        frame.mocap = "true"
        return frame
