"""A Foxglove WebSocket client (protocol `foxglove.sdk.v1`, the one Foxglove's SDK serves), not
flexrec's: it connects to a live view, subscribes, and decodes what it is sent with the schemas
the server advertised (ROS 2 `ros2msg` text through rosbags, JSON as JSON).

Modes:
  decode URL --topic T ... [--latched T ...] [--timeout S]
      subscribes to every T and latched L; waits until each T has sent a message and each L has
      sent its message, decodes them, prints one line `decoded {json}` and then holds the
      connection until standard input closes. Exit 1 (with the reason) on a timeout.
  hold URL
      subscribes to every channel, reads and discards until standard input closes.
  garbage URL
      sends text that is not JSON, a JSON operation that does not exist, a subscription to a
      channel that does not exist, a binary frame of junk, then a raw TCP connection of junk
      without a handshake; prints `garbage sent` and what the server answered.
  stall URL
      subscribes to every channel, then never reads again (a tiny receive buffer), until
      standard input closes.
"""

import argparse
import json
import os
import socket
import struct
import sys
import threading
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from check_mcap import rosbags_store  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


def open_ws(url, sock=None, max_queue=64):
    return connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=30,
                   max_queue=max_queue, sock=sock, compression=None)


def read_advertised(ws, want, deadline):
    """Reads JSON operations until an advertisement has come and every topic in `want` (every
    channel, for None) is advertised; returns ({topic: channel}, serverInfo)."""
    channels = {}
    info = None
    advertised = False
    while not (advertised and (want is None or all(t in channels for t in want))):
        left = deadline - time.monotonic()
        if left <= 0:
            missing = sorted(t for t in (want or []) if t not in channels)
            raise SystemExit(f"timeout: never advertised: {missing}; advertised: {sorted(channels)}")
        try:
            msg = ws.recv(timeout=left)
        except TimeoutError:
            continue
        if isinstance(msg, bytes):
            continue
        op = json.loads(msg)
        if op.get("op") == "serverInfo":
            info = op
        elif op.get("op") == "advertise":
            advertised = True
            for ch in op["channels"]:
                channels[ch["topic"]] = ch
    return channels, info


def subscribe(ws, channels):
    subs = {}
    ops = []
    for k, ch in enumerate(channels, start=1):
        subs[k] = ch
        ops.append({"id": k, "channelId": ch["id"]})
    ws.send(json.dumps({"op": "subscribe", "subscriptions": ops}))
    return subs


def summarize(type_name, m):
    """What the test checks of a decoded message."""
    if type_name == "sensor_msgs/msg/Image":
        return {"width": int(m.width), "height": int(m.height), "encoding": m.encoding,
                "step": int(m.step), "data_len": len(m.data), "frame_id": m.header.frame_id,
                "stamp_ns": int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)}
    if type_name == "sensor_msgs/msg/CompressedImage":
        data = bytes(m.data)
        return {"format": m.format, "data_len": len(data), "jpeg_soi": data[:2] == b"\xff\xd8",
                "jpeg_eoi": data[-2:] == b"\xff\xd9"}
    if type_name == "geometry_msgs/msg/WrenchStamped":
        f, t = m.wrench.force, m.wrench.torque
        return {"force": [float(f.x), float(f.y), float(f.z)],
                "torque": [float(t.x), float(t.y), float(t.z)], "frame_id": m.header.frame_id}
    if type_name == "tf2_msgs/msg/TFMessage":
        return {"transforms": len(m.transforms),
                "child_frames": sorted(t.child_frame_id for t in m.transforms)}
    return {"type": type_name}


