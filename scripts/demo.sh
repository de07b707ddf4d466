#!/usr/bin/env bash
# make demo: a complete lab session on a synthetic rig rendered on the fly.
# Until the lab-session pipeline lands, this shows the camera-model registry.
set -euo pipefail
cd "$(dirname "$0")/.."
rigcal=(.venv/bin/rigcal)
echo "== rigcal $("${rigcal[@]}" --version)"
echo "== registered camera models"
"${rigcal[@]}" models
echo "== (the synthetic lab session arrives with the lab-session issue)"
