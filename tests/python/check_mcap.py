#!/usr/bin/env python3
"""Check a flexrec MCAP file with readers flexrec did not write.

Usage: check_mcap.py FILE.mcap EXPECTED.jsonl
       check_mcap.py FILE.mcap            (decode every message; print counts per topic as JSON)

EXPECTED.jsonl holds one JSON object per message, in file order:
  {"topic": ..., "type": ..., "sequence": ..., "log_time": ..., "publish_time": ..., "msg": {...}}
where "msg" is the message as flexrec meant it (its Rust value, before encoding), with uint8[]
fields longer than 32 bytes replaced by "sha256:<hex>".

Every message is decoded twice, by `mcap` + `mcap-ros2-support` and by `rosbags` (types parsed
from the schema text stored in the file), and compared field by field with EXPECTED. Exits 1 and
names the topic, message and field of the first mismatches.
"""

import hashlib
import json
import math
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

RULE = "=" * 80


def normalize_bytes(value):
    data = bytes(value)
    if len(data) > 32:
        return "sha256:" + hashlib.sha256(data).hexdigest()
    return list(data)


def compare(expected, actual, path, errors):
    if len(errors) > 20:
        return
    if isinstance(expected, dict):
        for key, exp in expected.items():
            if not hasattr(actual, key):
                errors.append(f"{path}.{key}: missing in decoded message")
                continue
            compare(exp, getattr(actual, key), f"{path}.{key}", errors)
        return
    if isinstance(expected, str) and expected.startswith("sha256:"):
        got = normalize_bytes(actual)
        if got != expected:
            errors.append(f"{path}: bytes differ ({len(bytes(actual))} bytes, {got[:20]}... != {expected[:20]}...)")
        return
    if isinstance(expected, list):
        if isinstance(actual, (bytes, bytearray)) or type(actual).__name__ == "ndarray" and getattr(actual, "dtype", None) is not None and str(actual.dtype) == "uint8":
            actual = list(bytes(actual))
        actual = list(actual)
        if len(actual) != len(expected):
            errors.append(f"{path}: length {len(actual)} != expected {len(expected)}")
            return
        for i, (e, a) in enumerate(zip(expected, actual)):
            compare(e, a, f"{path}[{i}]", errors)
        return
    if isinstance(expected, bool):
        if bool(actual) != expected or not isinstance(actual, (bool, int)) and type(actual).__name__ != "bool_":
            errors.append(f"{path}: {actual!r} != expected {expected!r}")
        return
    if isinstance(expected, float) or isinstance(actual, float):
        a = float(actual)
        if not (a == float(expected) or (math.isnan(a) and math.isnan(float(expected)))):
            errors.append(f"{path}: {actual!r} != expected {expected!r}")
        return
    if actual != expected:
        errors.append(f"{path}: {actual!r} != expected {expected!r}")


def rosbags_store(schemas):
    store = get_typestore(Stores.EMPTY)
    types = {}
    for name, text in schemas.items():
        parts = text.split(RULE + "\n")
        types.update(get_types_from_msg(parts[0], name))
        for part in parts[1:]:
            header, _, body = part.partition("\n")
            assert header.startswith("MSG: "), f"schema {name}: dependency block starts with {header!r}"
            dep = header[5:].strip()
            pkg, _, ty = dep.partition("/")
            types.update(get_types_from_msg(body, f"{pkg}/msg/{ty}"))
    store.register(types)
    return store


def decode_all(path):
    """Decodes every message with both readers; prints {"mcap_ros2": {...}, "rosbags": {...}}."""
    counts = {"mcap_ros2": {}, "rosbags": {}}
    errors = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name: s.data.decode() for s in summary.schemas.values()}
        store = rosbags_store(schemas)
        factory = DecoderFactory()
        decoders = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in decoders:
                decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
            for name, decode in (("mcap_ros2", lambda d: decoders[schema.id](d)),
                                 ("rosbags", lambda d: store.deserialize_cdr(d, schema.name))):
                try:
                    decode(message.data)
                    counts[name][channel.topic] = counts[name].get(channel.topic, 0) + 1
                except Exception as e:
                    if len(errors) < 20:
                        errors.append(f"{name} {channel.topic}#{message.sequence}: {e}")
    counts["errors"] = errors
    print(json.dumps(counts, sort_keys=True))
    sys.exit(1 if errors else 0)


def main():
    if len(sys.argv) == 2:
        decode_all(sys.argv[1])
        return
    path, expected_path = sys.argv[1], sys.argv[2]
    with open(expected_path) as f:
        expected = [json.loads(line) for line in f if line.strip()]
    errors = []

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            errors.append(f"profile {header.profile!r} != 'ros2'")
        summary = reader.get_summary()
        if summary is None:
            errors.append("no summary section")
        schemas = {}
        for schema in summary.schemas.values():
            if schema.encoding != "ros2msg":
                errors.append(f"schema {schema.name}: encoding {schema.encoding!r} != 'ros2msg'")
            schemas[schema.name] = schema.data.decode()
        for channel in summary.channels.values():
            if channel.message_encoding != "cdr":
                errors.append(f"{channel.topic}: message encoding {channel.message_encoding!r}")
            if "offered_qos_profiles" not in channel.metadata:
                errors.append(f"{channel.topic}: no offered_qos_profiles metadata")
        count = 0
        factory = DecoderFactory()
        decoders = {}
        for i, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
            if i >= len(expected):
                errors.append(f"more messages in the file than expected ({len(expected)})")
                break
            exp = expected[i]
            where = f"mcap-ros2 {channel.topic}#{message.sequence}"
            if (channel.topic, schema.name, message.sequence, message.log_time, message.publish_time) != (
                exp["topic"], exp["type"], exp["sequence"], exp["log_time"], exp["publish_time"]):
                errors.append(f"{where}: record header differs from expected {exp['topic']}#{exp['sequence']}")
            if schema.id not in decoders:
                decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
            try:
                decoded = decoders[schema.id](message.data)
            except Exception as e:  # a wrongly encoded field shows up as a failed decode
                errors.append(f"{where}: decoding as {schema.name} failed: {e}")
                continue
            compare(exp["msg"], decoded, where, errors)
            count += 1
        if count != len(expected):
            errors.append(f"mcap-ros2 decoded {count} messages, expected {len(expected)}")
        print(f"mcap + mcap-ros2-support: {count} messages decoded")

    store = rosbags_store(schemas)
    with open(path, "rb") as f:
        reader = make_reader(f)
        count = 0
        for i, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
            if i >= len(expected):
                break
            where = f"rosbags {channel.topic}#{message.sequence}"
            try:
                decoded = store.deserialize_cdr(message.data, schema.name)
            except Exception as e:
                errors.append(f"{where}: decoding as {schema.name} failed: {e}")
                continue
            compare(expected[i]["msg"], decoded, where, errors)
            count += 1
        if count != len(expected):
            errors.append(f"rosbags decoded {count} messages, expected {len(expected)}")
        print(f"rosbags: {count} messages decoded")

    if errors:
        print(f"FAILED: {len(errors)} mismatches", file=sys.stderr)
        for e in errors[:20]:
            print("  " + e, file=sys.stderr)
        sys.exit(1)
    print(f"OK: {len(expected)} messages match in both readers")


if __name__ == "__main__":
    main()
