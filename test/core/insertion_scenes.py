"""Small scenes for the needle-insertion tests (plain dictionaries → Scene)."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from needle_planner.core.fem import TissueModel
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.integrators import make_integrator
from needle_planner.core.mesh import TissueMesh
from needle_planner.core.scene import scene_from_dict

HALF_WIDTH = 0.03  # [m]
HEIGHT = 0.06  # [m]

BASE = {
    "name": "square_test",
    "tissue": {
        # edge 0: bottom (free, the needle enters here), 1: right, 2: top, 3: left
        "boundary": [[-HALF_WIDTH, 0.0], [HALF_WIDTH, 0.0], [HALF_WIDTH, HEIGHT],
                     [-HALF_WIDTH, HEIGHT]],
        "material": {"youngs_modulus": 50.0e3, "poisson_ratio": 0.45, "density": 1000.0},
        "fixed_edges": [1, 2, 3],
        "plane": "strain",
        "thickness": 0.01,
    },
    "mesh": {"kind": "triangle", "max_element_area": 4.0e-6, "min_angle": 28.0},
    "needle": {
        "insertion_speed": 0.05,
        "time_step": 0.01,
        "cut_step": 5.0e-4,
        "curvature": 10.0,
        "cut_force": 0.2,
        "slip_force": 0.05,
        "kinetic_friction": 1.0,
        "contact_radius": 6.0e-4,
        "shaft_node_spacing": 2.0e-3,
    },
    "simulation": {"integrator": "quasi_static"},
    "insertion": {"z0": -0.005, "y_min": -0.01, "y_max": 0.01, "theta_min": -0.5,
                  "theta_max": 0.5, "d_max": 0.05},
}


def scene_dict(**changes) -> dict:
    """A deep copy of the base square scene with dotted-key changes, e.g. ``needle__cut_force``."""
    d = copy.deepcopy(BASE)
    for key, value in changes.items():
        parts = key.split("__")
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return d


def make_scene(**changes):
    """Scene object of :func:`scene_dict`."""
    return scene_from_dict(scene_dict(**changes), source="test")


def rigid_changes() -> dict:
    """Stiff tissue, zero cut force, zero friction: the constant-curvature limit."""
    return {
        "tissue__material": {"youngs_modulus": 1.0e9, "poisson_ratio": 0.3, "density": 1000.0},
        "needle__cut_force": 0.0,
        "needle__slip_force": 0.0,
        "needle__kinetic_friction": 0.0,
    }


def simulator(scene, mesh=None, integrator=None) -> NeedleSimulator:
    """Simulator of a scene (optionally on a given mesh)."""
    return NeedleSimulator.from_scene(scene, mesh=mesh, integrator=integrator)


def mirror_mesh(scene, spacing: float) -> TissueMesh:
    """A mesh of the square scene that is exactly mirror-symmetric about y = 0.

    Union-jack pattern: each square cell is split by both diagonals through a centre node, so
    the mirror image of every element is an element.
    """
    ny = int(round(2 * HALF_WIDTH / spacing))
    nz = int(round(HEIGHT / spacing))
    ys = np.linspace(-HALF_WIDTH, HALF_WIDTH, ny + 1)
    zs = np.linspace(0.0, HEIGHT, nz + 1)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    corners = np.stack([Y.ravel(), Z.ravel()], axis=1)
    cy = 0.5 * (ys[:-1] + ys[1:])
    cz = 0.5 * (zs[:-1] + zs[1:])
    CY, CZ = np.meshgrid(cy, cz, indexing="ij")
    centres = np.stack([CY.ravel(), CZ.ravel()], axis=1)
    nodes = np.vstack([corners, centres])

    def cid(i, j):
        return i * (nz + 1) + j

    elements = []
    for i in range(ny):
        for j in range(nz):
            c = len(corners) + i * nz + j
            a, b, cc, d = cid(i, j), cid(i + 1, j), cid(i + 1, j + 1), cid(i, j + 1)
            elements += [[a, b, c], [b, cc, c], [cc, d, c], [d, a, c]]
    elements = np.array(elements, dtype=np.int64)
    # orient counter-clockwise
    p = nodes[elements]
    area = 0.5 * ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                  - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    elements[area < 0] = elements[area < 0][:, [0, 2, 1]]
    m = len(elements)
    mat = scene.tissue.material
    tol = 1e-12
    on_bottom = np.abs(nodes[:, 1]) < tol
    fixed = ~on_bottom & (
        (np.abs(nodes[:, 0] - HALF_WIDTH) < tol)
        | (np.abs(nodes[:, 0] + HALF_WIDTH) < tol)
        | (np.abs(nodes[:, 1] - HEIGHT) < tol)
    )
    # corners of the bottom edge belong to the fixed side edges too
    fixed |= on_bottom & (np.abs(np.abs(nodes[:, 0]) - HALF_WIDTH) < tol)
    bottom = [cid(i, 0) for i in range(ny + 1)]
    right = [cid(ny, j) for j in range(nz + 1)]
    top = [cid(i, nz) for i in range(ny, -1, -1)]
    left = [cid(0, j) for j in range(nz, -1, -1)]
    ring = bottom[:-1] + right[:-1] + top[:-1] + left[:-1]
    edges = np.array([[ring[k], ring[(k + 1) % len(ring)]] for k in range(len(ring))])
    edge_fixed = np.array([not (on_bottom[a] and on_bottom[b]) for a, b in edges])
    return TissueMesh(
        nodes=nodes,
        elements=elements,
        element_region=np.zeros(m, dtype=np.int64),
        region_names=("tissue",),
        youngs_modulus=np.full(m, mat.youngs_modulus),
        poisson_ratio=np.full(m, mat.poisson_ratio),
        density=np.full(m, mat.density),
        rigid_elements=np.zeros(m, dtype=bool),
        fixed_nodes=fixed,
        boundary_edges=edges,
        boundary_edge_fixed=edge_fixed,
    )


def model_simulator(scene, mesh: TissueMesh, integrator: str = "quasi_static"):
    """Simulator on an explicitly given mesh."""
    model = TissueModel.from_mesh(mesh, scene.tissue.plane, scene.tissue.thickness)
    integ = make_integrator(model, integrator, scene.needle.time_step)
    return NeedleSimulator(model, scene.needle, integ, scene.insertion.z0, scene.tissue.boundary)


def assert_same_result(a, b) -> None:
    """Every field of two insertion results equal, bit for bit (but their wall times)."""
    for f in dataclasses.fields(a):
        if f.name == "wall_time_s":
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name
