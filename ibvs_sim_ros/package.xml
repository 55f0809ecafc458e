<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ibvs_sim_ros</name>
  <version>0.1.0</version>
  <description>Simulated unicycle robot with a forward camera above a ground feature point:
    images rendered with OpenCV's projection, camera info, odometry and a simulated clock.</description>
  <maintainer email="maintainers@example.org">ibvs_ilqg_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- the topic names, frames and sign conventions live in one module of ibvs_ilqg_ros -->
  <exec_depend>ibvs_ilqg_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
