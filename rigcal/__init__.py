"""rigcal: camera-rig calibration and reconstruction.

Subpackages (dependencies point one way: targets -> calib -> rig -> recon -> app):
    rigcal.targets  target specs, detection, rendering, printing
    rigcal.calib    camera models, projection, geometry primitives, single camera
    rigcal.rig      rig model and the ONE / INITIAL / LM / SLM methods
    rigcal.recon    reconstruction with calibrated or weakly calibrated rigs
    rigcal.app      the pipeline of stages, the `rigcal` commands, the lab session, the report
rigcal.errors and rigcal.fileio are the base every layer may use.
"""
# The one place the version is written (pyproject reads it from here): looking it up in the
# installed metadata costs 50 ms of start-up.
__version__ = "0.1.0"
