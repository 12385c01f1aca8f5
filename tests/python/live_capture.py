"""A live sound card's capture, played from a WAV file: writes the file's samples to standard
output as raw signed 16-bit little-endian interleaved frames at the file's real-time pace,
starting at a given host instant, as `arecord -t raw -f S16_LE` would from a card hearing it.
For `flexrec screen --ltc-input-command` in the tests.

Usage: live_capture.py FILE.wav START_UNIX_NS RATE CHANNELS [LTC_CHANNEL]

The file's first channel goes to LTC_CHANNEL (default 0) of CHANNELS; the others are silent.
"""

import struct
import sys
import time
import wave

BLOCK_FRAMES = 240  # 5 ms at 48 kHz: the period a sound card would deliver


def main() -> None:
    path, start_ns, rate, channels = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    ltc_channel = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    if not 0 <= ltc_channel < channels:
        sys.exit(f"channel {ltc_channel} of {channels}")
    with wave.open(path, "rb") as w:
        if w.getframerate() != rate:
            sys.exit(f"{path}: {w.getframerate()} Hz, but {rate} Hz was asked")
        width, file_channels = w.getsampwidth(), w.getnchannels()
        raw = w.readframes(w.getnframes())
    if width == 2:
        samples = list(struct.unpack(f"<{len(raw) // 2}h", raw))
    elif width == 1:
        samples = [(b - 128) << 8 for b in raw]
    else:
        sys.exit(f"{path}: {8 * width}-bit samples are not played")
    frames = len(samples) // file_channels
    out = sys.stdout.buffer
    while time.time_ns() < start_ns:
        time.sleep(0.001)
    for first in range(0, frames, BLOCK_FRAMES):
        last = min(first + BLOCK_FRAMES, frames)
        # A card delivers a period once its last sample was heard.
        due_ns = start_ns + round(last / rate * 1e9)
        while time.time_ns() < due_ns:
            time.sleep(max(0.0, (due_ns - time.time_ns()) / 1e9 - 0.0005))
        block = bytearray()
        for k in range(first, last):
            frame = [0] * channels
            frame[ltc_channel] = samples[k * file_channels]
            block += struct.pack(f"<{channels}h", *frame)
        try:
            out.write(block)
            out.flush()
        except BrokenPipeError:
            return


if __name__ == "__main__":
    main()
