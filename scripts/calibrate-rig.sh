#!/usr/bin/env bash
# Calibrates a rig from one folder of images per camera, without a session folder:
# rigcal detect per camera, then rigcal rig (SLM by default), then rigcal export.
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: scripts/calibrate-rig.sh --target SPEC -o OUT [options] CAMDIR CAMDIR...

One CAMDIR of images per camera, in rig order (the first is the rig frame);
positions are matched across cameras by image name (pos003.png in every folder).
Writes OUT/detections/<camera>/, OUT/rig.json, OUT/calibration-<METHOD>.json and
the exports in OUT/export/.

Options:
  --target SPEC    target spec YAML or built-in name (required)
  -o, --output D   output folder (required)
  --models LIST    camera model for all cameras or one per camera (default opencv5)
  --method M       ONE | INITIAL | LM | SLM (default SLM)
  --jobs N         images detected in parallel (default 1)
  -h, --help       this help

Example:
  scripts/calibrate-rig.sh --target camcal_planes_7x6 --models personnaz \
      -o /tmp/rig /tmp/session/images/cam0 /tmp/session/images/cam1

Exit codes: 0 done; 2 bad input or nothing detected; 1 internal error.
USAGE
}

die() { echo "calibrate-rig.sh: error: $*" >&2; exit 2; }

here=$(cd "$(dirname "$0")/.." && pwd)
rigcal=${RIGCAL:-$here/.venv/bin/rigcal}
target="" out="" models="opencv5" method="SLM" jobs=1
cameras=()
while (($#)); do
  case $1 in
    -h|--help) usage; exit 0 ;;
    --target) target=${2:?--target needs a spec}; shift 2 ;;
    -o|--output) out=${2:?-o needs a folder}; shift 2 ;;
    --models) models=${2:?--models needs a list}; shift 2 ;;
    --method) method=${2:?--method needs ONE, INITIAL, LM or SLM}; shift 2 ;;
    --jobs) jobs=${2:?--jobs needs a number}; shift 2 ;;
    -*) usage >&2; die "unknown option $1" ;;
    *) cameras+=("$1"); shift ;;
  esac
done
[[ -n $target && -n $out ]] || { usage >&2; die "--target and -o are required"; }
((${#cameras[@]} >= 2)) || die "give at least two camera folders (got ${#cameras[@]})"
[[ -x $rigcal ]] || die "$rigcal not found: run 'make setup' first"

detections=()
for folder in "${cameras[@]}"; do
  [[ -d $folder ]] || die "no such camera folder: $folder"
  name=$(basename "$folder")
  echo "== detect $name" >&2
  "$rigcal" detect "$folder" --target "$target" -o "$out/detections/$name" --jobs "$jobs"
  detections+=("$out/detections/$name")
done
echo "== rig ($method)" >&2
"$rigcal" rig --detections "${detections[@]}" --target "$target" --models "$models" \
  --method "$method" -o "$out"
echo "== export" >&2
"$rigcal" export "$out/rig.json" -o "$out/export"
echo "calibrate-rig.sh: rig in $out/rig.json, exports in $out/export" >&2
