"""Reads the topics of a lab's own devices in a flexrec recording with two outside readers
(`mcap` + `mcap-ros2-support`, and `rosbags`) and prints one JSON object per topic: the message
count each reader decoded, the MCAP sequence numbers (first, last, whether they run without a
gap from 0), whether header.stamp equals log_time, and a summary of the values.

Usage: check_devices.py FILE TOPIC...
"""

import json
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

path, topics = sys.argv[1], sys.argv[2:]
out = {t: {"mcap_count": 0, "rosbags_count": 0, "sequences": [], "stamp_is_log_time": True} for t in topics}

with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, msg in reader.iter_decoded_messages(topics=topics):
        o = out[channel.topic]
        o["mcap_count"] += 1
        o["sequences"].append(message.sequence)
        o["type"] = schema.name
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp != message.log_time:
            o["stamp_is_log_time"] = False
        if schema.name == "sensor_msgs/msg/Image":
            o["image"] = [msg.width, msg.height, msg.encoding, len(msg.data)]
        if schema.name == "geometry_msgs/msg/WrenchStamped":
            o["last_force_z"] = msg.wrench.force.z

with AnyReader([Path(path)]) as r:
    cons = [c for c in r.connections if c.topic in topics]
    for c, _t, raw in r.messages(connections=cons):
        r.deserialize(raw, c.msgtype)
        out[c.topic]["rosbags_count"] += 1

for t, o in out.items():
    seqs = o["sequences"]
    o["sequences"] = seqs
    o["first_seq"] = seqs[0] if seqs else None
    o["last_seq"] = seqs[-1] if seqs else None
    o["gapless_from_0"] = seqs == list(range(len(seqs)))
print(json.dumps(out))
