<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>morl_control</name>
  <version>0.1.0</version>
  <description>Multiobjective reinforcement learning control of a simulated deep-drawing press
    (blank-holder force), reconfigurable at runtime, with MCAP episode logs.</description>
  <maintainer email="dev@morl-control.invalid">morl_control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- requirements.txt pins torch 2.13.0 (a CPU wheel); the rosdep key gives the distribution's torch -->
  <exec_depend>python3-torch</exec_depend>
  <!-- a pip key; it brings mcap, which has no rosdep key of its own -->
  <exec_depend>mcap-ros2-support</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>
  <!-- pyarrow (the study's records, morl-study) has no rosdep key: requirements.txt installs it -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
