"""What the simulation node publishes for RViz: the scene once, then one array per frame.

- ``~/scene_markers`` (transient local): boundary, obstacles, target and its tolerance ring,
  republished only when they change (a plan with its own target and obstacles);
- ``~/markers`` (transient local, last array kept): the needle (LINE_STRIP), the tip and the
  bevel side (an ARROW from the tip toward the side the bevel turns the needle, blue = left,
  red = right; it switches at each flip of the plan) every frame, the deformed mesh
  (TRIANGLE_LIST ns ``tissue``, its edges LINE_LIST ns ``tissue_edges``) at most
  ``mesh_rate`` times a second and with the last frame (the mesh is nearly all the bytes:
  276 KB of a 277 KB frame on the default scene); a ``DELETEALL``
  starts the array after a reset;
- ``~/needle_path`` (``nav_msgs/Path``): the needle of the last frame.

The large per-frame arrays are serialized with numpy (:mod:`.marker_wire`) when the wire
layout check passes on this installation, else sent as message objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from nav_msgs.msg import Path as PathMsg
from visualization_msgs.msg import MarkerArray

from needle_planner.nodes import conversions as conv
from needle_planner.nodes import markers as mk
from needle_planner.nodes.marker_wire import marker_array_bytes, wire_format_ok
from needle_planner.nodes.scene_node import LATCHED_QOS

#: the markers topic keeps the last array for late RViz subscribers too
MARKER_QOS = LATCHED_QOS


class MarkerStream:
    """Publishers and marker building of one node.

    Parameters
    ----------
    node : rclpy.node.Node
        The publishing node (its parameters ``color_by`` and ``show_edges`` are read per
        frame).
    """

    def __init__(self, node: Any) -> None:
        self._node = node
        self._scene_shown: tuple | None = None
        self.fast_wire = wire_format_ok()
        if not self.fast_wire:
            node.get_logger().warning("Marker wire layout differs on this ROS install; "
                                      "publishing message objects (slower for large meshes)")
        self._markers = node.create_publisher(MarkerArray, "~/markers", MARKER_QOS)
        self._scene = node.create_publisher(MarkerArray, "~/scene_markers", LATCHED_QOS)
        self._path = node.create_publisher(PathMsg, "~/needle_path", 10)

    def _stamp(self) -> Any:
        return self._node.get_clock().now().to_msg()

    def scene(self, boundary: np.ndarray, obstacles: Sequence[np.ndarray],
              target: np.ndarray | None, tolerance: float) -> None:
        """Publish the static scene markers unless these exact ones are already shown."""
        key = (tuple(np.asarray(boundary).ravel()),
               tuple(tuple(np.asarray(o).ravel()) for o in obstacles),
               None if target is None else tuple(np.asarray(target).ravel()), tolerance)
        if key == self._scene_shown:
            return
        markers = [mk.delete_all_marker()] + mk.scene_markers(boundary, obstacles, target,
                                                              tolerance)
        self._scene.publish(mk.marker_array(markers, self._stamp()))
        self._scene_shown = key

    def _tissue(self, mesh: Any, displacement: np.ndarray | None) -> list[mk.MarkerData]:
        return mk.tissue_markers(
            mesh, displacement,
            color_by=str(self._node.get_parameter("color_by").value),
            edges=bool(self._node.get_parameter("show_edges").value),
        )

    def _publish(self, markers: list[mk.MarkerData], stamp: Any) -> None:
        if self.fast_wire:
            self._markers.publish(marker_array_bytes(markers, stamp))
        else:
            self._markers.publish(mk.marker_array(markers, stamp))

    def rest(self, mesh: Any) -> None:
        """The undeformed tissue, after a DELETEALL."""
        self._publish([mk.delete_all_marker()] + self._tissue(mesh, None), self._stamp())

    def frame(self, mesh: Any, displacement: np.ndarray | None, needle: np.ndarray,
              tip: np.ndarray, bevel: str | None = None) -> None:
        """One playback frame: the needle, and the deformed mesh unless ``mesh`` is None.

        ``bevel`` (the side at the tip's depth) adds the bevel-side arrow. ``displacement``
        None shows the mesh at rest. A frame without the mesh leaves the last mesh shown in
        RViz (markers are replaced by namespace and id).
        """
        stamp = self._stamp()
        tissue = [] if mesh is None else self._tissue(mesh, displacement)
        self._publish(tissue + mk.needle_markers(needle, tip, bevel), stamp)
        self._path.publish(conv.path_to_msg(needle, stamp))
