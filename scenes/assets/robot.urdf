<?xml version="1.0"?>
<!-- CommNav mobile base: a planar (x, y, yaw) robot with a camera mast.
     Must agree with scenes/config.py: base collision cylinder radius = ROBOT_RADIUS (0.25 m),
     camera_link origin height = ROBOT_CAMERA_HEIGHT (1.2 m); scenes/agents.py checks both on load.
     Frames follow REP 103: x forward, y left, z up. The planar joints are added by the MJCF converter. -->
<robot name="commnav_base">
  <material name="base_grey"><color rgba="0.30 0.32 0.36 1"/></material>
  <material name="bumper_black"><color rgba="0.08 0.08 0.08 1"/></material>
  <material name="mast_silver"><color rgba="0.70 0.72 0.75 1"/></material>
  <material name="camera_blue"><color rgba="0.15 0.35 0.75 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <mass value="20.0"/>
      <!-- solid cylinder r = 0.25, h = 0.3: ixx = m (3r^2 + h^2) / 12, izz = m r^2 / 2 -->
      <inertia ixx="0.4625" ixy="0" ixz="0" iyy="0.4625" iyz="0" izz="0.625"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <geometry><cylinder radius="0.25" length="0.26"/></geometry>
      <material name="base_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.25" length="0.04"/></geometry>
      <material name="bumper_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.2" rpy="0 0 0"/>
      <geometry><cylinder radius="0.25" length="0.4"/></geometry>
    </collision>
  </link>

  <link name="mast_link">
    <inertial>
      <origin xyz="0 0 0.42" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.06" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.0005"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.42" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.84"/></geometry>
      <material name="mast_silver"/>
    </visual>
  </link>
  <joint name="mast_joint" type="fixed">
    <parent link="base_link"/>
    <child link="mast_link"/>
    <origin xyz="-0.08 0 0.3" rpy="0 0 0"/>
  </joint>

  <link name="camera_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0003"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.05 0.14 0.05"/></geometry>
      <material name="camera_blue"/>
    </visual>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="mast_link"/>
    <child link="camera_link"/>
    <origin xyz="0.1 0 0.9" rpy="0 0 0"/>
  </joint>
</robot>
