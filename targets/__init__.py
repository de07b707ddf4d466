"""rigcal.targets: calibration-target specs, detection, rendering and printing."""
