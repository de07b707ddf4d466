#!/usr/bin/env bash
# make demo: renders a synthetic two-camera session with the CamCal disk target
# (Personnaz & Sturm's set-up, exact ground truth in truth.json) and runs the lab
# session on it with scripts/lab-session.sh: detection in the rendered images,
# per-view, INITIAL, LM, SLM, held-out evaluation, HTML report, exports.
# RIGCAL_DEMO_DIR (default /tmp/rigcal-demo) and RIGCAL_DEMO_POSITIONS (default 6)
# change where and how large.
set -euo pipefail
cd "$(dirname "$0")/.."
rigcal=.venv/bin/rigcal
session=${RIGCAL_DEMO_DIR:-/tmp/rigcal-demo}
positions=${RIGCAL_DEMO_POSITIONS:-6}

echo "== rigcal $("$rigcal" --version | cut -d' ' -f2): demo session in $session"
rm -rf "$session"
"$rigcal" render --preset personnaz --positions "$positions" -o "$session"
scripts/lab-session.sh --jobs 2 "$session"
echo "== the SLM rig"
"$rigcal" inspect "$session/results/SLM/rig.json"
echo "== done: images in $session/images, results in $session/results,"
echo "   exports in $session/export, report: $session/report/index.html"
