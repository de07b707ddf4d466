#!/usr/bin/env bash
# The whole lab calibration session: (capture →) detect → per-view → INITIAL → LM →
# SLM → evaluate → report → export, resumable (rerun it after an interruption or
# after adding images: only what changed is redone).  Thin over `rigcal session`.
set -euo pipefail

usage() {
  cat <<'USAGE'
Usage: scripts/lab-session.sh [options] SESSION

Calibrates a camera rig from a session folder (see `rigcal session --help` for
its layout).  With --images, SESSION/session.yaml is created first from a folder
holding one subfolder of images per camera (images named by position, e.g.
cam0/pos000.png and cam1/pos000.png are one position).

Options:
  --images DIR     folder of camera folders; creates SESSION/session.yaml
  --target SPEC    target spec YAML or built-in name (needed with --images)
  --models LIST    camera model for all cameras or one per camera (default opencv5)
  --capture N      first save N synchronized frames from OpenCV cameras into
                   SESSION/images (skipped cleanly when no camera exists)
  --devices LIST   VideoCapture indices for --capture (default 0,1)
  --jobs N         parallel processes for detection and per-view calibration
  --scheduler URL  Dask scheduler (tcp://host:port) for detection and per-view
  --source S       auto | detections | observations (default auto)
  -h, --help       this help

Example:
  scripts/lab-session.sh --images /tmp/lab/images --target camcal_planes_7x6 \
      --models personnaz --jobs 2 /tmp/lab/session

Exit codes: 0 done; 2 bad input (the message names it); 3 --capture found no
camera and there are no images; 1 internal error; 130 interrupted (rerun resumes).
USAGE
}

die() { echo "lab-session.sh: error: $*" >&2; exit 2; }
say() { echo "lab-session.sh: $*" >&2; }

here=$(cd "$(dirname "$0")/.." && pwd)
rigcal=${RIGCAL:-$here/.venv/bin/rigcal}
images="" target="" models="opencv5" capture="" devices="0,1" session=""
run_options=()
while (($#)); do
  case $1 in
    -h|--help) usage; exit 0 ;;
    --images) images=${2:?--images needs a folder}; shift 2 ;;
    --target) target=${2:?--target needs a spec}; shift 2 ;;
    --models) models=${2:?--models needs a list}; shift 2 ;;
    --capture) capture=${2:?--capture needs a number of frames}; shift 2 ;;
    --devices) devices=${2:?--devices needs a list}; shift 2 ;;
    --jobs|--scheduler|--source) run_options+=("$1" "${2:?$1 needs a value}"); shift 2 ;;
    -*) usage >&2; die "unknown option $1" ;;
    *) [[ -z $session ]] || die "one SESSION only (got '$session' and '$1')"
       session=$1; shift ;;
  esac
done
[[ -n $session ]] || { usage >&2; die "give a SESSION folder"; }
[[ -x $rigcal ]] || die "$rigcal not found: run 'make setup' first"

if [[ -n $capture ]]; then
  [[ $capture =~ ^[1-9][0-9]*$ ]] || die "--capture needs a positive number, got '$capture'"
  status=0
  "$rigcal" session capture "$session" --frames "$capture" --devices "$devices" || status=$?
  if ((status == 3)); then
    say "no camera found: capture skipped"
    if [[ ! -d $session/images ]]; then
      echo "lab-session.sh: error: no camera and no images in $session/images" >&2
      exit 3
    fi
  elif ((status != 0)); then
    exit "$status"
  fi
  images=${images:-$session/images}
fi

if [[ -n $images ]]; then
  [[ -n $target ]] || die "--images needs --target SPEC"
  "$rigcal" session init "$session" --images "$images" --target "$target" --models "$models"
elif [[ ! -f $session/session.yaml ]]; then
  die "$session has no session.yaml: give --images DIR --target SPEC to create it"
fi

"$rigcal" session run "$session" "${run_options[@]}"
if [[ -f $session/report/index.html ]]; then
  say "report: $session/report/index.html"
fi
