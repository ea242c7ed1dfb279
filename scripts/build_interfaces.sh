#!/usr/bin/env bash
# Builds the ROS 2 message packages of msgs_schema/ (every folder with a package.xml: abf_interfaces, tf2_msgs) into
# a virtual environment, in dependency order (catkin_pkg's topological order), using only the ROS 2 Jazzy wheels from
# PyPI (no ROS installation), as recorded in shared/reference/ros2-wheels.md: the wheels' exported CMake files name
# the manylinux build's Python and numpy include folders, so they are pointed at this venv's before configuring.
# Each package built leaves the hash of its sources in <venv>/share/<package>/source.sha256; when every package's
# hash is current and it imports, nothing is built (--force builds all the same).
# Usage: scripts/build_interfaces.sh [--force] [VENV]   (default: .venv in the repository root)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
force=0
if [ "${1:-}" = --force ]; then force=1; shift; fi
venv=$(cd "${1:-$root/.venv}" && pwd)
py="$venv/bin/python"
# name<TAB>folder per package, dependencies first
order=$("$py" -c 'import sys
from catkin_pkg.topological_order import topological_order
for path, pkg in topological_order(sys.argv[1]):
    print(f"{pkg.name}\t{path}")' "$root/msgs_schema")
mapfile -t packages <<< "$order"
[ -n "$order" ] || { echo "build_interfaces.sh: no package.xml under $root/msgs_schema" >&2; exit 1; }
source_hash() { (cd "$root/msgs_schema/$1" && find . -type f | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-64); }
current=1
for entry in "${packages[@]}"; do
  name=${entry%%$'\t'*} dir=${entry#*$'\t'}
  if [ "$(cat "$venv/share/$name/source.sha256" 2>/dev/null)" != "$(source_hash "$dir")" ] ||
     ! "$py" -c "import $name.msg" 2>/dev/null; then current=0; fi
done
if [ $force = 0 ] && [ $current = 1 ]; then
  echo "msgs_schema packages current in $venv: ${packages[*]%%$'\t'*}"; exit 0
fi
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
for entry in "${packages[@]}"; do
  name=${entry%%$'\t'*} dir=${entry#*$'\t'} b="$build/${entry%%$'\t'*}"
  "$cmake_bin" -S "$root/msgs_schema/$dir" -B "$b" -DCMAKE_PREFIX_PATH="$venv" -DCMAKE_INSTALL_PREFIX="$venv" \
    -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
    > "$build/$name-configure.log" 2>&1 || { cat "$build/$name-configure.log"; exit 1; }
  "$cmake_bin" --build "$b" -j 2 > "$build/$name-build.log" 2>&1 || { tail -50 "$build/$name-build.log"; exit 1; }
  "$cmake_bin" --install "$b" > /dev/null
  "$py" -c "import $name.msg"
  source_hash "$dir" > "$venv/share/$name/source.sha256"
  echo "$name built into $venv"
done
