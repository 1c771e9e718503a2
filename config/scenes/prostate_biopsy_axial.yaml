# Transrectal prostate biopsy in an axial slice, after Fig. 1 of Alterovitz et al.,
# "Planning for steerable bevel-tip needle insertion through 2D soft tissue with obstacles"
# (ICRA 2005). Coordinates [y, z] in metres: y lateral (patient left-right), z from the rectal
# probe (bottom, z = 0) toward the pubic bone (top). The needle leaves the probe at z0 and is
# inserted upward along +z, theta measured from +z toward +y.
#
# The target sits in the prostate right above the urethra: every straight line from the probe
# (y0 in [y_min, y_max], theta in [theta_min, theta_max]) to it crosses the urethra, while
# constant-curvature arcs (curvature 12 1/m, either bevel) from the probe edges curve around
# the urethra and reach it with ~1-2.5 mm clearance (checked when the scene was made; the
# deformable-tissue planner refines this).
name: prostate_biopsy_axial
description: >-
  Axial slice (~0.10 m x 0.085 m) with a transrectal probe at the bottom, prostate, softer
  periprostatic tissue, rigid pubic bone at the top; obstacles are the pubic arch rami and the
  urethra. Target above the urethra: unreachable by a straight needle, reachable by a curved one.
tissue:
  # edges: 0 probe window (bottom), 1 and 9 lower diagonals, 2/8 lower sides, 3/7 upper sides,
  # 4/6 upper diagonals, 5 top
  boundary:
    - [-0.020, 0.000]
    - [0.020, 0.000]
    - [0.045, 0.010]
    - [0.050, 0.035]
    - [0.045, 0.065]
    - [0.025, 0.085]
    - [-0.025, 0.085]
    - [-0.045, 0.065]
    - [-0.050, 0.035]
    - [-0.045, 0.010]
  # periprostatic fat / connective tissue. Krouskop et al., "Elastic moduli of breast and
  # prostate tissues under compression", Ultrasonic Imaging 20:260-274 (1998), report fat
  # ~18-20 kPa at 5 % precompression; nu = 0.45 (nearly incompressible soft tissue, kept below
  # 0.5 to limit the locking of constant-strain triangles); fat density ~950 kg/m^3.
  material: {youngs_modulus: 20.0e3, poisson_ratio: 0.45, density: 950.0}
  regions:
    # normal prostate: Krouskop et al. 1998 measured ~55-70 kPa (anterior/posterior, low
    # precompression); soft tissue density ~1040 kg/m^3.
    - name: prostate
      polygon:
        - [0.024000, 0.036000]
        - [0.022825, 0.042489]
        - [0.019416, 0.048343]
        - [0.014107, 0.052989]
        - [0.007416, 0.055972]
        - [0.000000, 0.057000]
        - [-0.007416, 0.055972]
        - [-0.014107, 0.052989]
        - [-0.019416, 0.048343]
        - [-0.022825, 0.042489]
        - [-0.024000, 0.036000]
        - [-0.022825, 0.029511]
        - [-0.019416, 0.023657]
        - [-0.014107, 0.019011]
        - [-0.007416, 0.016028]
        - [0.000000, 0.015000]
        - [0.007416, 0.016028]
        - [0.014107, 0.019011]
        - [0.019416, 0.023657]
        - [0.022825, 0.029511]
      youngs_modulus: 62.0e3
      poisson_ratio: 0.45
      density: 1040.0
    # pubic bone (symphysis region) at the top, touching the boundary: rigid, its nodes are
    # fixed (cortical bone E ~ 10-20 GPa is irrelevant once the nodes are fixed).
    - name: pubic_bone
      polygon:
        - [-0.025, 0.074]
        - [-0.012, 0.074]
        - [0.000, 0.070]
        - [0.012, 0.074]
        - [0.025, 0.074]
        - [0.025, 0.085]
        - [-0.025, 0.085]
      rigid: true
      density: 1900.0
  fixed_edges: [2, 3, 4, 5, 6, 7, 8]
  plane: strain
  thickness: 0.01
mesh:
  kind: triangle
  max_element_area: 2.5e-5     # coarse far from the needle (~1400 elements in all)
  min_angle: 28.0
  needle_corridor_area: 8.0e-6  # finer where the needle can reach
  max_nodes: 200000
needle:
  insertion_speed: 0.05
  time_step: 0.01
  cut_step: 5.0e-4
  curvature: 12.0             # [1/m]: radius ~83 mm, typical of thin Nitinol bevel needles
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
# probe: 20 mm wide needle guide 2 mm below the rectal wall
insertion: {z0: -0.002, y_min: -0.010, y_max: 0.010, theta_min: -0.35, theta_max: 0.35,
            d_max: 0.080}
target: [0.000, 0.053]
obstacles:
  # urethra (with sphincter), ~9 mm across
  - [[0.0045, 0.037], [0.003897, 0.03925], [0.00225, 0.040897], [0.0, 0.0415],
     [-0.00225, 0.040897], [-0.003897, 0.03925], [-0.0045, 0.037], [-0.003897, 0.03475],
     [-0.00225, 0.033103], [0.0, 0.0325], [0.00225, 0.033103], [0.003897, 0.03475]]
  # right pubic arch ramus
  - [[0.010, 0.060], [0.030, 0.050], [0.040, 0.056], [0.026, 0.068], [0.013, 0.070]]
  # left pubic arch ramus
  - [[-0.010, 0.060], [-0.013, 0.070], [-0.026, 0.068], [-0.040, 0.056], [-0.030, 0.050]]
tolerances: {target: 1.0e-3, clearance: 1.0e-3}   # eps_t, eps_o [m]: keep 1 mm from the urethra and the arch
