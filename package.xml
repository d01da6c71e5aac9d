<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>virtual_cavity</name>
  <version>0.1.0</version>
  <description>Virtual CW 9-cell TESLA SRF cavity (1.3 GHz) with Lorentz-force detuning, microphonics, a piezo tuner with delay, and LLRF / tuner control loops (PI, ADRC, adaptive feedforward) as ROS 2 nodes in lockstep under a simulated clock.</description>
  <maintainer email="virtual-cavity@example.org">virtual_cavity developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- the compiled step core -->
  <exec_depend>python3-numba</exec_depend>
  <!-- ros2 launch virtual_cavity virtual_cavity.launch.py (launch/, docs/launch.md) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- the config directory of a colcon install (sim/config.py) -->
  <exec_depend>ament_index_python</exec_depend>
  <!-- Runtime dependencies without a rosdep key (ros/rosdistro rosdep/python.yaml has none for
       them): installed from PyPI by `pip install .` (setup.py install_requires):
       control (python-control, loop analysis), mcap >= 1.6 < 1.7 and mcap-ros2-support
       (recordings), threadpoolctl (one BLAS thread in the nodes and the paper analysis), zlib-ng (the
       bags' CRC-32; without it zlib's, the same values). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
