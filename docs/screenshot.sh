#!/usr/bin/env bash
# Regenerates docs/viewer.png: records a short poke session, aligns it, replays it live and
# streams it into the rerun viewer (the pinned wheel, from the virtualenv .ci/setup creates),
# rendering under Xvfb with mesa's software Vulkan driver. Run from anywhere; takes about three
# minutes after the build. The binary is README command 1's: cargo's `target/` of the workspace,
# or $CARGO_TARGET_DIR when it is set (as the README's `F=${CARGO_TARGET_DIR:-target}/release/flexrec`).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p flexrec
F="$(realpath "${CARGO_TARGET_DIR:-target}")/release/flexrec"
venv="${FLEXREC_VENV:-/var/tmp/flexrec-venv}"
work="$(mktemp -d)"
trap 'kill "${xvfb:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
"$F" session --fast --object sponge --sequences 1 --duration 3 -o "$work/s.mcap" >/dev/null
"$F" align "$work/s.mcap" -o "$work/s.aligned.mcap" >/dev/null
Xvfb :97 -screen 0 1920x1200x24 -nolisten tcp >/dev/null 2>&1 & xvfb=$!
sleep 1
# A fresh viewer (no remembered layout), fed live by `replay --connect`; the picture is taken
# through the viewer's own screenshot API once everything has arrived and it stops changing.
port=9897
HOME="$work" XDG_DATA_HOME="$work/data" XDG_CONFIG_HOME="$work/config" DISPLAY=:97 \
  "$venv/bin/rerun" --port "$port" --window-size 1600x1000 >"$work/viewer.log" 2>&1 & viewer=$!
trap 'kill "${viewer:-0}" "${xvfb:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
url="rerun+http://127.0.0.1:$port/proxy"
"$venv/bin/python" tests/python/viewer_shot.py "$url" "$work/ready.png" --timeout 60 --interval 1 >/dev/null
# The pointer outside the viewer's window, now that it is open (a hover tooltip would cover
# a view).
if command -v xdotool >/dev/null; then DISPLAY=:97 xdotool mousemove 1919 1199; fi
"$F" replay "$work/s.aligned.mcap" --connect "$url" >/dev/null
"$venv/bin/python" tests/python/viewer_shot.py "$url" "$work/shot.png" || { cat "$work/viewer.log"; exit 1; }
"$venv/bin/python" - "$work/shot.png" docs/viewer.png <<'PY'
import sys
from PIL import Image
image = Image.open(sys.argv[1]).convert("RGB")
image.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save(sys.argv[2], optimize=True)
PY
echo "wrote docs/viewer.png"
