<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>tf2_msgs/msg/TFMessage only, as ros2/geometry2 (jazzy) defines it, so the live view can publish /tf:
    no PyPI wheel of Jazzy provides tf2_msgs. The definition is upstream's byte for byte, so its type hash and DDS type
    name are those RViz, tf2_ros and the ros2 tools use; where a ROS installation's own tf2_msgs is found, it is the
    same message.</description>
  <maintainer email="maintainers@abf-ros.invalid">abf-ros maintainers</maintainer>
  <license>BSD-3-Clause</license>
  <url type="repository">https://github.com/ros2/geometry2/tree/jazzy/tf2_msgs</url>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
