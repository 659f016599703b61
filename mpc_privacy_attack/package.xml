<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mpc_privacy_attack</name>
  <version>0.1.0</version>
  <description>The eavesdropper that learns A, B and eigenvalues from what the cloud sees; rosbag2 recording with rosbags; offline analysis and the paper's figures.</description>
  <maintainer email="dev@mpc-privacy.invalid">mpc-privacy developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>mpc_privacy_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>mpc_privacy_cloud</exec_depend>
  <exec_depend>mpc_privacy_plant</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
