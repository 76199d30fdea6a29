#!/usr/bin/env bash
# Checks that rviz really shows semantic_flow's output, not only that a config was written:
# runs demo.launch with rviz:=true under a virtual X server (census descriptor, a small image, a
# few frames), screenshots the root window before the first flow arrives and after the last,
# and checks the second one is not blank:
#   - the four image panels (input, flow colour, confidence, overlay) each show an image: not
#     uniform (standard deviation) and not rviz's "No Image" placeholder (~95 colours); the
#     three output panels changed (> 20 % of their pixels) since the first screenshot;
#   - the 3D view shows more than its grid (the point cloud, the motion markers);
#   - the whole screen has many distinct colours (an empty rviz has ~1200);
#   - it differs from the screenshot taken before the first flow (rviz drawn, no flow yet).
# Usage: scripts/rviz_screenshot.sh OUT.png [--build DIR] [--frames N] [--size WxH]
# Exit 0 = checks passed, 1 = a check failed, 77 = a tool is missing (ctest counts it as skipped).
# The panel regions below belong to rviz/semantic_flow.rviz on a 1024x768 screen; a change of
# that layout needs them updated (the check then fails and prints what it measured).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"

out=""
build="$here/_build"
frames=5
size=414x125
inner=0
while [ $# -gt 0 ]; do
  case "$1" in
    --build) build="$2"; shift ;;
    --frames) frames="$2"; shift ;;
    --size) size="$2"; shift ;;
    --inner) inner=1 ;;
    -*) echo "rviz_screenshot: unknown option '$1'" >&2; exit 2 ;;
    *) out="$1" ;;
  esac
  shift
done
[ -n "$out" ] || { echo "usage: $0 OUT.png [--build DIR] [--frames N] [--size WxH]" >&2; exit 2; }
[[ "$size" =~ ^([0-9]+)x([0-9]+)$ ]] || { echo "rviz_screenshot: --size WxH" >&2; exit 2; }
width="${BASH_REMATCH[1]}"
height="${BASH_REMATCH[2]}"
out="$(realpath -m "$out")"

# ImageMagick's own binaries (a /usr/local/bin/convert may be something else).
convert=/usr/bin/convert
compare=/usr/bin/compare
for tool in xvfb-run xwininfo rviz roslaunch import "$convert" "$compare"; do
  if ! command -v "$tool" >/dev/null; then
    echo "rviz_screenshot: SKIP: '$tool' not found (scripts/install_deps.sh installs it)"
    exit 77
  fi
done
if [ ! -f "$build/devel/setup.bash" ]; then
  echo "rviz_screenshot: no $build/devel/setup.bash: build first (scripts/build.sh)" >&2
  exit 2
fi

if [ "$inner" -eq 0 ]; then
  # Software GL: no GPU under Xvfb. -a picks a free display number.
  export LIBGL_ALWAYS_SOFTWARE=1
  exec xvfb-run -a -s "-screen 0 1024x768x24 -nolisten tcp" \
    "$0" "$out" --build "$build" --frames "$frames" --size "$size" --inner
fi

