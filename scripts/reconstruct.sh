#!/usr/bin/env bash
# Reconstructs 3-D points with a calibrated rig: thin over `rigcal reconstruct`.
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: scripts/reconstruct.sh [options] RIG LEFT RIGHT [LEFT RIGHT...]

RIG is a rigcal-rig file or a session folder (its results/SLM/rig.json).  LEFT
RIGHT are image pairs of the first two cameras, or rigcal detection files
(*.json, points matched by target point id).  Writes PLY clouds into OUT.

Options:
  -o, --output D   output folder (default: RIG's session/reconstruction)
  --dense          dense stereo (SGBM on rectified images) instead of sparse
  --cameras A B    rig cameras of the pairs (names or indices; default 0 1)
  -h, --help       this help

Example:
  scripts/reconstruct.sh /tmp/session /tmp/session/images/cam0/pos000.png \
      /tmp/session/images/cam1/pos000.png

Exit codes: 0 done; 2 bad input; 1 internal error.
USAGE
}

die() { echo "reconstruct.sh: error: $*" >&2; exit 2; }

here=$(cd "$(dirname "$0")/.." && pwd)
rigcal=${RIGCAL:-$here/.venv/bin/rigcal}
out="" mode="sparse"
cameras=(0 1)
inputs=()
while (($#)); do
  case $1 in
    -h|--help) usage; exit 0 ;;
    -o|--output) out=${2:?-o needs a folder}; shift 2 ;;
    --dense) mode="dense"; shift ;;
    --cameras) cameras=("${2:?--cameras needs two cameras}" "${3:?--cameras needs two cameras}")
               shift 3 ;;
    -*) usage >&2; die "unknown option $1" ;;
    *) inputs+=("$1"); shift ;;
  esac
done
((${#inputs[@]} >= 3)) || { usage >&2; die "give RIG and at least one LEFT RIGHT pair"; }
rig=${inputs[0]}
pairs=("${inputs[@]:1}")
((${#pairs[@]} % 2 == 0)) || die "images come in LEFT RIGHT pairs (got ${#pairs[@]})"
if [[ -d $rig ]]; then
  out=${out:-$rig/reconstruction}
  rig=$rig/results/SLM/rig.json
fi
[[ -f $rig ]] || die "no rig file $rig (run scripts/lab-session.sh first)"
out=${out:-reconstruction}
[[ -x $rigcal ]] || die "$rigcal not found: run 'make setup' first"

kind=(--pairs)
if [[ ${pairs[0]} == *.json ]]; then kind=(--detections); fi
"$rigcal" reconstruct "$rig" "${kind[@]}" "${pairs[@]}" --cameras "${cameras[@]}" \
  --mode "$mode" -o "$out"
echo "reconstruct.sh: results in $out" >&2