def decode_mode(args):
    deadline = time.monotonic() + args.timeout
    ws = open_ws(args.url)
    want = list(args.topic) + list(args.latched)
    channels, info = read_advertised(ws, want, deadline)
    schemas = {ch["schemaName"]: ch["schema"] for ch in channels.values()
               if ch.get("schemaEncoding") == "ros2msg"}
    store = rosbags_store(schemas)
    subs = subscribe(ws, [channels[t] for t in want])
    got = {}
    first_message_s = {}
    started = time.monotonic()
    while not all(t in got for t in want):
        left = deadline - time.monotonic()
        if left <= 0:
            missing = sorted(t for t in want if t not in got)
            raise SystemExit(f"timeout: no message on {missing} within {args.timeout} s")
        try:
            msg = ws.recv(timeout=left)
        except TimeoutError:
            continue
        if not isinstance(msg, bytes):
            op = json.loads(msg)
            if op.get("op") == "status" and op.get("level", 0) >= 2:
                raise SystemExit(f"server error: {op}")
            continue
        if msg[0] != MESSAGE_DATA:
            continue
        sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
        payload = msg[13:]
        ch = subs[sub_id]
        topic = ch["topic"]
        if topic in got:
            continue
        entry = {"schema_name": ch["schemaName"], "schema_encoding": ch.get("schemaEncoding"),
                 "encoding": ch["encoding"], "log_time_ns": log_time, "bytes": len(payload)}
        if ch["encoding"] == "cdr":
            m = store.deserialize_cdr(payload, ch["schemaName"])
            entry["message"] = summarize(ch["schemaName"], m)
        elif ch["encoding"] == "json":
            entry["message"] = json.loads(payload)
        got[topic] = entry
        first_message_s[topic] = round(time.monotonic() - started, 3)
    result = {"server": info.get("name") if info else None, "topics": got,
              "first_message_s": first_message_s, "advertised": sorted(channels)}
    print("decoded " + json.dumps(result), flush=True)
    sys.stdin.read()
    ws.close()


def hold_mode(args):
    deadline = time.monotonic() + args.timeout
    ws = open_ws(args.url)
    channels, _ = read_advertised(ws, None, deadline)
    subscribe(ws, list(channels.values()))
    print(f"holding {len(channels)} channels", flush=True)
    stop = threading.Event()

    def drain():
        try:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.2)
                except TimeoutError:
                    pass
        except ConnectionClosed:
            pass

    t = threading.Thread(target=drain, daemon=True)
    t.start()
    sys.stdin.read()
    stop.set()
    t.join(5)
    ws.close()


def garbage_mode(args):
    deadline = time.monotonic() + args.timeout
    ws = open_ws(args.url)
    read_advertised(ws, None, deadline)
    answers = []
    try:
        ws.send("this is not JSON {")
        ws.send(json.dumps({"op": "launchMissiles"}))
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 987654321}]}))
        ws.send(json.dumps({"op": "subscribe", "subscriptions": "nope"}))
        ws.send(b"\x07" + os.urandom(4096))
        end = time.monotonic() + 2
        while time.monotonic() < end:
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                answers.append(json.loads(msg).get("op"))
        ws.close()
    except ConnectionClosed as e:
        answers.append(f"closed: {e}")
    host, port = args.url.removeprefix("ws://").rstrip("/").rsplit(":", 1)
    raw = socket.create_connection((host, int(port)), timeout=10)
    raw.sendall(os.urandom(65536))
    raw.settimeout(5)
    try:
        reply = raw.recv(256)
    except (TimeoutError, ConnectionError):
        reply = b""
    raw.close()
    print("garbage sent " + json.dumps({"answers": answers,
                                        "raw_reply": reply[:40].decode("latin-1")}), flush=True)


def stall_mode(args):
    deadline = time.monotonic() + args.timeout
    host, port = args.url.removeprefix("ws://").rstrip("/").rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    ws = open_ws(args.url, sock=sock, max_queue=1)
    channels, _ = read_advertised(ws, None, deadline)
    subscribe(ws, list(channels.values()))
    print(f"stalling on {len(channels)} channels", flush=True)
    # From here on nothing is read: the library's one-message queue fills, then the socket.
    sys.stdin.read()
    sock.close()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["decode", "hold", "garbage", "stall"])
    p.add_argument("url")
    p.add_argument("--topic", action="append", default=[])
    p.add_argument("--latched", action="append", default=[])
    p.add_argument("--timeout", type=float, default=60.0)
    args = p.parse_args()
    {"decode": decode_mode, "hold": hold_mode, "garbage": garbage_mode, "stall": stall_mode}[args.mode](args)


if __name__ == "__main__":
    main()
