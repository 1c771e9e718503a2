"""Serialize a ``visualization_msgs/MarkerArray`` straight from numpy arrays (CDR, little endian).

A deformed-mesh frame of the default scene holds ~13,000 points and colours. Building one
Python message object per point and letting rclpy convert them costs ~0.2 s per frame, far
from the 30 Hz a playback needs; writing the same bytes with numpy takes a few milliseconds.
``Publisher.publish`` accepts serialized bytes, and subscribers receive an ordinary
``MarkerArray``.

The layout written here is the ``visualization_msgs/Marker`` definition of ROS 2 Humble and
later (header, ns, id, type, action, pose, scale, color, lifetime, frame_locked, points,
colors, texture_resource, texture, uv_coordinates, text, mesh_resource, mesh_file,
mesh_use_embedded_materials) in XCDR1 (the encoding of rmw_fastrtps). :func:`wire_format_ok`
checks it against rclpy's own serializer for the running installation; the simulation node
falls back to message objects when the check fails.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from needle_planner.nodes.markers import FRAME_ID, MarkerData, marker_array

#: XCDR1 little-endian encapsulation header
_CDR_LE = b"\x00\x01\x00\x00"


class _Writer:
    """Append-only CDR buffer; alignment is relative to the end of the encapsulation header."""

    def __init__(self) -> None:
        self.parts: list[bytes] = [_CDR_LE]
        self.size = 0  # bytes after the header

    def _put(self, data: bytes) -> None:
        self.parts.append(data)
        self.size += len(data)

    def align(self, n: int) -> None:
        pad = -self.size % n
        if pad:
            self._put(b"\x00" * pad)

    def u32(self, value: int) -> None:
        self.align(4)
        self._put(struct.pack("<I", value))

    def i32(self, value: int) -> None:
        self.align(4)
        self._put(struct.pack("<i", value))

    def f64(self, *values: float) -> None:
        self.align(8)
        self._put(struct.pack(f"<{len(values)}d", *values))

    def f32(self, *values: float) -> None:
        self.align(4)
        self._put(struct.pack(f"<{len(values)}f", *values))

    def boolean(self, value: bool) -> None:
        self._put(b"\x01" if value else b"\x00")

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self._put(data)

    def array(self, values: np.ndarray, dtype: str, align: int) -> None:
        """A sequence of fixed-size structs given as a 2-D array (one row per element)."""
        self.u32(len(values))
        if len(values):
            self.align(align)
            self._put(np.ascontiguousarray(values, dtype=dtype).tobytes())

    def header(self, stamp: Time | None, frame_id: str) -> None:
        self.i32(int(stamp.sec) if stamp is not None else 0)
        self.u32(int(stamp.nanosec) if stamp is not None else 0)
        self.string(frame_id)

    def getvalue(self) -> bytes:
        return b"".join(self.parts)


def _marker(w: _Writer, m: MarkerData, stamp: Time | None) -> None:
    w.header(stamp, FRAME_ID)
    w.string(m.ns)
    w.i32(int(m.id))
    w.i32(int(m.type))
    w.i32(int(m.action))
    deleting = m.action == Marker.DELETEALL  # everything else at its default
    # pose: position (x = 0, y, z), orientation identity (w = 1, also the message default)
    w.f64(0.0, *(m.position if not deleting else (0.0, 0.0)), 0.0, 0.0, 0.0, 1.0)
    w.f64(*((0.0, 0.0, 0.0) if deleting else m.scale))
    w.f32(*((0.0, 0.0, 0.0, 0.0) if deleting else m.color))
    w.i32(0)  # lifetime.sec (0 = forever)
    w.u32(0)  # lifetime.nanosec
    w.boolean(not deleting)  # frame_locked
    pts = np.asarray(m.points, dtype=float).reshape(-1, 2)
    if deleting:
        pts = pts[:0]
    xyz = np.zeros((len(pts), 3))
    xyz[:, 1:] = pts
    w.array(xyz, "<f8", 8)
    colors = np.zeros((0, 4)) if m.colors is None or deleting else np.asarray(m.colors)
    w.array(colors, "<f4", 4)
    w.string("")  # texture_resource
    w.header(None, "")  # texture (sensor_msgs/CompressedImage): header
    w.string("")  # texture.format
    w.u32(0)  # texture.data
    w.u32(0)  # uv_coordinates
    w.string("")  # text
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.u32(0)  # mesh_file.data
    w.boolean(False)  # mesh_use_embedded_materials


def marker_array_bytes(markers: Sequence[MarkerData], stamp: Time | None = None) -> bytes:
    """Serialized ``MarkerArray`` of the given markers (same content as ``marker_array``)."""
    w = _Writer()
    w.u32(len(markers))
    for m in markers:
        _marker(w, m, stamp)
    return w.getvalue()


def wire_format_ok(samples: Iterable[MarkerData] | None = None) -> bool:
    """True when :func:`marker_array_bytes` decodes to the message objects on this install."""
    if samples is None:
        samples = [
            MarkerData("a", 1, Marker.TRIANGLE_LIST, np.arange(6.0).reshape(3, 2) * 1e-3,
                       colors=np.linspace(0, 1, 12).reshape(3, 4), position=(0.5, -0.25)),
            MarkerData("odd_ns", 2, Marker.LINE_STRIP, np.ones((2, 2)), color=(1, 0, 0, 1),
                       scale=(0.1, 0.2, 0.3)),
            MarkerData("", 0, Marker.ARROW, np.zeros((0, 2)), action=Marker.DELETEALL),
            MarkerData("tip", 0, Marker.SPHERE, np.zeros((0, 2)), position=(1e-3, 2e-3)),
        ]
    samples = list(samples)
    stamp = Time(sec=12, nanosec=345)
    try:
        # rclpy leaves padding bytes uninitialised: compare decoded content (both through the
        # wire, so float32 colours are rounded alike) and the lengths
        reference = serialize_message(marker_array(samples, stamp))
        ours = marker_array_bytes(samples, stamp)
        return len(ours) == len(reference) and deserialize_message(
            ours, MarkerArray
        ) == deserialize_message(reference, MarkerArray)
    except Exception:  # noqa: BLE001 - any failure means "use the message objects"
        return False
