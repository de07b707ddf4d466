"""rigcal's benchmarks and paper reproductions, side by side with mrcal and OpenCV.

A plain package run from the repository root, outside the installed `rigcal` (no
library module imports it):

    .venv/bin/python -m bench               # every benchmark (`make bench`)
    .venv/bin/python -m bench --list        # their names, and the modules with own options
    .venv/bin/python -m bench rig --quick   # one, in its quick mode

One module per topic (projection, single, bundle, rig, tags, disks, personnaz, recon,
weak, stratified, cli), the shared timing helpers in bench/timing.py.  Real data is
read from ../shared/data (SHARED_DATA); a table that needs it says "skipped" without it.
"""
from pathlib import Path

#: ../shared/data next to the repository: the real data sets (may be absent).
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
