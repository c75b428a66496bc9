<?xml version="1.0"?>
<!-- A UR5-like 6-joint arm: the UR5's standard Denavit-Hartenberg geometry with masses and inertias of
     its size (not the vendor's model). Joint i+1 sits at (a_i, 0, d_i) in link i, turned by Rx(alpha_i);
     link i's frame is DH frame i-1 turned by q_i about z. Written for jaxhydro's tests and benchmarks (MIT). -->
<robot name="six_dof">
  <link name="base_link"/>
  <link name="shoulder_pan_link">
    <inertial><origin xyz="0 -0.00193 0.063549" rpy="1.5707963267948966 0 0"/><mass value="3.7"/>
      <inertia ixx="0.0103" ixy="0" ixz="0" iyy="0.0103" iyz="0" izz="0.0067"/></inertial>
  </link>
  <link name="shoulder_lift_link">
    <inertial><origin xyz="-0.2125 0 0.11336" rpy="0 0 0"/><mass value="8.393"/>
      <inertia ixx="0.1339" ixy="0" ixz="0" iyy="0.1339" iyz="0" izz="0.0151"/></inertial>
  </link>
  <link name="elbow_link">
    <inertial><origin xyz="-0.24225 0 0.0265" rpy="0 0 0"/><mass value="2.275"/>
      <inertia ixx="0.0312" ixy="0" ixz="0" iyy="0.0312" iyz="0" izz="0.004"/></inertial>
  </link>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 -0.01634 0.10735" rpy="1.5707963267948966 0 0"/><mass value="1.219"/>
      <inertia ixx="0.0026" ixy="0" ixz="0" iyy="0.0026" iyz="0" izz="0.0022"/></inertial>
  </link>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0.01634 0.09285" rpy="-1.5707963267948966 0 0"/><mass value="1.219"/>
      <inertia ixx="0.0026" ixy="0" ixz="0" iyy="0.0026" iyz="0" izz="0.0022"/></inertial>
  </link>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 0.081141" rpy="0 0 0"/><mass value="0.1879"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
  </link>
  <link name="tool0"/>
  <joint name="shoulder_pan_joint" type="revolute"><parent link="base_link"/><child link="shoulder_pan_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="shoulder_lift_joint" type="revolute"><parent link="shoulder_pan_link"/><child link="shoulder_lift_link"/>
    <origin xyz="0 0 0.089159" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="elbow_joint" type="revolute"><parent link="shoulder_lift_link"/><child link="elbow_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="wrist_1_joint" type="revolute"><parent link="elbow_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.39225 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="wrist_2_joint" type="revolute"><parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 0 0.10915" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="wrist_3_joint" type="revolute"><parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0 0.09465" rpy="-1.5707963267948966 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="150" velocity="3.15"/></joint>
  <joint name="tool0_joint" type="fixed"><parent link="wrist_3_link"/><child link="tool0"/><origin xyz="0 0 0.0823" rpy="0 0 0"/></joint>
</robot>
