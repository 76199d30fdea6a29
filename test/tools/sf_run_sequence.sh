#!/usr/bin/env bash
# sf_run --sequence streams a clip's frames as the node does; its flow must equal sf_run --input
# on the same clip's pairs (the PNGs byte for byte), and bad calls must fail with a message.
# Usage: sf_run_sequence.sh BIN_DIR
set -euo pipefail
bin=$1
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$bin/sf_scenes" --seed 7 --count 3 --size 320x96 --sequence --out "$tmp/clip" > /dev/null
"$bin/sf_run" --input "$tmp/clip" --output "$tmp/pairs" --descriptor census > /dev/null
"$bin/sf_run" --sequence "$tmp/clip/sequence" --output "$tmp/stream" --descriptor census \
  > "$tmp/stream.log"
grep -q "2 frames streamed" "$tmp/stream.log"
for id in 000000 000001; do
  cmp "$tmp/pairs/${id}_10.png" "$tmp/stream/${id}_10.png"
done
# Both sources, or a clip without frames: a message and a non-zero exit.
if "$bin/sf_run" --input "$tmp/clip" --sequence "$tmp/clip/sequence" --output "$tmp/x" \
  --descriptor census 2> "$tmp/err"; then
  echo "accepted both --input and --sequence" >&2
  exit 1
fi
grep -q "exactly one of" "$tmp/err"
mkdir -p "$tmp/empty/image_2"
if "$bin/sf_run" --sequence "$tmp/empty" --output "$tmp/x" --descriptor census 2> "$tmp/err"; then
  echo "accepted a clip without frames" >&2
  exit 1
fi
grep -q "fewer than 2 PNG frames" "$tmp/err"
echo "sf_run --sequence: same flow as the pairs"
