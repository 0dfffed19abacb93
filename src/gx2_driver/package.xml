<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gx2_driver</name>
  <version>0.1.0</version>
  <description>MicroStrain 3DM-GX2 serial driver: the binary protocol, the serial device, a byte-exact emulator on a pseudo-terminal, and the ROS 2 node publishing sensor_msgs/Imu and MagneticField.</description>
  <maintainer email="dev@inalign.invalid">inalign developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>inalign_core</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
