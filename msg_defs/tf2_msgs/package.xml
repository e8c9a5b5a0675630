<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- Wire-compatible stand-in for ROS 2's tf2_msgs, holding only msg/TFMessage (same definition, so
       the same RIHS01 type hash). Built by tools/build_interfaces.py only where `import tf2_msgs.msg`
       fails (tf2_msgs is not on PyPI). COLCON_IGNORE beside this file keeps colcon from building it
       over a real tf2_msgs; test/test_colcon.py copies it into a workspace only when none exists. -->
  <name>tf2_msgs</name>
  <version>0.43.0</version>
  <description>Wire-compatible subset of tf2_msgs (TFMessage only) for installs without a system ROS 2.</description>
  <maintainer email="dev@grape-yield-ros.invalid">grape_yield_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
