"""Publish a lab's own device into a flexrec session.

A device declared in the session configuration (a `[[device]]` entry with `external = true`,
docs/device-contract.md) finds its session, opens one publisher per declared topic on the
session's iceoryx2 bus and publishes ROS 2 messages, serialised to CDR with `rosbags`::

    from flexrec_device import Device

    with Device() as device:                     # the session that started it, or the running one
        wrench = device.publisher("/ft/wrench")
        device.start()                           # the writer is attached, the session has started
        while device.running:
            now = device.now_ns()
            wrench.publish(make_wrench(device.header(device.ltc_ns(now), "ft_link")), now)
            device.sleep(0.001)

The contract this package speaks is `CONTRACT_VERSION`; it refuses a session of another one.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from ._bus import BusPublisher, create_node

__all__ = ["CONTRACT_VERSION", "Device", "DeviceError", "Publisher", "running_sessions"]

#: The device contract (`DEVICE_CONTRACT_VERSION`, schemas/bus/src/header.rs).
CONTRACT_VERSION = "2"
#: The session document format (`DOCUMENT_FORMAT`, recorder/src/document.rs).
DOCUMENT_FORMAT = "flexrec-session/1"
#: What a session that starts a device names its join record and the device's entry by.
SESSION_ENV = "FLEXREC_SESSION"
DEVICE_ENV = "FLEXREC_DEVICE"
#: After the last sample the ports stay this long: the writer takes what is still queued
#: (`LINGER * 4`, recorder/src/device/mod.rs).
LINGER_S = 1.0
#: After every publisher has its receiver, this long more before the first sample (`LINGER`).
ATTACH_S = 0.25

_SESSION_DEFAULT = object()


class DeviceError(RuntimeError):
    """A device cannot join its session; the message names the session, device or topic."""


def sessions_dir() -> Path:
    """Where running sessions leave their join records (`JoinRecord::dir`)."""
    return Path(os.environ.get("TMPDIR") or "/tmp") / "flexrec-sessions"


def _process_running(pid: int) -> bool:
    """Whether process `pid` runs (`process_running`, recorder/src/launcher.rs)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    rest = stat.rsplit(")", 1)[-1].split()
    return bool(rest) and rest[0] not in ("Z", "X")


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("document"), dict):
        return None
    return record


def running_sessions() -> list[tuple[Path, dict[str, Any]]]:
    """The join records of the sessions running on this host, oldest first."""
    found = []
    directory = sessions_dir()
    if not directory.is_dir():
        return found
    for path in sorted(directory.glob("*.json")):
        record = _read_record(path)
        if record is not None and _process_running(int(record.get("pid", 0))):
            found.append((path, record))
    found.sort(key=lambda item: item[1].get("wall_start_unix_ns", 0))
    return found


def _device_names(record: dict[str, Any]) -> list[str]:
    return [d.get("name", "") for d in record["document"].get("external", [])]


def _find_record(session: str | os.PathLike | None, name: str | None, wait_s: float):
    """The join record `session` names (a path, a bus domain), else the one of $FLEXREC_SESSION,
    else the one running session that declares device `name`, waiting up to `wait_s` for it."""
    if session is None:
        session = os.environ.get(SESSION_ENV) or None
    deadline = time.monotonic() + wait_s
    while True:
        if session is not None:
            path = Path(session)
            if not path.suffix == ".json" and not path.exists():
                path = sessions_dir() / f"{session}.json"
            record = _read_record(path) if path.exists() else None
            if record is not None:
                return path, record
            reason = f"no join record {path}"
        else:
            candidates = [
                (p, r) for p, r in running_sessions() if name is None or name in _device_names(r)
            ]
            if len(candidates) == 1:
                return candidates[0]
            if len(candidates) > 1:
                names = ", ".join(r["domain"] for _, r in candidates)
                raise DeviceError(
                    f"{len(candidates)} running sessions declare device {name!r} ({names}): "
                    "name one with Device(session=DOMAIN)"
                )
            reason = (
                f"no running session in {sessions_dir()}"
                + (f" declares device {name!r}" if name else "")
            )
        if time.monotonic() >= deadline:
            raise DeviceError(f"{reason} (waited {wait_s:.0f} s)")
        time.sleep(0.05)


