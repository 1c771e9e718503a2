# The S-curve of test/core/test_flip_planning.py as a scene (used by test_cli_fields and
# test_ros_fields): a block ahead of nearly straight starts and a 5 mm channel to the
# target; no single arc is feasible, two bevel flips are. The curvature gives a
# deflection angle per cut of exactly 0.01 rad (2 asin(kappa c / 2) = 0.01).
name: s_curve
description: ''
tissue:
  boundary:
  - - -0.05
    - 0.0
  - - 0.05
    - 0.0
  - - 0.05
    - 0.1
  - - -0.05
    - 0.1
  material:
    youngs_modulus: 50000.0
    poisson_ratio: 0.45
    density: 1000.0
  regions: []
  fixed_edges:
  - 1
  - 2
  - 3
  plane: strain
  thickness: 0.01
mesh:
  kind: triangle
  max_element_area: 4.0e-05
  min_angle: 28.0
  max_nodes: 200000
  diagonal: alternate
needle:
  insertion_speed: 0.05
  time_step: 0.01
  cut_step: 0.0005
  deflection_angle: 0.01
  cut_force: 0.3
  slip_force: 0.05
  kinetic_friction: 1.0
  contact_radius: 0.0006
  shaft_node_spacing: 0.002
  stick_velocity_tolerance: 0.05
simulation:
  integrator: quasi_static
  rayleigh_alpha: 10.0
  rayleigh_beta: 0.0
  explicit_safety: 0.9
  max_substeps: 20000
insertion:
  z0: -0.005
  y_min: -0.002
  y_max: 0.002
  theta_min: -0.05235987755982989
  theta_max: 0.05235987755982989
  d_max: 0.12
obstacles:
- - - -0.005
    - 0.025
  - - 0.005
    - 0.025
  - - 0.005
    - 0.035
  - - -0.005
    - 0.035
- - - -0.008
    - 0.055
  - - -0.0025
    - 0.055
  - - -0.0025
    - 0.08
  - - -0.008
    - 0.08
- - - 0.0025
    - 0.055
  - - 0.008
    - 0.055
  - - 0.008
    - 0.08
  - - 0.0025
    - 0.08
tolerances:
  target: 0.001
  clearance: 0.001
target:
- 0.0
- 0.075
