<?xml version="1.0"?>
<!-- A 2-joint arm on a tilted mount: world -> (fixed, 1 m up, turned about x and z) -> base_link,
     then two revolute joints. The chain from world to tip must carry the mount's transform.
     Written for jaxhydro's tests (MIT). -->
<robot name="wall_mounted">
  <link name="world"/>
  <link name="base_link">
    <inertial><mass value="5"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
  </link>
  <link name="l1">
    <inertial><origin xyz="0.25 0 0"/><mass value="3"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.06"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.2 0.02 0" rpy="0 0 0.2"/><mass value="1.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0.0001" izz="0.02"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="mount" type="fixed">
    <parent link="world"/><child link="base_link"/><origin xyz="0.1 -0.2 1.0" rpy="1.5707963267948966 0 0.4"/>
  </joint>
  <joint name="j1" type="revolute">
    <parent link="base_link"/><child link="l1"/><origin xyz="0 0 0.05"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="100" velocity="2"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="100" velocity="2"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="l2"/><child link="tip"/><origin xyz="0.4 0 0"/>
  </joint>
</robot>
