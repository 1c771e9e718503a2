# A small, fast scene for the node tests: 40 mm x 50 mm soft tissue fixed on three sides, one
# obstacle, a target reachable with steering. Coarse mesh so that a plan takes seconds.
name: small_square
description: node-test scene (coarse square, one obstacle)
tissue:
  # edge 0: bottom (free, the needle enters here), 1: right, 2: top, 3: left
  boundary: [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.05], [-0.02, 0.05]]
  material: {youngs_modulus: 60.0e3, poisson_ratio: 0.45, density: 1000.0}
  fixed_edges: [1, 2, 3]
  plane: strain
  thickness: 0.01
mesh: {kind: triangle, max_element_area: 8.0e-6, min_angle: 28.0}
needle:
  insertion_speed: 0.05
  time_step: 0.01
  cut_step: 1.0e-3
  curvature: 10.0
  cut_force: 0.2
  slip_force: 0.05
  kinetic_friction: 1.0
  contact_radius: 1.0e-3
  shaft_node_spacing: 3.0e-3
simulation: {integrator: quasi_static}
insertion: {z0: -0.002, y_min: -0.012, y_max: 0.012, theta_min: -0.5, theta_max: 0.5,
            d_max: 0.045}
target: [0.004, 0.035]
obstacles:
  - [[-0.001, 0.015], [0.003, 0.015], [0.003, 0.02], [-0.001, 0.02]]
tolerances: {target: 2.5e-3, clearance: 5.0e-4}
