"""rigcal.rig: rig model and the ONE / INITIAL / LM / SLM calibration methods."""
