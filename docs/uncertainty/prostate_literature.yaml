# Uncertainty block for config/scenes/prostate_biopsy_axial.yaml (docs/uncertainty.md):
#   needle-planner robustness prostate_biopsy_axial --uncertainty docs/uncertainty/prostate_literature.yaml ...
# Each spread is either read from the literature (the order of magnitude of the reported
# between-specimen spread) or an assumption stated as such; docs/uncertainty.md gives the
# sources and the reasoning.
uncertainty:
  materials:
    # periprostatic fat: Krouskop et al. 1998 (Ultrasonic Imaging 20:260-274) report fat
    # moduli with standard deviations of roughly a third of the mean
    tissue:
      youngs_modulus: {distribution: lognormal, cv: 0.35}
      poisson_ratio: {distribution: truncated_normal, std: 0.02, low: 0.40, high: 0.49}
    # normal prostate: Krouskop et al. 1998, ~55-70 kPa with spreads of ~20-30 % of the mean;
    # in-vivo patient-to-patient spread is larger still (assumed cv 0.3)
    prostate:
      youngs_modulus: {distribution: lognormal, cv: 0.3}
      poisson_ratio: {distribution: truncated_normal, std: 0.02, low: 0.40, high: 0.49}
  needle:
    # cutting and friction parameters vary between tissues and insertions (Okamura, Simone and
    # O'Leary, IEEE TBME 51(10), 2004: force models fitted per tissue); nobody calibrates them
    # per patient (issue 16): wide spreads, assumed
    cut_force: {distribution: lognormal, cv: 0.3}
    slip_force: {distribution: lognormal, cv: 0.5}
    kinetic_friction: {distribution: lognormal, cv: 0.5}
    # bevel-tip curvature varies with the tissue (Majewicz et al., IEEE TBME 59(2), 2012, ex
    # vivo and in vivo); assumed cv 0.1
    curvature: {distribution: lognormal, cv: 0.1}
  entry:
    # robot/template precision (assumed): 0.5 mm and 0.5 degree standard deviations
    y0: {distribution: normal, std: 5.0e-4}
    theta: {distribution: normal, std: 0.0087}
