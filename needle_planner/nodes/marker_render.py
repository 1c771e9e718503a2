"""Draw received ``visualization_msgs/MarkerArray`` messages with matplotlib (for the demo).

Only the marker types the suite publishes are drawn (TRIANGLE_LIST, LINE_LIST, LINE_STRIP,
SPHERE), in the y-z plane of frame ``tissue``: y to the right, z (the insertion axis) up, as
RViz shows the slice from +x. matplotlib is imported only when a picture is drawn.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from visualization_msgs.msg import Marker


def _yz(marker: Marker) -> np.ndarray:
    return np.array([[p.y, p.z] for p in marker.points], dtype=float).reshape(-1, 2)


def _rgba(marker: Marker) -> np.ndarray:
    if marker.colors:
        return np.array([[c.r, c.g, c.b, c.a] for c in marker.colors], dtype=float)
    c = marker.color
    return np.tile([c.r, c.g, c.b, c.a], (max(len(marker.points), 1), 1))


def latest_markers(arrays: Iterable[Any]) -> dict[tuple[str, int], Marker]:
    """Apply marker arrays in order (ADD/MODIFY replaces, DELETE/DELETEALL removes)."""
    shown: dict[tuple[str, int], Marker] = {}
    for array in arrays:
        for m in array.markers:
            if m.action == Marker.DELETEALL:
                shown.clear()
            elif m.action == Marker.DELETE:
                shown.pop((m.ns, m.id), None)
            else:
                shown[(m.ns, m.id)] = m
    return shown


def render_markers(
    markers: Iterable[Marker], path: str | Path, title: str = "", dpi: int = 150
) -> Path:
    """Draw markers into a PNG file and return its path.

    Parameters
    ----------
    markers : iterable of Marker
        Markers to draw (frame ``tissue``, y-z plane, metres); drawn in millimetres.
    path : str or Path
        Output PNG file (parent directories are created).
    title : str
        Figure title.
    dpi : int
        Resolution.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Circle

    order = {Marker.TRIANGLE_LIST: 0, Marker.LINE_LIST: 1, Marker.LINE_STRIP: 2, Marker.SPHERE: 3}
    fig, ax = plt.subplots(figsize=(7.0, 7.0))
    for m in sorted(markers, key=lambda m: order.get(m.type, 9)):
        pts = _yz(m) * 1e3
        rgba = _rgba(m)
        if m.type == Marker.TRIANGLE_LIST and len(pts) >= 3:
            tris = pts[: len(pts) // 3 * 3].reshape(-1, 3, 2)
            face = rgba[: len(tris) * 3 : 3] if len(rgba) >= 3 * len(tris) else rgba[:1]
            ax.add_collection(PolyCollection(tris, facecolors=face, edgecolors="none"))
        elif m.type == Marker.LINE_LIST and len(pts) >= 2:
            segs = pts[: len(pts) // 2 * 2].reshape(-1, 2, 2)
            ax.add_collection(LineCollection(segs, colors=[rgba[0]], linewidths=0.3))
        elif m.type == Marker.LINE_STRIP and len(pts) >= 2:
            width = max(0.5, m.scale.x * 1e3 * 1.5)
            ax.plot(pts[:, 0], pts[:, 1], color=rgba[0], linewidth=width, label=m.ns)
        elif m.type == Marker.SPHERE:
            c = m.color
            centre = (m.pose.position.y * 1e3, m.pose.position.z * 1e3)
            ax.add_patch(
                Circle(centre, m.scale.x * 1e3 / 2, color=(c.r, c.g, c.b, c.a), zorder=5,
                       label=m.ns)
            )
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("y [mm]")
    ax.set_ylabel("z [mm] (insertion axis)")
    if title:
        ax.set_title(title)
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=False))
    if unique:
        ax.legend(unique.values(), unique.keys(), loc="lower right", fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out
