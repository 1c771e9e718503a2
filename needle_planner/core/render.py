"""Pictures of scenes and meshes (matplotlib, imported only inside the functions).

Orientation: y [m] is horizontal, z [m] vertical and increasing **upward**, so the needle is
inserted upward along +z as in the paper's figures; equal aspect ratio. Figures are made with
the Agg canvas directly (no pyplot state), so this works headless and in threads.

Other modules draw needles on top of :func:`draw_scene` with ordinary ``ax.plot`` calls.
"""

from __future__ import annotations

import logging
import os
import pathlib
from typing import Any

import numpy as np

from needle_planner.core.mesh import DisplayMesh, TissueMesh, display_mesh
from needle_planner.core.scene import Scene

logger = logging.getLogger(__name__)

#: face colours of tissue types: base tissue, then regions in order (cycled); rigid is grey
TISSUE_COLOURS = ("#f3e1c7", "#f4a6a6", "#a6c8f4", "#b8e3a8", "#e9c8f0", "#f7d58b", "#9fe0dc")
RIGID_COLOUR = "#b0b0b0"
OBSTACLE_COLOUR = "#d62728"
TARGET_COLOUR = "#1f3fbf"
FIXED_COLOUR = "#222222"
INSERTION_COLOUR = "#2ca02c"