class Publisher:
    """One declared topic's publisher: `publish(msg)` serialises and sends a message."""

    def __init__(self, device: "Device", entry: dict[str, Any]) -> None:
        self.device = device
        self.topic: str = entry["topic"]
        self.type_name: str = entry["type_name"]
        self.entry = entry
        store = device.typestore
        if self.type_name not in store.types:
            raise DeviceError(
                f"device {device.name}, topic {self.topic}: rosbags does not know "
                f"{self.type_name}"
            )
        #: The message class (a rosbags dataclass) of the topic's type.
        self.type = store.types[self.type_name]
        #: The sequence number of the next sample.
        self.seq = 0
        #: Samples sent, and those that reached no receiver.
        self.published = 0
        self.sent_without_receiver = 0
        self._bus = BusPublisher(device.node, entry)

    def serialize(self, msg: Any):
        """`msg` as the payload: the 4-byte CDR little-endian header and the body."""
        return self.device.typestore.serialize_cdr(msg, self.type_name)

    def publish(
        self,
        msg: Any,
        device_time_ns: int | None = None,
        log_time_ns: Any = _SESSION_DEFAULT,
    ) -> int:
        """Sends `msg`, a message of the topic's type; returns its sequence number.

        `device_time_ns` is the sample's time on the device's clock (default: now, on this
        host's `CLOCK_REALTIME`). `log_time_ns` is its time on the session's timebase (LTC): by
        default the device time mapped through the session's schedule (`Device.ltc_ns`), `None`
        to leave it unset (the file's `log_time` is then the device time).
        """
        return self.publish_cdr(self.serialize(msg), device_time_ns, log_time_ns)

    def publish_cdr(
        self,
        payload,
        device_time_ns: int | None = None,
        log_time_ns: Any = _SESSION_DEFAULT,
    ) -> int:
        """Sends an already serialised payload (bytes-like, CDR with its header)."""
        if device_time_ns is None:
            device_time_ns = time.time_ns()
        if log_time_ns is _SESSION_DEFAULT:
            log_time_ns = self.device.ltc_ns(device_time_ns)
        seq = self.seq
        receivers = self._bus.send(payload, device_time_ns, log_time_ns, seq)
        self.seq += 1
        self.published += 1
        if receivers == 0:
            self.sent_without_receiver += 1
        return seq

    def skip(self, n: int = 1) -> None:
        """Reports `n` samples the device itself lost: their sequence numbers are skipped, and
        the writer counts them as a gap."""
        self.seq += n

    def subscribers(self) -> int:
        """Receivers (the writer) connected to the topic."""
        return self._bus.subscribers()

    def close(self) -> None:
        self._bus.close()


