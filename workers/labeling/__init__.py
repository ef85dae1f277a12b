"""DLO-WSL labelling pipelines: calibration, trajectory, projection, spline, correction, masks."""
