# Entry precision only (the robot's y0 and theta errors, assumed 0.5 mm and 0.5 degree
# standard deviations): every sample shares the nominal tissue, so each worker builds one
# simulator. docs/uncertainty.md.
uncertainty:
  entry:
    y0: {distribution: normal, std: 5.0e-4}
    theta: {distribution: normal, std: 0.0087}
