# A square of tissue fixed on three sides with the needle entering the free (bottom) side,
# after Fig. 5 of Alterovitz et al. (ICRA 2005), which used a 1250-element mesh: here the
# paper's regular right-triangle mesh, 25 x 25 squares of 2.4 mm, two triangles each.
# Coordinates [y, z] in metres; the needle is inserted upward along +z.
name: square_three_fixed_sides
description: >-
  0.06 m square of homogeneous soft tissue, fixed on the right, top and left sides; the needle
  enters through the free bottom side. Target up and to the left of the centre (bevel left).
tissue:
  # edges: 0 bottom (free, needle side), 1 right, 2 top, 3 left
  boundary: [[-0.03, 0.0], [0.03, 0.0], [0.03, 0.06], [-0.03, 0.06]]
  # prostate-like soft tissue, ~60 kPa (Krouskop et al., Ultrasonic Imaging 20:260-274,
  # 1998); nu = 0.45; 1040 kg/m^3
  material: {youngs_modulus: 60.0e3, poisson_ratio: 0.45, density: 1040.0}
  fixed_edges: [1, 2, 3]
  plane: strain
  thickness: 0.01
mesh: {kind: regular, spacing: 0.0024, diagonal: alternate, max_nodes: 200000}
needle:
  insertion_speed: 0.05
  time_step: 0.01
  cut_step: 5.0e-4
  curvature: 10.0
  cut_force: 0.3
  slip_force: 0.05
  kinetic_friction: 1.0
  contact_radius: 6.0e-4
  shaft_node_spacing: 2.0e-3
  stick_velocity_tolerance: 0.05
simulation:
  integrator: quasi_static
  rayleigh_alpha: 10.0
  rayleigh_beta: 0.0
  explicit_safety: 0.9
  max_substeps: 20000
insertion: {z0: -0.002, y_min: -0.010, y_max: 0.010, theta_min: -0.3, theta_max: 0.3,
            d_max: 0.050}
# on the rigid-tissue path of a bevel-left needle from (0, z0) at theta = 0: straight to the
# tissue at (0, 0), then s = 0.04 m of arc: ((1 - cos(kappa s)) / kappa, sin(kappa s) / kappa)
# with kappa = 10 1/m
target: [0.0079, 0.0389]
tolerances: {target: 1.0e-3, clearance: 0.0}