# ---- inside the virtual X server
export PATH="/usr/bin:$PATH"  # Debian's python3 for ROS's tools, not a pyenv one (see the notes)
set +u  # catkin's setup scripts read unset variables
# shellcheck disable=SC1091
source "$build/devel/setup.bash"
set -u
work="$(mktemp -d)"
# A private master on a free port, so a running roscore (or another test) is not disturbed.
port=""
for _ in $(seq 50); do
  p=$((20000 + RANDOM % 20000))
  if ! (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then port=$p; break; fi
done
[ -n "$port" ] || { echo "rviz_screenshot: no free port" >&2; exit 1; }
export ROS_MASTER_URI="http://127.0.0.1:$port" ROS_IP=127.0.0.1 ROS_HOME="$work/ros"
log="$work/demo.log"
launch_pid=""
stop_launch() {
  if [ -n "$launch_pid" ] && kill -0 "$launch_pid" 2>/dev/null; then
    kill -INT "$launch_pid" 2>/dev/null || true
    for _ in $(seq 30); do kill -0 "$launch_pid" 2>/dev/null || break; sleep 0.5; done
    kill -KILL "$launch_pid" 2>/dev/null || true
  fi
  launch_pid=""
}
cleanup() {
  stop_launch
  rm -rf "$work"
}
trap cleanup EXIT

# Waits until the demo's output has a line matching $1 (timeout $2 s).
wait_for_line() {
  local t=0
  until grep -q -- "$1" "$log"; do
    if ! kill -0 "$launch_pid" 2>/dev/null; then
      echo "rviz_screenshot: the demo ended before '$1':" >&2; tail -30 "$log" >&2; return 1
    fi
    if [ "$t" -ge "$(($2 * 2))" ]; then
      echo "rviz_screenshot: no '$1' within $2 s:" >&2; tail -30 "$log" >&2; return 1
    fi
    sleep 0.5; t=$((t + 1))
  done
}
rviz_died() { grep -q '\[rviz-[0-9]*\] process has died' "$log"; }
# rviz's main window is titled after its config; the splash screen is not.
main_window_shown() {
  xwininfo -root -tree 2>/dev/null | grep -q '"semantic_flow.rviz - RViz": .* 1024x768+0+0'
}
region() { "$convert" "$1" -crop "$2" +repage -format "$3" info:; }
flow_panel="430x90+0+203"  # rviz/semantic_flow.rviz's flow colour panel at 1024x768

before="${out%.png}_before.png"
# One run of the demo with both screenshots. 0: taken; 1: failed; 3: rviz crashed before the
# second one; 4: rviz had not drawn its main window when the first flow came. rviz 1.14 under
# Xvfb and software GL died at start-up in 4 of ~15 runs (a segfault, heap corruption as the
# first frame came in), before the drive waited a moment after rviz subscribed
# (~viewer_settle); none in 6 runs since, then twice in a row in one clean-clone CI
# (2026-12-15: "free(): invalid next size" and a segfault inside rviz, nothing of ours on the
# stack). Three retries stay as a backstop; the screenshots' checks below are unchanged.
shoot() {
  # linger keeps rviz up after the drive's summary, for the second screenshot.
  roslaunch -p "$port" semantic_flow demo.launch rviz:=true descriptor:=census \
    width:="$width" height:="$height" frames:="$frames" linger:=20 >"$log" 2>&1 &
  launch_pid=$!
  # The drive prints its table header once the nodelet and rviz have subscribed, right before
  # its first frame: nothing has flowed yet.
  if ! wait_for_line " frame   Fl-bg" 120; then rviz_died && return 3; return 1; fi
  # rviz may not have drawn its main window yet: shoot again until it has, as long as no flow
  # has arrived (a line of the drive's table). Its splash screen has as many colours as an
  # empty main window (~1200), so "drawn" means: the main window is mapped and the flow
  # panel shows its "No Image" placeholder (not uniform).
  local drawn=0
  for _ in $(seq 60); do
    import -window root "$work/shot.png"
    if grep -Eq '^ *[0-9]+ ' "$log"; then break; fi
    if main_window_shown && [ "$(awk -v s="$(region "$work/shot.png" "$flow_panel" \
      '%[fx:standard_deviation]')" 'BEGIN { print (s > 0.03) }')" -eq 1 ]; then
      cp "$work/shot.png" "$before"
      drawn=1
      break
    fi
    sleep 0.5
  done
  if [ "$drawn" -eq 0 ]; then
    # Seen once in a clean-clone CI (2026-12-15): rviz stayed on its splash screen through
    # the whole drive, our messages never drawn. That is rviz starting up, not our output.
    echo "rviz_screenshot: rviz had not drawn its main window when the first flow came" >&2
    rviz_died && return 3
    return 4
  fi
  if ! wait_for_line "^summary:" 180; then rviz_died && return 3; return 1; fi
  sleep 3  # rviz draws the last messages (10 fps)
  rviz_died && return 3
  import -window root "$out"
  grep -E "^ *[0-9]+ |^summary|^  (Fl|latency)" "$log" || true
  return 0
}

status=0
for attempt in 1 2 3 4; do
  status=0
  shoot || status=$?
  stop_launch
  if [ "$status" -eq 4 ]; then
    echo "rviz_screenshot: rviz was still starting when the flow came (attempt $attempt)"
    continue
  fi
  [ "$status" -eq 3 ] || break
  echo "rviz_screenshot: rviz crashed (attempt $attempt):"
  grep -B2 '\[rviz-[0-9]*\] process has died' "$log" | head -5
done
[ "$status" -eq 0 ] || { echo "rviz_screenshot: FAILED: no screenshots"; exit 1; }

# ---- checks
fail=0
check() {  # check NAME VALUE OP LIMIT
  if awk -v v="$2" -v l="$4" "BEGIN { exit !(v $3 l) }"; then
    printf '  ok    %-40s %s (%s %s)\n' "$1" "$2" "$3" "$4"
  else
    printf '  FAIL  %-40s %s (want %s %s)\n' "$1" "$2" "$3" "$4"
    fail=1
  fi
}
echo "rviz_screenshot: $out"
# name:geometry of each image panel of rviz/semantic_flow.rviz at 1024x768.
for panel in "input image:430x90+0+85" "flow colour:$flow_panel" "confidence:430x90+0+322" \
  "instances and epipoles:430x90+0+440"; do
  name="${panel%%:*}"
  geom="${panel#*:}"
  check "$name panel: standard deviation" "$(region "$out" "$geom" '%[fx:standard_deviation]')" '>' 0.03
  check "$name panel: colours" "$(region "$out" "$geom" '%k')" '>' 120
  if [ "$name" != "input image" ]; then
    # The output panels showed rviz's "No Image" before the first flow: most pixels change.
    "$convert" "$before" -crop "$geom" +repage "$work/a.png"
    "$convert" "$out" -crop "$geom" +repage "$work/b.png"
    changed="$("$compare" -metric AE -fuzz 10% "$work/a.png" "$work/b.png" null: 2>&1 || true)"
    check "$name panel: pixels changed since before" "$changed" '>' $((430 * 90 / 5))
  fi
done
# The 3D view (points, markers): an empty one shows the grid only (~12 colours).
check "3D view: colours" "$(region "$out" 550x670+455+65 '%k')" '>' 200
check "screen: colours" "$("$convert" "$out" -format '%k' info:)" '>' 3000
check "screen before the first flow: colours" "$("$convert" "$before" -format '%k' info:)" '>' 500
# Pixels that changed by more than 10 % since the first screenshot.
changed="$("$compare" -metric AE -fuzz 10% "$before" "$out" null: 2>&1 || true)"
check "screen: pixels changed since before the flow" "$changed" '>' $((1024 * 768 / 50))
summary_line="$(grep "^summary:" "$log")"
scored="$(sed -E 's/^summary: [0-9]+ pairs, ([0-9]+) scored.*/\1/' <<<"$summary_line")"
check "drive: pairs scored" "$scored" '>' 0
if [ "$fail" -ne 0 ]; then
  echo "rviz_screenshot: FAILED (screenshots: $before, $out); the demo's output:"
  tail -40 "$log"
  exit 1
fi
echo "rviz_screenshot: passed"
