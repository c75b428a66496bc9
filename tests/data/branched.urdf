<?xml version="1.0"?>
<!-- A branched tree: a 3-joint arm whose middle link carries a locked 2-joint side branch,
     whose last link carries a gripper of two prismatic fingers, and a second arm on the
     base that the chain does not use. The chain from base to tool locks every joint off it
     and lumps its subtree into the link it hangs from. Written for jaxhydro's tests (MIT). -->
<robot name="branched">
  <link name="base">
    <inertial><mass value="20"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
  </link>
  <link name="upper">
    <inertial><origin xyz="0 0 0.2"/><mass value="6"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.02"/></inertial>
  </link>
  <link name="middle">
    <inertial><origin xyz="0.25 0 0"/><mass value="4"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.09" iyz="0" izz="0.09"/></inertial>
  </link>
  <link name="side_1">
    <inertial><origin xyz="0 0.1 0" rpy="0.2 0 0"/><mass value="1.5"/>
      <inertia ixx="0.005" ixy="0.001" ixz="0" iyy="0.002" iyz="0" izz="0.005"/></inertial>
  </link>
  <link name="side_2">
    <inertial><origin xyz="0 0.08 0.02"/><mass value="0.7"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.001"/></inertial>
  </link>
  <link name="forearm">
    <inertial><origin xyz="0.2 0 0.01"/><mass value="2.5"/>
      <inertia ixx="0.003" ixy="0" ixz="0.0003" iyy="0.04" iyz="0" izz="0.04"/></inertial>
  </link>
  <link name="palm">
    <inertial><origin xyz="0.03 0 0"/><mass value="0.6"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.0006" iyz="0" izz="0.0006"/></inertial>
  </link>
  <link name="finger_left">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.1"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00005" iyz="0" izz="0.00005"/></inertial>
  </link>
  <link name="finger_right">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.1"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00005" iyz="0" izz="0.00005"/></inertial>
  </link>
  <link name="tool"/>
  <link name="other_arm">
    <inertial><origin xyz="0 0 0.1"/><mass value="3"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="waist" type="revolute">
    <parent link="base"/><child link="upper"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="100" velocity="2"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="upper"/><child link="middle"/><origin xyz="0 0 0.4" rpy="0 0 0.3"/><axis xyz="0 -1 0"/>
    <limit lower="-2" upper="2" effort="100" velocity="2"/>
  </joint>
  <joint name="side_a" type="revolute">
    <parent link="middle"/><child link="side_1"/><origin xyz="0.2 0.05 0" rpy="0.4 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
  </joint>
  <joint name="side_b" type="revolute">
    <parent link="side_1"/><child link="side_2"/><origin xyz="0 0.15 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="middle"/><child link="forearm"/><origin xyz="0.5 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2.5" upper="2.5" effort="100" velocity="2"/>
  </joint>
  <joint name="wrist_mount" type="fixed">
    <parent link="forearm"/><child link="palm"/><origin xyz="0.4 0 0" rpy="0.1 0.2 0"/>
  </joint>
  <joint name="finger_left_joint" type="prismatic">
    <parent link="palm"/><child link="finger_left"/><origin xyz="0.06 0.02 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="10" velocity="0.1"/>
  </joint>
  <joint name="finger_right_joint" type="prismatic">
    <parent link="palm"/><child link="finger_right"/><origin xyz="0.06 -0.02 0"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="10" velocity="0.1"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="palm"/><child link="tool"/><origin xyz="0.1 0 0"/>
  </joint>
  <joint name="other" type="revolute">
    <parent link="base"/><child link="other_arm"/><origin xyz="0.3 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
  </joint>
</robot>
