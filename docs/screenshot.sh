#!/usr/bin/env bash
# Regenerates docs/viewer.png: records a short poke session, aligns it, replays it to an .rrd and
# lets the rerun viewer (the pinned wheel, from the virtualenv .ci/setup creates) render it under
# Xvfb with mesa's software Vulkan driver. Run from anywhere; takes about three minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-/var/tmp/flexrec-target}"
cargo build --release -p flexrec
F="$CARGO_TARGET_DIR/release/flexrec"
venv="${FLEXREC_VENV:-/var/tmp/flexrec-venv}"
work="$(mktemp -d)"
trap 'kill "${xvfb:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
"$F" session --fast --object sponge --sequences 1 --duration 3 -o "$work/s.mcap" >/dev/null
"$F" align "$work/s.mcap" -o "$work/s.aligned.mcap" >/dev/null
"$F" replay "$work/s.aligned.mcap" --rrd "$work/s.rrd" >/dev/null
Xvfb :97 -screen 0 1920x1200x24 -nolisten tcp >/dev/null 2>&1 & xvfb=$!
sleep 1
# The pointer out of the way (a hover tooltip would cover the scene).
if command -v xdotool >/dev/null; then DISPLAY=:97 xdotool mousemove 1919 1199; fi
# A fresh viewer (no remembered layout); it exits non-zero after saving (a shutdown panic of
# the pinned viewer), so only the file counts.
HOME="$work" XDG_DATA_HOME="$work/data" DISPLAY=:97 \
  "$venv/bin/rerun" --screenshot-to "$work/shot.png" --window-size 1600x1000 "$work/s.rrd" \
  >"$work/viewer.log" 2>&1 || true
test -s "$work/shot.png" || { cat "$work/viewer.log"; exit 1; }
"$venv/bin/python" - "$work/shot.png" docs/viewer.png <<'PY'
import sys
from PIL import Image
image = Image.open(sys.argv[1]).convert("RGB")
image = image.resize((image.width // 2, image.height // 2), Image.LANCZOS)
image.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save(sys.argv[2], optimize=True)
PY
echo "wrote docs/viewer.png"