class Device:
    """A lab's own device of a flexrec session.

    `session`: the join record's path, or the session's bus domain; default `$FLEXREC_SESSION`
    (set by a session that starts the device), else the one running session declaring the
    device, waited for up to `wait_s`. `name`: the device's `[[device]]` name; default
    `$FLEXREC_DEVICE`, else the session's only external device.
    """

    def __init__(
        self,
        session: str | os.PathLike | None = None,
        name: str | None = None,
        wait_s: float = 30.0,
        handle_signals: bool = True,
    ) -> None:
        name = name or os.environ.get(DEVICE_ENV) or None
        self.join_record_path, record = _find_record(session, name, wait_s)
        where = f"session {record.get('domain')} ({self.join_record_path})"
        version = record.get("contract_version", "")
        if version != CONTRACT_VERSION:
            raise DeviceError(
                f"{where} speaks device contract {version or '1'}, this package {CONTRACT_VERSION}"
            )
        document = record["document"]
        if document.get("format") != DOCUMENT_FORMAT:
            raise DeviceError(f"{where}: document format {document.get('format')!r}")
        external = document.get("external", [])
        if name is None:
            if len(external) != 1:
                raise DeviceError(
                    f"{where} declares {len(external)} external devices "
                    f"({', '.join(_device_names(record))}): name this one"
                )
            name = external[0]["name"]
        entries = [d for d in external if d.get("name") == name]
        if not entries:
            raise DeviceError(
                f"{where} declares no device {name!r} (it declares: "
                f"{', '.join(_device_names(record)) or 'none'})"
            )
        self.name: str = name
        self.entry: dict[str, Any] = entries[0]
        self.document: dict[str, Any] = document
        self.domain: str = record["domain"]
        self.session_pid = int(record["pid"])
        self.realtime = bool(record.get("realtime", True))
        self.wall_start_unix_ns = int(record["wall_start_unix_ns"])
        self.ltc_start_ns = int(document["plan"]["ltc_start_ns"])
        self.end_ltc_ns = int(document["end_ltc_ns"])
        #: Wall-clock instant of the session's end: nothing is published at or after it.
        self.end_unix_ns = self.wall_start_unix_ns + (self.end_ltc_ns - self.ltc_start_ns)
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS2_HUMBLE)
        self.node = create_node(self.domain, self.name)
        self.publishers: dict[str, Publisher] = {}
        self._stop = threading.Event()
        self._next_session_check = 0.0
        self._closed = False
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, _frame) -> None:
        if self._stop.is_set():
            raise SystemExit(130)
        self._stop.set()

    def topics(self) -> list[str]:
        """The topics this device declares."""
        return [t["topic"] for t in self.entry["topics"]]

    def publisher(self, topic: str) -> Publisher:
        """The publisher of declared topic `topic` (opened once)."""
        if topic in self.publishers:
            return self.publishers[topic]
        entries = [t for t in self.entry["topics"] if t["topic"] == topic]
        if not entries:
            raise DeviceError(
                f"device {self.name} declares no topic {topic} (it declares: "
                f"{', '.join(self.topics())})"
            )
        publisher = Publisher(self, entries[0])
        self.publishers[topic] = publisher
        return publisher

    def start(self, timeout_s: float = 60.0) -> None:
        """Waits until the writer receives every publisher opened so far (at most `timeout_s`),
        then until the session's start on the wall clock (a session run as fast as possible
        does not wait for it)."""
        deadline = time.monotonic() + timeout_s
        while any(p.subscribers() == 0 for p in self.publishers.values()):
            if time.monotonic() > deadline:
                missing = [t for t, p in self.publishers.items() if p.subscribers() == 0]
                raise DeviceError(
                    f"device {self.name}: no writer subscribed to {', '.join(missing)} "
                    f"within {timeout_s:.0f} s (session {self.domain})"
                )
            if self._stop.is_set():
                return
            time.sleep(0.005)
        time.sleep(ATTACH_S)
        if self.realtime:
            self.sleep_until(self.wall_start_unix_ns)

    @property
    def running(self) -> bool:
        """False once stopped (a signal, `stop()`), once the session's end has passed on the wall
        clock (a session paced to it), or once the session's process is gone."""
        if self.realtime and time.time_ns() >= self.end_unix_ns:
            return False
        return self._alive()

    def _alive(self) -> bool:
        """Not stopped, and the session's process still runs (looked at every 100 ms)."""
        if self._stop.is_set():
            return False
        now = time.monotonic()
        if now >= self._next_session_check:
            self._next_session_check = now + 0.1
            if not _process_running(self.session_pid):
                self._stop.set()
                return False
        return True

    def ticks(self, rate_hz: float, late_s: float | None = None, publishers=()):
        """The device's schedule: yields `(k, due_ns)` for event k, due on the wall clock at the
        session's start plus k / `rate_hz`, up to the session's end (`end_ltc_ns`), sleeping
        until each is due (a session run as fast as possible does not sleep). An event more than
        `late_s` late is not yielded: it is the device's own loss, and `publishers` skip its
        sequence number. Ends when the device is stopped or the session is gone."""
        period_ns = 1e9 / rate_hz
        k = 0
        while self._alive():
            due = self.wall_start_unix_ns + int(round(k * period_ns))
            if self.ltc_ns(due) >= self.end_ltc_ns:
                return
            if self.realtime:
                self.sleep_until(due)
                if self._stop.is_set():
                    return
                if late_s is not None and time.time_ns() - due > late_s * 1e9:
                    for p in publishers:
                        p.skip()
                    k += 1
                    continue
            yield k, due
            k += 1

    def stop(self) -> None:
        """Asks the device's loop to end (`running` turns false)."""
        self._stop.set()

    def now_ns(self) -> int:
        """This host's wall clock (`CLOCK_REALTIME`), ns since the Unix epoch."""
        return time.time_ns()

    def ltc_ns(self, wall_ns: int | None = None) -> int:
        """Wall-clock instant `wall_ns` (default now) on the session's LTC timebase, as the
        session's schedule maps it (its LTC start is its wall-clock start)."""
        if wall_ns is None:
            wall_ns = time.time_ns()
        return self.ltc_start_ns + (wall_ns - self.wall_start_unix_ns)

    def sleep_until(self, wall_ns: int) -> None:
        """Sleeps until wall-clock instant `wall_ns`, or until the device is stopped."""
        while not self._stop.is_set():
            left = (wall_ns - time.time_ns()) * 1e-9
            if left <= 0:
                return
            self._stop.wait(min(left, 0.1))

    def sleep(self, seconds: float) -> None:
        """Sleeps `seconds`, or until the device is stopped."""
        self._stop.wait(seconds)

    def stamp(self, ns: int):
        """`builtin_interfaces/msg/Time` of instant `ns`."""
        Time = self.typestore.types["builtin_interfaces/msg/Time"]
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, ns: int, frame_id: str):
        """`std_msgs/msg/Header` of instant `ns` in frame `frame_id`."""
        Header = self.typestore.types["std_msgs/msg/Header"]
        return Header(stamp=self.stamp(ns), frame_id=frame_id)

    def close(self) -> None:
        """Keeps the publishers for the writer to take what is queued, then closes them and the
        node: a clean stop (the writer sees the publishers leave, not die)."""
        if self._closed:
            return
        self._closed = True
        if self.publishers:
            time.sleep(LINGER_S)
        for p in self.publishers.values():
            p.close()
        self.publishers.clear()
        # The node is closed when its last reference goes (the binding has no explicit close).
        self.node = None

    def __enter__(self) -> "Device":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
