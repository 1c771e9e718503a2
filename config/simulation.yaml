# Parameters of simulation_node (ros2 run needle_planner simulation_node --ros-args --params-file ...)
simulation_node:
  ros__parameters:
    # Scene YAML; empty = the installed config/scenes/prostate_biopsy_axial.yaml. Read-only.
    scene_file: ""
    # InsertionPlan topic whose plans are executed (the planner's latched ~/plan); empty =
    # none (plans then come only through ~/execute_plan). Read-only.
    plan_topic: "/planner_node/plan"
    # Level for bare plans (no problem attached) with FIDELITY_DEFAULT: "kinematic" (rigid
    # tissue, constant curvature), "fast", "balanced" (the scene as written), "accurate",
    # "reference" or "auto". A plan from the planner is executed at its verified fidelity.
    fidelity: "balanced"
    # Minimum needle frame rate of a playback [Hz]. Range [1, 200].
    publish_rate: 30.0
    # Most deformed-mesh frames per wall second (the mesh is ~99 % of the marker bytes; the
    # last frame always has it) [Hz]. Range [0.1, 200].
    mesh_rate: 5.0
    # Simulated seconds per wall-clock second of playback (1 = real time). Range [0.1, 100].
    time_scale: 1.0
    # Colour of the tissue mesh: "tissue" (by tissue type) or "displacement".
    color_by: "tissue"
    # Also draw the mesh edges.
    show_edges: true
