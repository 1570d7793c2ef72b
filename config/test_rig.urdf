<?xml version="1.0"?>
<!--
  Single-joint AG1 test rig of the paper: one AG1 group turning a link with a handle that a
  person moves by hand.

  ASSUMED GEOMETRY. The paper gives only the link-side inertia, Jl = 0.7 kg m^2, and says
  the experiment's axis is vertical (tau_g = 0). The link below is chosen to reproduce
  exactly that: a 4.0 kg arm whose centre of mass is 0.35 m from the axis
  (4.0 * 0.35^2 = 0.49 kg m^2) plus 0.21 kg m^2 about its own centre of mass, so
  Jl = 0.70 kg m^2 about the joint axis. The joint is named J1 so the rig can stand in for
  any AG1 joint's agent; limits follow the +-60 deg manual motion of the experiment with a
  margin, AG1's 10 rpm output speed and its 150 Nm torque limit.

  Frames: base fixed in space on the rig's axis, z up (gravity -z), joint axis +z, so
  gravity exerts no torque on the joint. Zero pose: link along +x. Contact point: handle.
-->
<robot name="ag1_test_rig">
  <link name="base"/>

  <joint name="J1" type="revolute">
    <parent link="base"/>
    <child link="rig_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.3" upper="1.3" velocity="1.0471975512" effort="150"/>
  </joint>

  <link name="rig_link">
    <inertial>
      <origin xyz="0.35 0 0" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.21" iyz="0" izz="0.21"/>
    </inertial>
  </link>

  <joint name="handle_mount" type="fixed">
    <parent link="rig_link"/>
    <child link="handle"/>
    <origin xyz="0.5 0 0.1" rpy="0 0 0"/>
  </joint>
  <link name="handle"/>
</robot>
