#!/usr/bin/env python3
"""Print, as JSON, a PNG's size and the share of matching pixels in each named region.

Usage: png_ink.py FILE.png NAME=X0,Y0,X1,Y1[:R,G,B,TOL|:saturated] ...

Boxes are fractions of the image's width and height (X1/Y1 exclusive), so a HiDPI screenshot
reads like a plain one. Without a colour a pixel matches when it is dark ("ink": mean of R, G, B
below 100); with one, when every channel is within TOL of it; with `saturated`, when its
channels differ by at least 60 (a coloured line or point, not grey text or a dark background). Output:
{"width": W, "height": H, "share": {NAME: share, ...}, "distinct_colours": N}. Read with
Pillow, not with flexrec's code.
"""

import json
import sys

from PIL import Image


def main():
    image = Image.open(sys.argv[1]).convert("RGB")
    width, height = image.size
    px = image.load()
    share = {}
    for spec in sys.argv[2:]:
        name, rest = spec.split("=")
        box, _, colour = rest.partition(":")
        fx0, fy0, fx1, fy1 = (float(v) for v in box.split(","))
        x0, x1 = int(fx0 * width), int(fx1 * width)
        y0, y1 = int(fy0 * height), int(fy1 * height)
        saturated = colour == "saturated"
        target = [int(v) for v in colour.split(",")] if colour and not saturated else None
        hit = total = 0
        for y in range(max(0, y0), min(height, y1), 2):
            for x in range(max(0, x0), min(width, x1), 2):
                r, g, b = px[x, y]
                total += 1
                if saturated:
                    hit += max(r, g, b) - min(r, g, b) >= 60
                elif target is None:
                    hit += (r + g + b) / 3 < 100
                else:
                    tr, tg, tb, tol = target
                    hit += abs(r - tr) <= tol and abs(g - tg) <= tol and abs(b - tb) <= tol
        share[name] = hit / total if total else 0.0
    small = image.resize((200, 125))
    colours = len({small.getpixel((x, y)) for y in range(small.height) for x in range(small.width)})
    print(json.dumps({"width": width, "height": height, "share": share, "distinct_colours": colours}))


if __name__ == "__main__":
    main()
