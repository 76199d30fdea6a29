#!/usr/bin/env bash
# The README's main command: installs the dependencies, builds, and runs the main job on an
# embedded default -- a synthetic drive generated on the spot from a fixed seed (no data
# needed) -- then scores the flow against the generator's exact ground truth.
# Usage: scripts/demo.sh [--skip-install] [--out DIR] [--count N]
set -euo pipefail
cd "$(dirname "$0")/.."
skip_install=0
out=_demo
count=4
while [ $# -gt 0 ]; do
  case "$1" in
    --skip-install) skip_install=1 ;;
    --out) out="$2"; shift ;;
    --count) count="$2"; shift ;;
    *) echo "demo.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done
[ "$skip_install" -eq 1 ] || ./scripts/install_deps.sh
./scripts/build.sh
bin=_build/bin
rm -rf "$out"
"$bin/sf_scenes" --seed 2016 --count "$count" --out "$out/scenes"
# Half resolution keeps the demo to a few minutes on a 2-core machine (see README, Figures).
"$bin/sf_run" --input "$out/scenes" --output "$out/semantic_flow" --scale 0.5
echo "== semantic_flow (per-frame accuracy: sf_eval --per-image)"
"$bin/sf_eval" --gt "$out/scenes" --result "$out/semantic_flow" --per-image
for m in dis deepflow; do
  "$bin/sf_baseline" --method "$m" --input "$out/scenes" --output "$out/$m"
  echo "== OpenCV $m"; "$bin/sf_eval" --gt "$out/scenes" --result "$out/$m"
done
