#!/usr/bin/env bash
# Configures and builds everything (core library, tools, unit tests, ROS layer, rostests)
# into _build. Extra arguments go to cmake, e.g. -DSF_WITH_ROS=OFF.
set -euo pipefail
# Debian's ROS Python modules belong to /usr/bin/python3; a pyenv/venv python3 first on PATH
# cannot import them (catkin_pkg, rospkg for roslaunch-check and rostest).
export PATH="/usr/bin:$PATH"
cd "$(dirname "$0")/.."
cmake -S . -B _build -DCMAKE_BUILD_TYPE=RelWithDebInfo -DPYTHON_EXECUTABLE=/usr/bin/python3 "$@"
jobs=$(nproc)
make -C _build -j"$jobs" all
# catkin's `tests` target builds the rostest executables (absent without catkin).
if grep -q "^tests:" _build/Makefile 2>/dev/null; then
  make -C _build -j"$jobs" tests
fi
