<?xml version="1.0"?>
<!-- A 4-joint chain whose joint frames are rotated (rpy) and whose axes are not unit x/y/z,
     with fixed joints between moving ones, a continuous joint, rotated inertial frames and
     full inertia tensors. Written for jaxhydro's tests (MIT licence, as the package). -->
<robot name="rotated_chain">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.02 -0.01 0.15" rpy="0.1 -0.2 0.3"/><mass value="4.0"/>
      <inertia ixx="0.05" ixy="0.002" ixz="-0.001" iyy="0.04" iyz="0.003" izz="0.02"/></inertial>
  </link>
  <link name="l1_flange">
    <inertial><origin xyz="0 0 0.02"/><mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.002"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.2 0.01 0.0" rpy="0 0.4 0"/><mass value="3.0"/>
      <inertia ixx="0.004" ixy="0.0005" ixz="0.0002" iyy="0.06" iyz="-0.0004" izz="0.06"/></inertial>
  </link>
  <link name="l3">
    <inertial><origin xyz="0.15 0 0.02" rpy="0.5 0 -0.3"/><mass value="2.0"/>
      <inertia ixx="0.003" ixy="-0.0002" ixz="0" iyy="0.02" iyz="0.0001" izz="0.021"/></inertial>
  </link>
  <link name="l4">
    <inertial><origin xyz="0.0 0.03 0.05"/><mass value="0.8"/>
      <inertia ixx="0.0015" ixy="0" ixz="0.0001" iyy="0.0012" iyz="0" izz="0.0009"/></inertial>
  </link>
  <link name="tool"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0.01 0.02 0.1" rpy="0.05 -0.1 0.2"/><axis xyz="0.1 0.2 0.97"/>
    <limit lower="-2.5" upper="2.5" effort="100" velocity="2"/>
  </joint>
  <joint name="flange" type="fixed">
    <parent link="l1"/><child link="l1_flange"/><origin xyz="0 0 0.3" rpy="0.3 0 0"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1_flange"/><child link="l2"/>
    <origin xyz="0.0 0.05 0.04" rpy="1.2 0.3 -0.4"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-1.8" upper="1.6" effort="100" velocity="2"/>
  </joint>
  <joint name="j3" type="continuous">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0.4 0 0.01" rpy="-0.2 0.1 0.7"/><axis xyz="-0.48 0.6 0.64"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="l3"/><child link="l4"/>
    <origin xyz="0.3 0.02 0" rpy="0 1.5707963267948966 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="50" velocity="3"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="l4"/><child link="tool"/><origin xyz="0.02 0 0.12" rpy="0 0 0.5"/>
  </joint>
</robot>
