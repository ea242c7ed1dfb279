#!/usr/bin/env bash
# Builds the abf_interfaces ROS 2 message package (msgs_schema/abf_interfaces) into a virtual environment,
# using only the ROS 2 Jazzy wheels from PyPI (no ROS installation), as recorded in
# shared/reference/ros2-wheels.md: the wheels' exported CMake files name the manylinux build's Python and
# numpy include folders, so they are pointed at this venv's before configuring.
# Usage: scripts/build_interfaces.sh [VENV]   (default: .venv in the repository root)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv=$(cd "${1:-$root/.venv}" && pwd)
py="$venv/bin/python"
py_inc=$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
np_inc=$("$py" -c 'import numpy; print(numpy.get_include())')
# Whatever CPython the wheels were built with: /opt/python/cpXY-cpXY/... (3.11, 3.12)
mp='/opt/python/cp3[0-9]*-cp3[0-9]*'
{ grep -rlZ --include='*.cmake' -E '/opt/python/cp3[0-9]+-cp3[0-9]+/' "$venv/share" 2>/dev/null || true; } |
while IFS= read -r -d '' f; do
  sed -i -E -e "s#$mp/include/python3\.[0-9]+#$py_inc#g" \
            -e "s#$mp/lib/python3\.[0-9]+/site-packages/numpy/_core/include#$np_inc#g" "$f"
done
build=$(mktemp -d)
trap 'rm -rf "$build"' EXIT
cmake_bin="$venv/bin/cmake"; [ -x "$cmake_bin" ] || cmake_bin=cmake
export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
"$cmake_bin" -S "$root/msgs_schema/abf_interfaces" -B "$build" -DCMAKE_PREFIX_PATH="$venv" \
  -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
  > "$build/configure.log" 2>&1 || { cat "$build/configure.log"; exit 1; }
"$cmake_bin" --build "$build" -j 2 > "$build/build.log" 2>&1 || { tail -50 "$build/build.log"; exit 1; }
"$cmake_bin" --install "$build" > /dev/null
"$py" -c 'from abf_interfaces.msg import RotatingField, EpisodeEvent' && echo "abf_interfaces built into $venv"