def new_figure(width: float = 7.0, height: float = 6.0, dpi: int = 120) -> tuple[Any, Any]:
    """A matplotlib ``(figure, axes)`` pair on an Agg canvas (size in inches)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    return fig, ax


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int | None = None) -> pathlib.Path:
    """Write the figure (format from the file suffix, e.g. ``.png``); returns the path.

    The directory must exist (no directory is created on a user's behalf):
    ``FileNotFoundError`` naming it otherwise.
    """
    p = pathlib.Path(path)
    if not p.parent.is_dir():
        raise FileNotFoundError(f"{p}: directory {p.parent} does not exist")
    fig.savefig(p, dpi=dpi, bbox_inches="tight")
    logger.info("wrote %s", p)
    return p


def region_colours(mesh: TissueMesh) -> list[str]:
    """Face colour of each tissue type of ``mesh.region_names`` (rigid ones grey)."""
    out = []
    for i in range(len(mesh.region_names)):
        rigid = bool(np.any(mesh.rigid_elements[mesh.element_region == i]))
        out.append(RIGID_COLOUR if rigid else TISSUE_COLOURS[i % len(TISSUE_COLOURS)])
    return out


def region_legend_handles(mesh: TissueMesh) -> list[Any]:
    """Legend patches ``"<name> (<count> el.)"`` of the tissue types present in the mesh."""
    from matplotlib.patches import Patch

    counts = np.bincount(mesh.element_region, minlength=len(mesh.region_names))
    return [Patch(facecolor=col, edgecolor="#555555", label=f"{n} ({c} el.)")
            for n, col, c in zip(mesh.region_names, region_colours(mesh), counts) if c]


def _style_axes(ax: Any) -> None:
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]  (needle inserted upward, +z)")
    ax.set_aspect("equal", adjustable="datalim")


def draw_mesh(
    ax: Any,
    mesh: TissueMesh | DisplayMesh,
    *,
    displacement: np.ndarray | None = None,
    color_by: str = "region",
    edges: bool = True,
    displacement_scale: float = 1.0,
    colorbar: bool = True,
) -> Any:
    """Draw the mesh (material frame, or deformed by ``displacement``).

    Parameters
    ----------
    ax : matplotlib Axes
    mesh : TissueMesh or DisplayMesh
        A 3-node mesh, or the :class:`~.mesh.DisplayMesh` of a simulator
        (``NeedleSimulator.display_mesh``: 6-node elements drawn through their mid-edge
        nodes, so their edges bend with the field).
    displacement : ndarray, optional
        Displacement [m] of the drawn nodes, ``(2 N,)`` DOF vector or ``(N, 2)`` (the FE nodes
        of a DisplayMesh, corners first); nodes are drawn at ``X + displacement_scale * u``.
    color_by : str
        ``"region"`` (tissue type, with legend entries) or ``"displacement"`` (element mean
        of ``|u|`` [m], with a colour bar).
    edges : bool
        Draw element edges.

    Returns
    -------
    matplotlib.collections.PolyCollection
    """
    from matplotlib.collections import PolyCollection

    view = mesh if isinstance(mesh, DisplayMesh) else display_mesh(mesh)
    x = view.nodes
    u = None
    if displacement is not None:
        u = np.asarray(displacement, dtype=np.float64).reshape(-1, 2)
        x = view.nodes + displacement_scale * u
    polys = x[view.outlines]
    edge_kw = {"edgecolors": "#555555", "linewidths": 0.3} if edges else {"edgecolors": "face",
                                                                          "linewidths": 0.0}
    if color_by == "region":
        colours = region_colours(view.mesh)
        faces = [colours[r] for r in view.mesh.element_region]
        coll = PolyCollection(polys, facecolors=faces, **edge_kw)
        ax.add_collection(coll)
    elif color_by == "displacement":
        if u is None:
            u = np.zeros_like(view.nodes)
        mag = np.hypot(u[:, 0], u[:, 1])[view.outlines].mean(axis=1)
        coll = PolyCollection(polys, array=mag, cmap="viridis", **edge_kw)
        ax.add_collection(coll)
        if colorbar:
            ax.figure.colorbar(coll, ax=ax, label="|u| [m]")
    else:
        raise ValueError(f"color_by must be 'region' or 'displacement', got {color_by!r}")
    ax.autoscale_view()
    _style_axes(ax)
    return coll


def draw_scene(
    ax: Any,
    scene: Scene,
    *,
    mesh: TissueMesh | DisplayMesh | None = None,
    displacement: np.ndarray | None = None,
    color_by: str = "region",
    legend: bool = True,
) -> Any:
    """Draw a scene: tissue, regions, fixed edges, obstacles, target and insertion limits.

    The boundary is black, fixed boundary edges thick and dark with hatch ticks, region
    outlines coloured, obstacles red, the target a blue cross, the insertion segment
    ``[y_min, y_max]`` at ``z0`` green with dashed rays at ``theta_min`` and ``theta_max``
    out to ``d_max`` from both ends. With ``mesh`` the mesh is drawn underneath
    (:func:`draw_mesh`). Axes: y [m] horizontal, z [m] upward, equal aspect.

    Returns
    -------
    matplotlib Axes
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    handles: list[Any] = []
    if mesh is not None:
        draw_mesh(ax, mesh, displacement=displacement, color_by=color_by)
        if color_by == "region":
            handles.extend(region_legend_handles(
                mesh.mesh if isinstance(mesh, DisplayMesh) else mesh))
    t = scene.tissue
    b = t.boundary
    closed = np.vstack([b, b[:1]])
    if mesh is None:
        ax.add_patch(Polygon(b, closed=True, facecolor=TISSUE_COLOURS[0], edgecolor="none"))
    ax.plot(closed[:, 0], closed[:, 1], color="black", lw=1.2)
    k = b.shape[0]
    scale = float(np.hypot(*(b.max(0) - b.min(0))))
    for e in t.fixed_edges:
        p, q = b[e], b[(e + 1) % k]
        ax.plot([p[0], q[0]], [p[1], q[1]], color=FIXED_COLOUR, lw=4.0, solid_capstyle="butt")
        # hatch ticks on the outside of the edge (outward normal of a CCW edge)
        d = q - p
        length = float(np.hypot(*d))
        n = np.array([d[1], -d[0]]) / length
        for s in np.linspace(0.05, 0.95, max(2, int(length / (0.03 * scale)))):
            a = p + s * d
            c = a + 0.012 * scale * (n - 0.5 * d / length)
            ax.plot([a[0], c[0]], [a[1], c[1]], color=FIXED_COLOUR, lw=0.8)
    if t.fixed_edges:
        handles.append(Line2D([], [], color=FIXED_COLOUR, lw=4.0, label="fixed edges"))
    for i, r in enumerate(t.regions):
        colour = "#555555" if r.material.rigid else TISSUE_COLOURS[(i + 1) % len(TISSUE_COLOURS)]
        rc = np.vstack([r.polygon, r.polygon[:1]])
        ax.plot(rc[:, 0], rc[:, 1], color=colour if mesh is None else "#333333", lw=1.0)
        if mesh is None:
            ax.add_patch(Polygon(r.polygon, closed=True,
                                 facecolor=RIGID_COLOUR if r.material.rigid else colour,
                                 edgecolor="none", alpha=0.8))
            handles.append(Patch(facecolor=RIGID_COLOUR if r.material.rigid else colour,
                                 label=r.name + (" (rigid)" if r.material.rigid else "")))
    for o in scene.obstacles:
        ax.add_patch(Polygon(o, closed=True, facecolor=OBSTACLE_COLOUR, alpha=0.35,
                             edgecolor=OBSTACLE_COLOUR, lw=1.5))
    if scene.obstacles:
        handles.append(Patch(facecolor=OBSTACLE_COLOUR, alpha=0.35, edgecolor=OBSTACLE_COLOUR,
                             label="obstacles"))
    ins = scene.insertion
    ax.plot([ins.y_min, ins.y_max], [ins.z0, ins.z0], color=INSERTION_COLOUR, lw=4.0,
            solid_capstyle="butt")
    for y0 in (ins.y_min, ins.y_max):
        for th in (ins.theta_min, ins.theta_max):
            end = np.array([y0, ins.z0]) + ins.d_max * np.array([np.sin(th), np.cos(th)])
            ax.plot([y0, end[0]], [ins.z0, end[1]], color=INSERTION_COLOUR, lw=0.8, ls="--")
    handles.append(Line2D([], [], color=INSERTION_COLOUR, lw=4.0,
                          label="insertion segment, theta limits"))
    if scene.target is not None:
        ax.plot([scene.target[0]], [scene.target[1]], marker="x", ms=10, mew=2.5,
                color=TARGET_COLOUR, ls="none")
        handles.append(Line2D([], [], marker="x", ms=8, mew=2.0, color=TARGET_COLOUR,
                              ls="none", label="target"))
    _style_axes(ax)
    ax.set_title(scene.name)
    ax.autoscale_view()
    if legend and handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  fontsize="small", frameon=False)
    return ax


