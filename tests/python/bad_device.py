"""A device of a flexrec session that sends what the writer must refuse: payloads that are not
messages of the topic's type, a sequence number that goes back, a publisher of a bus node that
is not the declared device, and a topic nobody declared. It also tries to join as a device the
session does not declare. Prints one JSON line of what it sent.

Usage: bad_device.py DEVICE TOPIC (the session is the one running that declares DEVICE).
"""

import json
import sys

from flexrec_device import Device, DeviceError
from flexrec_device._bus import BusPublisher, create_node

name, topic = sys.argv[1], sys.argv[2]
sent = {"valid": [], "malformed": [], "out_of_order": [], "impostor": 0}

try:
    Device(name="no-such-device", wait_s=30)
    sent["unknown_name_refused"] = ""
except DeviceError as e:
    sent["unknown_name_refused"] = str(e)

with Device(name=name) as device:
    pub = device.publisher(topic)
    device.start()
    def good(k):
        return pub.type(header=device.header(device.ltc_ns(), "bad_device"), point=pub_point(k))

    types = device.typestore.types
    Point = types["geometry_msgs/msg/Point"]

    def pub_point(k):
        return Point(x=float(k), y=0.0, z=0.0)

    for k in range(10):
        sent["valid"].append(pub.publish(good(k)))
    for junk in (b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00\xff\xff\xff\x7f", b"not cdr at all"):
        sent["malformed"].append(pub.publish_cdr(junk))
    # The sequence goes back: 3 was sent already.
    pub.seq = 3
    sent["out_of_order"].append(pub.publish(good(3)))
    pub.seq = 20
    for k in range(20, 25):
        sent["valid"].append(pub.publish(good(k)))
    # Another bus node on the same topic: while it is connected, the topic's samples are
    # refused. And a topic nobody declared, on the device's own node: never recorded. Both stay
    # until the session's end, through several of the writer's checks.
    impostor_node = create_node(device.domain, "impostor")
    entry = next(t for t in device.entry["topics"] if t["topic"] == topic)
    impostor = BusPublisher(impostor_node, entry)
    undeclared = BusPublisher(
        device.node, dict(entry, topic="/bad/undeclared", service="flexrec/bad/undeclared")
    )
    payload = pub.serialize(good(99))
    k = 100
    for _, due in device.ticks(100.0):
        impostor.send(payload, due, None, k)
        undeclared.send(payload, due, None, k)
        sent["impostor"] += 1
        k += 1
    impostor.close()
    undeclared.close()
    del impostor, impostor_node
print(json.dumps(sent), flush=True)
