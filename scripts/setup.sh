#!/usr/bin/env bash
# Set up p2r_ros on a fresh Debian machine: system libraries for headless MuJoCo, a Python 3.11
# venv in .venv with the pinned stack, and the package itself (editable).
#   bash scripts/setup.sh            # runtime (with torch CPU, for the descriptors matcher)
#   bash scripts/setup.sh --test     # + test tools (pytest, mcap readers, Ray, colcon, transformers)
set -euo pipefail
cd "$(dirname "$0")/.."
want_test=0
for a in "$@"; do [ "$a" = "--test" ] && want_test=1; done

apt_install() {
  local missing=()
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  [ ${#missing[@]} -eq 0 ] && return 0
  local sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq "${missing[@]}"
}
# OSMesa renders MuJoCo on the CPU; where a release lacks it, EGL (Mesa) is the fallback the recorder picks.
if apt-cache show libosmesa6 >/dev/null 2>&1 || dpkg -s libosmesa6 >/dev/null 2>&1; then
  apt_install libosmesa6 libgl1
else
  apt_install libegl1 libegl-mesa0 libgl1
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 "$HOME/.pyenv/versions/3.11.7/bin/python3.11"; do
    if command -v "$c" >/dev/null 2>&1; then PY=$c; break; fi
  done
fi
if [ -z "$PY" ]; then
  apt_install python3.11 python3.11-venv
  PY=python3.11
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip setuptools wheel
python -m pip install -q -r requirements.txt
if [ "$want_test" = 1 ]; then
  python -m pip install -q -r requirements-test.txt
fi
python -m pip install -q --no-deps -e .
# Make the venv an ament prefix for this package too, as colcon's install space is: `ros2 run p2r_ros reward_node`
# finds it through AMENT_PREFIX_PATH (scripts/ros_env.sh) in share/ament_index and runs lib/p2r_ros/<executable>.
mkdir -p .venv/share/ament_index/resource_index/packages .venv/share/p2r_ros/config .venv/lib/p2r_ros
: > .venv/share/ament_index/resource_index/packages/p2r_ros
cp package.xml .venv/share/p2r_ros/
cp config/*.yaml .venv/share/p2r_ros/config/
for exe in reward_node p2r-demo p2r-rescore p2r-play p2r-sim p2r-bench p2r-train; do
  printf '#!/bin/sh\nexec "%s/.venv/bin/%s" "$@"\n' "$(pwd)" "$exe" > ".venv/lib/p2r_ros/$exe"
  chmod +x ".venv/lib/p2r_ros/$exe"
done
echo "p2r_ros is set up in $(pwd)/.venv"
