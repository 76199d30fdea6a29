#!/usr/bin/env bash
# The README's test command (and what .ci/run calls): installs every dependency from Debian's
# packages, builds everything and runs all tests -- gtest unit tests per stage and the rostest
# integration tests -- through ctest, which exits non-zero when any test fails
# (`make run_tests` would not: ../shared/notes/ros-on-debian.md, pitfall 7).
set -euo pipefail
# Debian's ROS Python modules belong to /usr/bin/python3; a pyenv/venv python3 first on PATH
# cannot import them (catkin_pkg, rospkg for roslaunch-check and rostest).
export PATH="/usr/bin:$PATH"
cd "$(dirname "$0")/.."
./scripts/install_deps.sh
./scripts/build.sh
cd _build
ctest --output-on-failure --timeout 1200
