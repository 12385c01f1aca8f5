#!/usr/bin/env bash
# Regenerates replay/recon/models/robot-replay.png: a poke session of a training object recorded
# with a seed no training place used, aligned, then replayed into the rerun viewer (the pinned
# wheel from the virtualenv .ci/setup creates, under Xvfb with mesa's software Vulkan driver) with
# `--plugin recon` up to the frame of the deepest press: the shipped robot model's mesh, coloured
# by each vertex's distance to the ground truth, beside the ground truth in the scene. Run from
# anywhere; about three minutes after the build. The binary is README command 1's (cargo's
# `target/`, or $CARGO_TARGET_DIR). OBJECT and SEED override the session's.
set -euo pipefail
cd "$(dirname "$0")/../../.."
cargo build --release -p flexrec
F="$(realpath "${CARGO_TARGET_DIR:-target}")/release/flexrec"
venv="${FLEXREC_VENV:-/var/tmp/flexrec-venv}"
object="${OBJECT:-plush_turtle}"
seed="${SEED:-41}"
work="$(mktemp -d)"
trap 'kill "${xvfb:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
"$F" session --fast --object "$object" --seed "$seed" --sequences 1 --duration 3 -o "$work/s.mcap" >/dev/null
"$F" align "$work/s.mcap" -o "$work/s.aligned.mcap" >/dev/null
# The deepest press: the log time of the largest contact normal force, in seconds after the
# file's first message (`replay --end`'s form).
end_s="$("$venv/bin/python" - "$work/s.aligned.mcap" <<'PY'
import sys
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    first = reader.get_summary().statistics.message_start_time
    best = max(
        (m.decoded_message.normal_force_n, m.message.log_time)
        for m in reader.iter_decoded_messages(topics=["/robot/contact"])
    )
print(f"{(best[1] - first) / 1e9 + 0.05:.3f}")
PY
)"
echo "deepest press at $end_s s"
Xvfb :96 -screen 0 1920x1200x24 -nolisten tcp >/dev/null 2>&1 & xvfb=$!
sleep 1
port=9896
HOME="$work" XDG_DATA_HOME="$work/data" XDG_CONFIG_HOME="$work/config" DISPLAY=:96 \
  "$venv/bin/rerun" --port "$port" --window-size 1600x1000 >"$work/viewer.log" 2>&1 & viewer=$!
trap 'kill "${viewer:-0}" "${xvfb:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
url="rerun+http://127.0.0.1:$port/proxy"
"$venv/bin/python" tests/python/viewer_shot.py "$url" "$work/ready.png" --timeout 60 --interval 1 >/dev/null
if command -v xdotool >/dev/null; then DISPLAY=:96 xdotool mousemove 1919 1199; fi
"$F" replay "$work/s.aligned.mcap" --plugin recon --end "$end_s" --connect "$url"
"$venv/bin/python" tests/python/viewer_shot.py "$url" "$work/shot.png" || { cat "$work/viewer.log"; exit 1; }
"$venv/bin/python" - "$work/shot.png" replay/recon/models/robot-replay.png <<'PY'
import sys
from PIL import Image
image = Image.open(sys.argv[1]).convert("RGB")
image.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save(sys.argv[2], optimize=True)
PY
echo "wrote replay/recon/models/robot-replay.png"
