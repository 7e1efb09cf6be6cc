<?xml version="1.0"?>
<!--
  RoboShip large-stroke manipulator, nominal model.

  This is the one file to replace with the measured arm. Every number here is
  an assumption (the report gives no dimensions); docs/arm-model.md says where
  each comes from. Frames: x along the arm at q = 0 (arm stretched out
  horizontally), z up. Units: metres, kilograms, radians.

  Servos: J1, J3, J4, J5 one MX-106 each (165 g); J2 two MX-106 (master and
  slave, 330 g, mounted on the turret); J6 one MX-28 (77 g). Each servo's mass
  is lumped into the link that carries it.
-->
<robot name="roboship">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.02"/>
      <mass value="0.4"/>
      <inertia ixx="0.0006" iyy="0.0006" izz="0.0008" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02"/>
      <geometry><cylinder radius="0.06" length="0.04"/></geometry>
    </visual>
  </link>

  <!-- J1: base yaw (MX-106 in the base). -->
  <joint name="J1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.04"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="7.4" velocity="4.7"/>
  </joint>
  <!-- Turret: bracket plus the two joint-2 MX-106 (2 x 0.165 kg). -->
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.06"/>
      <mass value="0.48"/>
      <inertia ixx="0.0010" iyy="0.0010" izz="0.0008" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><box size="0.07 0.10 0.10"/></geometry>
    </visual>
    <!-- Collision capsule (turret, J1 to J2; hit by link5 and the tool): a cylinder here, turned into a coal capsule of the same radius and length at load (urdfdom drops capsule). -->
    <collision>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.05" length="0.10"/></geometry>
    </collision>
  </link>

  <!-- J2: shoulder pitch, two MX-106 as master and slave. Positive lifts the arm. -->
  <joint name="J2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.10"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.7453" upper="1.7453" effort="14.8" velocity="4.7"/>
  </joint>
  <!-- Upper arm: aluminium square tube 0.34 m with brackets and cables (0.36 kg) plus the J3 MX-106 at the elbow. -->
  <link name="link2">
    <inertial>
      <origin xyz="0.228 0 0"/>
      <mass value="0.525"/>
      <inertia ixx="0.0004" iyy="0.0060" izz="0.0060" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0.17 0 0"/>
      <geometry><box size="0.34 0.05 0.04"/></geometry>
    </visual>
    <!-- Collision capsule J2 to J3. -->
    <collision>
      <origin xyz="0.17 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.34"/></geometry>
    </collision>
  </link>

  <!-- J3: elbow pitch. -->
  <joint name="J3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.34 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6180" upper="2.6180" effort="7.4" velocity="4.7"/>
  </joint>
  <!-- Forearm, first part: bracket (0.10 kg) plus the J4 MX-106. -->
  <link name="link3">
    <inertial>
      <origin xyz="0.054 0 0"/>
      <mass value="0.265"/>
      <inertia ixx="0.0002" iyy="0.0004" izz="0.0004" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0.06 0 0"/>
      <geometry><box size="0.12 0.05 0.05"/></geometry>
    </visual>
    <!-- Collision capsule J3 to J4. -->
    <collision>
      <origin xyz="0.06 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.12"/></geometry>
    </collision>
  </link>

  <!-- J4: forearm roll. -->
  <joint name="J4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.12 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.9671" upper="2.9671" effort="7.4" velocity="4.7"/>
  </joint>
  <!-- Forearm, second part: tube 0.18 m with brackets (0.20 kg) plus the J5 MX-106. -->
  <link name="link4">
    <inertial>
      <origin xyz="0.123 0 0"/>
      <mass value="0.365"/>
      <inertia ixx="0.0002" iyy="0.0012" izz="0.0012" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <!-- URDF cylinders run along their z-axis: turned onto the link's x-axis. -->
      <origin xyz="0.09 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="0.18"/></geometry>
    </visual>
    <!-- Collision capsule J4 to J5. -->
    <collision>
      <origin xyz="0.09 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="0.18"/></geometry>
    </collision>
  </link>

  <!-- J5: wrist pitch. -->
  <joint name="J5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0.18 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0071" upper="2.0071" effort="7.4" velocity="4.7"/>
  </joint>
  <!-- Wrist: bracket (0.06 kg) plus the J6 MX-28. -->
  <link name="link5">
    <inertial>
      <origin xyz="0.038 0 0"/>
      <mass value="0.137"/>
      <inertia ixx="0.00005" iyy="0.0001" izz="0.0001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0.035 0 0"/>
      <geometry><box size="0.07 0.04 0.04"/></geometry>
    </visual>
    <!-- Collision capsule J5 to J6. -->
    <collision>
      <origin xyz="0.035 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="0.07"/></geometry>
    </collision>
  </link>

  <!-- J6: wrist yaw, the MX-28 (position servo), perpendicular to J5. -->
  <joint name="J6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0.07 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6180" upper="2.6180" effort="2.5" velocity="5.7"/>
  </joint>
  <!-- End-effector body: electromagnet, small stroke and sensor (0.60 kg payload) on a 0.15 kg adapter. -->
  <link name="link6">
    <inertial>
      <origin xyz="0.08 0 0"/>
      <mass value="0.75"/>
      <inertia ixx="0.0008" iyy="0.0010" izz="0.0010" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0.065 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.045" length="0.13"/></geometry>
    </visual>
    <!-- Collision capsule of the tool ("ee"): J6 toward the tool frame, ending 6 cm short of the magnet face (0.13 m), which touches the setpoint wall by design. -->
    <collision>
      <origin xyz="0.035 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
    </collision>
  </link>

  <!-- Tool frame at the magnet face: y is the tool axis, pointing into the wall. -->
  <joint name="ee_fixed" type="fixed">
    <parent link="link6"/>
    <child link="ee"/>
    <origin xyz="0.13 0 0" rpy="0 0 -1.5707963267948966"/>
  </joint>
  <link name="ee"/>
</robot>
