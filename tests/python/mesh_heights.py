#!/usr/bin/env python3
"""Print, as JSON, the lowest vertex height of every mesh on a topic of a flexrec MCAP file.

Usage: mesh_heights.py FILE.mcap [TOPIC]   (TOPIC defaults to /mvs/mesh)

Decoded with `mcap` + `mcap-ros2-support` from the schema stored in the file. Output:
  {"topic": ..., "count": N, "log_time_ns": [...], "lowest_z_m": [...], "median_interval_ms": x}
"""

import json
import statistics
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main():
    path = sys.argv[1]
    topic = sys.argv[2] if len(sys.argv) > 2 else "/mvs/mesh"
    times, lowest = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, message, mesh in reader.iter_decoded_messages(topics=[topic]):
            times.append(message.log_time)
            lowest.append(min(v.z for v in mesh.vertices))
    order = sorted(range(len(times)), key=lambda i: times[i])
    times = [times[i] for i in order]
    lowest = [lowest[i] for i in order]
    intervals = [(b - a) / 1e6 for a, b in zip(times, times[1:])]
    print(
        json.dumps(
            {
                "topic": topic,
                "count": len(times),
                "log_time_ns": times,
                "lowest_z_m": lowest,
                "median_interval_ms": statistics.median(intervals) if intervals else None,
            }
        )
    )


if __name__ == "__main__":
    main()
