#!/usr/bin/env python3
"""Save a screenshot of a running rerun viewer once what it shows has stopped changing.

Usage: viewer_shot.py URL OUT.png [--timeout S] [--interval S]

Connects to the viewer at URL (`rerun+http://127.0.0.1:PORT/proxy`) with the rerun SDK's
`ViewerClient` (the pinned `rerun-sdk` wheel), then asks it for a screenshot every INTERVAL
seconds (default 3) until two in a row are the same picture: the data has arrived and the time
cursor has stopped (a live stream leaves the viewer following its last message). OUT.png is the
last one. Prints JSON: {"shots": N, "seconds": S, "settled": true|false}. Exits 1 when the
viewer cannot be reached; an unsettled picture after TIMEOUT (default 120) is still written and
reported as "settled": false.
"""

import argparse
import json
import os
import sys
import time

from PIL import Image, ImageChops
from rerun.experimental import ViewerClient


def shoot(client, path, deadline):
    if os.path.exists(path):
        os.remove(path)
    client.save_screenshot(path)
    # The viewer writes the file on its next frame.
    while time.time() < deadline:
        if os.path.exists(path) and os.path.getsize(path) > 0:
            time.sleep(0.2)
            try:
                return Image.open(path).convert("RGB")
            except OSError:
                pass
        time.sleep(0.1)
    return None


def main():
    p = argparse.ArgumentParser()
    p.add_argument("url")
    p.add_argument("out")
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--interval", type=float, default=3.0)
    a = p.parse_args()
    start = time.time()
    deadline = start + a.timeout
    client = None
    while client is None:
        try:
            client = ViewerClient.connect(a.url)
        except Exception as e:  # the viewer is still starting
            if time.time() > deadline:
                print(f"cannot reach the viewer at {a.url}: {e}", file=sys.stderr)
                sys.exit(1)
            time.sleep(0.5)
    tmp = a.out + ".probe.png"
    previous = None
    shots = 0
    settled = False
    while time.time() < deadline:
        image = shoot(client, tmp, deadline)
        if image is None:
            break
        shots += 1
        if previous is not None and previous.size == image.size:
            if ImageChops.difference(previous, image).getbbox() is None:
                settled = True
                break
        previous = image
        time.sleep(a.interval)
    if previous is None and not os.path.exists(tmp):
        print("the viewer saved no screenshot", file=sys.stderr)
        sys.exit(1)
    os.replace(tmp, a.out)
    print(json.dumps({"shots": shots, "seconds": round(time.time() - start, 1), "settled": settled}))


if __name__ == "__main__":
    main()
