<?xml version="1.0"?>
<!-- A synthetic 3-joint arm for tests: no joint count, name or link count is special. -->
<robot name="arm3">
  <link name="base_link">
    <visual><geometry><mesh filename="meshes/base.obj"/></geometry></visual>
  </link>
  <joint name="yaw" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>
  <link name="link1">
    <visual><geometry><mesh filename="meshes/link1.obj"/></geometry></visual>
  </link>
  <joint name="pitch" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/>
  </joint>
  <link name="link2">
    <visual><geometry><mesh filename="meshes/link2.obj"/></geometry></visual>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0.2" upper="2.4" effort="10" velocity="1"/>
  </joint>
  <link name="link3">
    <visual><geometry><mesh filename="meshes/link3.obj"/></geometry></visual>
  </link>
  <joint name="tip_fixed" type="fixed">
    <parent link="link3"/><child link="tip"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
