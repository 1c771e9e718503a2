"""ROS 2 adapters of needle_planner (rclpy): thin layers message → core call → message.

- :mod:`needle_planner.nodes.conversions` — the one module converting between ROS messages and
  core objects;
- :mod:`needle_planner.nodes.planner_node` — ``~/plan_insertion`` service and
  ``~/plan_insertion_with_feedback`` action;
- :mod:`needle_planner.nodes.simulation_node` — insertion playback as RViz markers;
- :mod:`needle_planner.nodes.dds_isolation` — keeps tests and demos on their own DDS domain
  (no ROS import).
"""
