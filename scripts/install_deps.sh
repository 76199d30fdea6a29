#!/usr/bin/env bash
# Installs every dependency of semantic_flow from Debian 12's own packages.
# ROS 1 comes from Debian (under /usr, no /opt/ros); see ../shared/notes/ros-on-debian.md
# for the verified package list. Safe to re-run: apt skips what is installed.
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

PKGS=(
  # toolchain
  build-essential cmake pkg-config git clang-format
  # ROS 1 (Debian packages)
  catkin libroscpp-dev libnodelet-dev libnodeletlib-tools pluginlib-dev
  libimage-transport-dev libcv-bridge-dev libtf2-ros-dev
  libpcl-conversions-dev libpcl-ros-dev
  ros-message-generation ros-message-runtime ros-std-msgs ros-sensor-msgs
  libdynamic-reconfigure-config-init-mutex-dev python3-dynamic-reconfigure
  librostest-dev python3-rostest libgtest-dev
  python3-roslaunch python3-rosmaster python3-rosbag librosbag-dev
  rosbash python3-rosnode python3-rostopic python3-rosmsg
  python3-sensor-msgs python3-tf2-msgs rviz
  libdiagnostic-updater-dev ros-diagnostic-msgs libvisualization-msgs-dev ros-visualization-msgs
  libtf2-geometry-msgs-dev ros-geometry-msgs python3-diagnostic-msgs python3-geometry-msgs
  # core library: OpenCV (with contrib: ximgproc, optflow), Eigen
  libopencv-dev libopencv-contrib-dev libeigen3-dev nlohmann-json3-dev
  # network: libtorch (C++) and tcmalloc (see ../shared/notes/cpu-budget.md)
  libtorch-dev libtcmalloc-minimal4
  # rviz screenshots under Xvfb
  xvfb xauth x11-utils imagemagick
  # real photographs for synthetic textures (optional input of sf_scenes)
  gnome-backgrounds
)

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y --no-install-recommends "${PKGS[@]}"

# roslaunch needs localhost to resolve (missing in some bare images).
if ! getent hosts localhost >/dev/null; then
  echo "127.0.0.1 localhost" | $SUDO tee -a /etc/hosts >/dev/null
fi
