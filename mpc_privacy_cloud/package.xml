<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mpc_privacy_cloud</name>
  <version>0.1.0</version>
  <description>The honest-but-curious cloud: solves whatever QP it receives with Clarabel; the dense MPC builder and QP back-ends it shares with the plant side.</description>
  <maintainer email="dev@mpc-privacy.invalid">mpc-privacy developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>mpc_privacy_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>clarabel</exec_depend>
  <exec_depend>daqp</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
