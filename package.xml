<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_planner</name>
  <version>0.1.0</version>
  <description>
    Simulation and planning of steerable bevel-tip needle insertion through a 2D slice of
    deformable soft tissue: a plain-Python core (FEM tissue model, needle-tissue interaction,
    planner) with ROS 2 nodes for planning (service + action) and simulation (RViz markers).
  </description>
  <maintainer email="maintainers@users.noreply.needleplanner.example">needle_planner maintainers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>needle_planner_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>visualization_msgs</depend>
  <depend>nav_msgs</depend>
  <depend>std_msgs</depend>
  <depend>std_srvs</depend>
  <depend>rcl_interfaces</depend>
  <depend>builtin_interfaces</depend>
  <depend>action_msgs</depend>

  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- rosdep keys checked against ros/rosdistro rosdep/python.yaml (2026-12): each resolves
       on Ubuntu 24.04 (Jazzy) and later, to the apt package of the same name except
       python3-triangle-pip (a pip key: Shewchuk's Triangle bindings are on PyPI only) and
       python3-pil (apt python3-pil: Pillow); llvmlite comes with python3-numba.
       No rosdep key exists for dask and distributed (pip only: pip install -c constraints.txt
       dask distributed).
       Apt's numba may lag the numpy it is built for; the tested versions are the PyPI pins
       of constraints.txt (`make setup` installs them in .venv; see docs/ros_interfaces.md). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-shapely</exec_depend>
  <exec_depend>python3-triangle-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
