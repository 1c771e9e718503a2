# Transrectal prostate biopsy in a sagittal slice, after Fig. 6 of Alterovitz et al. (ICRA
# 2005). Coordinates [y, z] in metres: y from inferior (apex, -y) to superior (bladder, +y),
# z from posterior (rectal wall, z = 0) to anterior (pubic symphysis, top). The needle leaves
# the transrectal probe at z0 and is inserted upward along +z.
name: prostate_sagittal
description: >-
  Sagittal slice (~0.10 m x 0.085 m): rectum and probe below (posterior), prostate in the
  middle with the urethra running along it from the bladder neck to the apex, bladder above and
  superior, pubic bone anterior-inferior. Target in the posterior peripheral zone.
tissue:
  # edges: 0 rectal wall (probe window), 1 and 7 lower diagonals, 2 superior side,
  # 3 upper-right diagonal, 4 anterior (top), 5 upper-left diagonal, 6 inferior side
  boundary:
    - [-0.045, 0.000]
    - [0.045, 0.000]
    - [0.050, 0.020]
    - [0.050, 0.075]
    - [0.040, 0.085]
    - [-0.040, 0.085]
    - [-0.050, 0.075]
    - [-0.050, 0.020]
  # periprostatic fat / connective tissue: ~18-20 kPa (Krouskop et al., Ultrasonic Imaging
  # 20:260-274, 1998, fat at 5 % precompression); nu = 0.45; density ~950 kg/m^3.
  material: {youngs_modulus: 20.0e3, poisson_ratio: 0.45, density: 950.0}
  regions:
    # normal prostate, ~55-70 kPa (Krouskop et al. 1998), tilted 15 degrees; 1040 kg/m^3
    - name: prostate
      polygon:
        - [0.020284, 0.039435]
        - [0.018092, 0.043646]
        - [0.014129, 0.046914]
        - [0.008782, 0.048916]
        - [0.002576, 0.049459]
        - [-0.003882, 0.048489]
        - [-0.009961, 0.046100]
        - [-0.015064, 0.042527]
        - [-0.018692, 0.038119]
        - [-0.020491, 0.033308]
        - [-0.020284, 0.028565]
        - [-0.018092, 0.024354]
        - [-0.014129, 0.021086]
        - [-0.008782, 0.019084]
        - [-0.002576, 0.018541]
        - [0.003882, 0.019511]
        - [0.009961, 0.021900]
        - [0.015064, 0.025473]
        - [0.018692, 0.029881]
        - [0.020491, 0.034692]
      youngs_modulus: 62.0e3
      poisson_ratio: 0.45
      density: 1040.0
    # bladder (wall and contents) treated as a compliant solid: E = 10 kPa is an assumption
    # of this scene (filled-bladder wall stiffness varies widely with filling), touches the
    # superior and anterior boundary.
    - name: bladder
      polygon:
        - [0.019, 0.056]
        - [0.030, 0.045]
        - [0.050, 0.038]
        - [0.050, 0.075]
        - [0.040, 0.085]
        - [0.015, 0.085]
        - [0.010, 0.070]
      youngs_modulus: 10.0e3
      poisson_ratio: 0.45
      density: 1020.0
    # pubic symphysis: rigid, its nodes are fixed
    - name: pubic_bone
      polygon:
        - [-0.040, 0.085]
        - [-0.046, 0.079]
        - [-0.030, 0.066]
        - [-0.012, 0.064]
        - [-0.004, 0.072]
        - [-0.008, 0.085]
      rigid: true
      density: 1900.0
  fixed_edges: [2, 3, 4, 5, 6]
  plane: strain
  thickness: 0.01
mesh:
  kind: triangle
  max_element_area: 2.5e-5
  min_angle: 28.0
  needle_corridor_area: 8.0e-6
  max_nodes: 200000
needle:
  insertion_speed: 0.05
  time_step: 0.01
  cut_step: 5.0e-4
  curvature: 12.0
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
insertion: {z0: -0.002, y_min: -0.015, y_max: 0.015, theta_min: -0.5, theta_max: 0.5,
            d_max: 0.070}
target: [0.006, 0.028]
obstacles:
  # prostatic urethra along the gland's long axis (3 mm anterior of it), 4 mm wide, from the
  # bladder neck (base) to beyond the apex
  - [[-0.026408, 0.034100], [-0.025373, 0.030237], [0.020992, 0.042660], [0.019956, 0.046524]]
  # bladder (do not puncture)
  - [[0.019, 0.056], [0.030, 0.045], [0.050, 0.038], [0.050, 0.075], [0.040, 0.085],
     [0.015, 0.085], [0.010, 0.070]]
  # pubic bone
  - [[-0.040, 0.085], [-0.046, 0.079], [-0.030, 0.066], [-0.012, 0.064], [-0.004, 0.072],
     [-0.008, 0.085]]
tolerances: {target: 1.0e-3, clearance: 0.0}
