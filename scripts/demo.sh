#!/usr/bin/env bash
# The README's main command: installs the dependencies, builds, and runs the main job on an
# embedded default -- a synthetic drive generated on the spot from a fixed seed (no data
# needed) -- through the ROS nodelet (launch/demo.launch), printing each frame's accuracy
# against the generator's exact ground truth and its latency. Then OpenCV's DIS and DeepFlow
# run on the same drive (written to disk by sf_scenes --sequence) as the bar to beat.
# Usage: scripts/demo.sh [--skip-install] [--out DIR] [--frames N] [--size WxH] [--rviz]
set -euo pipefail
export PATH="/usr/bin:$PATH"  # Debian's ROS Python (see scripts/build.sh)
cd "$(dirname "$0")/.."
skip_install=0
out=_demo
frames=8
size=621x188
rviz=false
while [ $# -gt 0 ]; do
  case "$1" in
    --skip-install) skip_install=1 ;;
    --out) out="$2"; shift ;;
    --frames) frames="$2"; shift ;;
    --size) size="$2"; shift ;;
    --rviz) rviz=true ;;
    *) echo "demo.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done
if ! [[ "$size" =~ ^([0-9]+)x([0-9]+)$ ]]; then
  echo "demo.sh: --size must be WxH, got '$size'" >&2
  exit 2
fi
width=${BASH_REMATCH[1]}
height=${BASH_REMATCH[2]}
[ "$skip_install" -eq 1 ] || ./scripts/install_deps.sh
./scripts/build.sh
rm -rf "$out"
mkdir -p "$out"
out="$(cd "$out" && pwd)"  # absolute: ROS_HOME below must not depend on how --out was given

echo "== semantic_flow nodelet on a synthetic drive (seed 2016, $frames frames ${size})"
# A private master on a free port, so the demo never talks to a running robot's master.
port=$((11400 + RANDOM % 400))
export ROS_MASTER_URI="http://127.0.0.1:$port" ROS_IP=127.0.0.1 ROS_HOME="$out/ros"
set +u
# shellcheck disable=SC1091
source _build/devel/setup.bash
set -u
roslaunch -p "$port" semantic_flow demo.launch seed:=2016 frames:="$frames" width:="$width" \
  height:="$height" rviz:="$rviz" 2>&1 | tee "$out/demo.log" |
  grep --line-buffered -E '^(synthetic_drive|summary| +[0-9]+ | +Fl|  latency| frame )|ERROR|FATAL'
# roslaunch exits 0 even when the drive fails: its summary line says whether flows were scored.
if ! grep -Eq '^summary: [0-9]+ pairs, [1-9][0-9]* scored' "$out/demo.log"; then
  echo "demo.sh: no flow was scored; see $out/demo.log" >&2
  exit 1
fi

echo "== OpenCV on the same drive (sf_scenes --sequence writes its pairs with ground truth)"
bin=_build/bin
"$bin/sf_scenes" --seed 2016 --count "$frames" --size "$size" --sequence --out "$out/scenes" \
  >/dev/null
for m in dis deepflow; do
  "$bin/sf_baseline" --method "$m" --input "$out/scenes" --output "$out/$m" >/dev/null
  echo "-- OpenCV $m"
  "$bin/sf_eval" --gt "$out/scenes" --result "$out/$m"
done
