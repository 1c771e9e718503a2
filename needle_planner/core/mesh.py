"""Finite element meshes of a tissue slice (material frame).

A :class:`TissueMesh` is a dataclass of arrays; builders turn a :class:`~.scene.Scene` into one
(constrained Delaunay with Triangle, or the paper's regular right-triangle mesh).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class TissueMesh:
    """Triangle mesh of a 2D tissue slice in the material frame, with per-element materials.

    Node ``i`` has degrees of freedom ``2 i`` (y) and ``2 i + 1`` (z).
    """

    nodes: np.ndarray  # (n, 2) float64, material-frame node coordinates [y, z] [m]
    elements: np.ndarray  # (m, 3) int64, node indices of each triangle, counter-clockwise
    element_region: np.ndarray  # (m,) int64, index into region_names (0 = base tissue)
    region_names: tuple[str, ...]  # names of tissue types; region_names[0] is the base tissue
    youngs_modulus: np.ndarray  # (m,) float64, Young's modulus of each element [Pa]
    poisson_ratio: np.ndarray  # (m,) float64, Poisson ratio of each element [-]
    density: np.ndarray  # (m,) float64, mass density of each element [kg/m^3]
    rigid_elements: np.ndarray  # (m,) bool, element lies in a rigid region (bone): not cut
    fixed_nodes: np.ndarray  # (n,) bool, node held fixed (fixed edge or rigid element node)
    boundary_edges: np.ndarray  # (b, 2) int64, node pairs of the outer boundary, CCW order
    boundary_edge_fixed: np.ndarray  # (b,) bool, the boundary edge is held fixed

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        """Number of triangles."""
        return int(self.elements.shape[0])

    @property
    def n_dofs(self) -> int:
        """Number of displacement degrees of freedom (2 per node)."""
        return 2 * self.n_nodes
