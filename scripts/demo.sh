#!/usr/bin/env bash
# make demo: a lab session on a synthetic two-camera rig rendered on the fly.
# Until the disk detector and `rigcal session` land, the rig is calibrated from
# the session's observations.json (exact projections + 0.1 px noise) instead of
# from detections in the rendered images.
set -euo pipefail
cd "$(dirname "$0")/.."
rigcal=(.venv/bin/rigcal)
session=${RIGCAL_DEMO_DIR:-/tmp/rigcal-demo}

echo "== rigcal $("${rigcal[@]}" --version | cut -d' ' -f2): demo session in $session"
rm -rf "$session"
"${rigcal[@]}" render --preset personnaz --positions 7 -o "$session"
for method in ONE INITIAL LM SLM; do
  echo "== $method"
  "${rigcal[@]}" rig "$session" --method "$method" -o "$session/results/$method" 2>/dev/null
done
echo "== the SLM rig"
"${rigcal[@]}" inspect "$session/results/SLM/rig.json"
echo "== exports"
"${rigcal[@]}" export "$session/results/SLM/rig.json" -o "$session/results/export"
echo "== done: images in $session/images, results in $session/results"
