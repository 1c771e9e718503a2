# Parameters of planner_node (ros2 run needle_planner planner_node --ros-args --params-file ...)
planner_node:
  ros__parameters:
    # Scene YAML; empty = the installed config/scenes/prostate_biopsy_axial.yaml. Read-only.
    scene_file: ""
    # Planner method for requests with METHOD_DEFAULT: "default" or "paper".
    method: "default"
    # Fidelity for requests with FIDELITY_DEFAULT: "kinematic" (rigid tissue, constant
    # curvature), "fast", "balanced" (the scene as written), "accurate", "reference" or "auto".
    # Its planner is built at start-up; other levels on first use.
    fidelity: "balanced"
    # Tip-to-target tolerance [m] for requests that leave target_tolerance at 0;
    # 0 = the scene's tolerances.target. Range [0, 0.05].
    target_tolerance: 0.0
    # Planning-time budget [s] for requests that leave max_planning_time at 0; 0 = no budget.
    # Range [0, 3600].
    max_planning_time: 60.0
    # Bevel rotations (180 deg flips during the insertion) a plan may use for requests that
    # leave max_bevel_flips at 0; 0 = a fixed bevel (the paper's single-arc plan). Range [0, 10].
    max_bevel_flips: 0
    # Robust requests (min_success_probability > 0): Monte Carlo samples of the confirming
    # success estimate for requests that leave uncertainty_samples at 0. Range [1, 1000000].
    uncertainty_samples: 1000
    # Robust requests: address of an existing Dask scheduler (e.g. tcp://host:8786) running the
    # samples, for requests that leave scheduler_address empty; empty = in the node's process.
    scheduler_address: ""
    # Managed (lifecycle) node: true = configure (load the scene, warm up) and activate at
    # start-up, so `ros2 run` just works; false = wait for a lifecycle manager (requests are
    # answered NOT_READY until active). Read-only.
    autostart: true