#: colour of the bevel-flip markers
FLIP_COLOUR = "#9467bd"


def flip_points(path: np.ndarray, s: np.ndarray, flip_depths: Any) -> np.ndarray:
    """Points ``(k, 2)`` [m] of a path at each flip depth the insertion reached.

    ``path`` ``(m, 2)`` [m] and ``s`` ``(m,)`` [m] are a simulated material path and the
    insertion depth of each of its points (``InsertionResult.path`` / ``.s`` or a
    ``SimulatedPath``); a flip depth beyond ``s[-1]`` (an insertion that stopped before it) has
    no point.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    sv = np.asarray(s, dtype=np.float64).reshape(-1)
    flips = np.asarray(flip_depths, dtype=np.float64).reshape(-1)
    if p.shape[0] == 0 or sv.shape[0] != p.shape[0]:
        return np.zeros((0, 2))
    flips = flips[(flips >= sv[0]) & (flips <= sv[-1])]
    return np.column_stack([np.interp(flips, sv, p[:, 0]), np.interp(flips, sv, p[:, 1])])


def draw_flips(ax: Any, path: np.ndarray, s: np.ndarray, flip_depths: Any,
               *, label: str = "bevel flip") -> list[Any]:
    """Mark each bevel flip on a drawn path (a diamond at the path's point at each flip depth).

    See :func:`flip_points` for ``path``, ``s`` and ``flip_depths`` [m]. Each marker is
    numbered in insertion order. Returns the legend handles (empty when no flip is on the path).
    """
    pts = flip_points(path, s, flip_depths)
    if pts.shape[0] == 0:
        return []
    handles = ax.plot(pts[:, 0], pts[:, 1], "D", color=FLIP_COLOUR, ms=6, mec="white",
                      mew=0.8, ls="none", label=label, zorder=5)
    for i, (y, z) in enumerate(pts, start=1):
        ax.annotate(str(i), (y, z), xytext=(4, 4), textcoords="offset points",
                    fontsize="x-small", color=FLIP_COLOUR)
    return list(handles)
