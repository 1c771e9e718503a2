"""needle_planner: simulating and planning steerable bevel-tip needle insertion in 2D tissue.

The plain-Python core lives in :mod:`needle_planner.core` (no ROS imports); the ROS 2 adapters
live in :mod:`needle_planner.nodes`.
"""

__version__ = "0.1.0"
