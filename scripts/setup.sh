#!/usr/bin/env bash
# Installs what rigcal needs on Debian 12, idempotently and quickly when done:
#   1. Debian packages (only when one is missing),
#   2. a virtual environment at .venv/ from Debian's python3, with
#      --system-site-packages so Debian's numpy/scipy/cv2/mrcal/apriltag are used,
#      and numpy<2 pinned through PIP_CONSTRAINT,
#   3. the editable build of the native core (redone only when C++ changed; the
#      Makefile decides that).
# Usage: scripts/setup.sh [system|venv|build]...   (default: all three)
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(
  build-essential cmake ninja-build pkg-config git
  python3-dev python3-venv python3-pip
  python3-numpy python3-scipy python3-matplotlib python3-pytest python3-yaml
  python3-opencv python3-mrcal libmrcal-dev python3-apriltag libapriltag-dev
  libceres-dev libeigen3-dev pybind11-dev python3-pybind11
  python3-distributed shellcheck  # rigcal session --scheduler; tests/test_scripts.py
  python3-hypothesis  # tests/test_fuzz_*.py: property tests over mutated input files
  python3-pytest-xdist  # make test runs the suite on every CPU (pytest -n auto)
  chromium  # headless browser for tests/test_report_browser.py
  mrcal  # mrcal-calibrate-cameras: the peer bench/startup.py times rigcal rig against
)
PY=/usr/bin/python3
VENV=.venv
export PIP_CONSTRAINT="$PWD/constraints.txt"
export PIP_DISABLE_PIP_VERSION_CHECK=1

say() { printf 'rigcal setup: %s\n' "$*"; }

setup_system() {
  local missing=()
  for package in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" \
      || missing+=("$package")
  done
  if ((${#missing[@]} == 0)); then return 0; fi
  say "installing Debian packages: ${missing[*]}"
  local sudo=()
  if [[ $(id -u) != 0 ]]; then sudo=(sudo); fi
  "${sudo[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq --no-install-recommends \
    "${missing[@]}"
}

setup_venv() {
  if [[ ! -x $VENV/bin/python ]]; then
    say "creating $VENV (Debian python3, --system-site-packages)"
    "$PY" -m venv --system-site-packages "$VENV"
  fi
  if ! "$VENV/bin/python" -c 'import scikit_build_core, pathspec' 2>/dev/null; then
    say "installing build tools into $VENV"
    "$VENV/bin/python" -m pip install -q "scikit-build-core>=0.10"
  fi
  "$VENV/bin/python" - <<'PYEOF'
import numpy, sys
if int(numpy.__version__.split(".")[0]) >= 2:
    sys.exit(f"rigcal setup: numpy {numpy.__version__} in the venv; mrcal and cv2 need numpy<2")
PYEOF
}

setup_build() {
  # Portable x86-64 baseline unless RIGCAL_NATIVE_ARCH=ON (passed every time: CMake's cache
  # would otherwise keep an earlier build's choice).
  local native_arch=${RIGCAL_NATIVE_ARCH:-OFF}
  say "building the native core (editable install, RIGCAL_NATIVE_ARCH=$native_arch)"
  CMAKE_BUILD_PARALLEL_LEVEL="${CMAKE_BUILD_PARALLEL_LEVEL:-2}" \
    "$VENV/bin/python" -m pip install -q --no-build-isolation --no-deps \
    --config-settings=editable.mode=redirect \
    --config-settings=cmake.define.RIGCAL_NATIVE_ARCH="$native_arch" -e .
}

steps=("$@")
if ((${#steps[@]} == 0)); then steps=(system venv build); fi
for step in "${steps[@]}"; do
  case $step in
    system) setup_system ;;
    venv) setup_venv ;;
    build) setup_build ;;
    *) echo "scripts/setup.sh: unknown step '$step' (system|venv|build)" >&2; exit 2 ;;
  esac
done
