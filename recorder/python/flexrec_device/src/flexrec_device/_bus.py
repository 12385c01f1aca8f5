"""The same-host bus of a flexrec session, as a process outside flexrec opens it.

Every value here is one of the device contract's (docs/device-contract.md, section 2); the
Rust side's names are given where they come from.
"""

from __future__ import annotations

import ctypes
import time

import iceoryx2 as iox
import numpy as np

#: The iceoryx2 type name of the sample header (`SAMPLE_HEADER_TYPE_NAME`,
#: schemas/bus/src/header.rs).
SAMPLE_HEADER_TYPE_NAME = "flexrec_bus::header::SampleHeader"
#: `FLAG_LOG_TIME_VALID`: `log_time_ns` holds a session-timebase (LTC) time.
FLAG_LOG_TIME_VALID = 1
#: The domain's wake-up service (`WAKE_SERVICE`).
WAKE_SERVICE = "flexrec/~wake"
#: The receivers' acknowledgement service (`ATTACHED_SERVICE`).
ATTACHED_SERVICE = "flexrec/~attached"
#: `WAKE_MAX_NOTIFIERS`, `WAKE_MAX_LISTENERS`.
WAKE_MAX_NOTIFIERS = 256
WAKE_MAX_LISTENERS = 16
#: The hello a new publisher notifies on the wake service (`HELLO_EVENT`).
HELLO_EVENT = 1
#: `MAX_BORROWED`, `MAX_LOANED`.
MAX_BORROWED = 2
MAX_LOANED = 2
#: Publishers and receivers a topic's service admits (`TopicSpec::new`).
MAX_PUBLISHERS = 2
MAX_SUBSCRIBERS = 2


class SampleHeader(ctypes.Structure):
    """`SampleHeader`: 48 bytes, alignment 8, native byte order, in front of every payload."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("device_time_ns", ctypes.c_int64),
        ("log_time_ns", ctypes.c_int64),
        ("payload_len", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("source_seq", ctypes.c_uint32),
        ("publish_wall_ns", ctypes.c_int64),
    ]

    @staticmethod
    def type_name() -> str:
        """The name iceoryx2 matches the header type by (iceoryx2's `get_type_name` asks)."""
        return SAMPLE_HEADER_TYPE_NAME


assert ctypes.sizeof(SampleHeader) == 48 and ctypes.alignment(SampleHeader) == 8


def domain_config(domain: str) -> "iox.config.Config":
    """iceoryx2's defaults with the four changes of `domain_config` (schemas/bus/src/iox.rs)."""
    config = iox.config.default()
    config.global_cfg.prefix = iox.FileName.new(f"flexrec_{domain}_")
    # A crashed device's node stays until the writer has reported it.
    config.global_cfg.node.cleanup_dead_nodes_on_creation = False
    config.global_cfg.node.cleanup_dead_nodes_on_destruction = False
    config.global_cfg.service.cleanup_dead_nodes_on_open = False
    return config


def create_node(domain: str, name: str) -> "iox.Node":
    """The process's one node in `domain`, named after the device."""
    return (
        iox.NodeBuilder.new()
        .name(iox.NodeName.new(name))
        .config(domain_config(domain))
        .signal_handling_mode(iox.SignalHandlingMode.Disabled)
        .create(iox.ServiceType.Ipc)
    )


def open_event(node: "iox.Node", service: str) -> "iox.PortFactoryEvent":
    """`flexrec/~wake` or `flexrec/~attached`, with the roles of `open_event`."""
    if service == WAKE_SERVICE:
        notifiers, listeners = WAKE_MAX_NOTIFIERS, WAKE_MAX_LISTENERS
    else:
        notifiers, listeners = WAKE_MAX_LISTENERS, WAKE_MAX_NOTIFIERS
    return (
        node.service_builder(iox.ServiceName.new(service))
        .event()
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .max_nodes(WAKE_MAX_NOTIFIERS + WAKE_MAX_LISTENERS)
        .open_or_create()
    )


class BusPublisher:
    """One topic's publisher port with the wake notifier and the acknowledgement listener.

    `topic` is the topic's entry of the session document (`external[].topics[]`), which names
    every service setting.
    """

    def __init__(self, node: "iox.Node", topic: dict) -> None:
        self.topic = topic["topic"]
        self.reliable = not topic["safe_overflow"]
        self.block_timeout_s = topic["block_timeout_ms"] / 1000.0
        self.max_bytes = int(topic["max_bytes"])
        self.service = (
            node.service_builder(iox.ServiceName.new(topic["service"]))
            .publish_subscribe(iox.Slice[ctypes.c_uint8])
            .user_header(SampleHeader)
            .enable_safe_overflow(bool(topic["safe_overflow"]))
            .subscriber_max_buffer_size(int(topic["queue_depth"]))
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .history_size(0)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .open_or_create()
        )
        # A reliable publisher retries until the writer takes the sample; iceoryx2's Python
        # binding has no timeout handler, so a writer that stops taking samples holds it (the
        # session ends its devices when its writer ends).
        backpressure = (
            iox.BackpressureStrategy.RetryUntilDelivered
            if self.reliable
            else iox.BackpressureStrategy.DiscardData
        )
        self.port = (
            self.service.publisher_builder()
            .initial_max_slice_len(max(1, self.max_bytes))
            .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
            .max_loaned_samples(MAX_LOANED)
            .backpressure_strategy(backpressure)
            .create()
        )
        self._wake = open_event(node, WAKE_SERVICE)
        self.notifier = self._wake.notifier_builder().create()
        self._attached = open_event(node, ATTACHED_SERVICE)
        self.listener = self._attached.listener_builder().create()
        self.hello()

    def subscribers(self) -> int:
        """Receivers connected to the topic's service."""
        return self.service.dynamic_config.number_of_subscribers

    def hello(self) -> None:
        """Says hello and, on a reliable topic, waits until every receiver has acknowledged."""
        receivers = self.subscribers()
        self.notifier.notify_with_custom_event_id(iox.EventId.new(HELLO_EVENT))
        if not self.reliable or receivers == 0:
            return
        deadline = time.monotonic() + self.block_timeout_s
        acks = 0
        while acks < receivers:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            for activation in self.listener.timed_wait(
                iox.Duration.from_secs_f64(min(left, 0.05))
            ):
                acks += max(1, int(activation.count))

    def send(self, payload, device_time_ns: int, log_time_ns: int | None, seq: int) -> int:
        """Publishes `payload` (bytes-like) with sequence number `seq`; returns the receivers."""
        data = memoryview(payload).cast("B")
        n = data.nbytes
        sample = self.port.loan_slice_uninit(max(1, n))
        header = sample.user_header().contents
        header.seq = seq
        header.device_time_ns = device_time_ns
        if log_time_ns is None:
            header.log_time_ns = 0
            header.flags = 0
        else:
            header.log_time_ns = log_time_ns
            header.flags = FLAG_LOG_TIME_VALID
        header.payload_len = n
        header.source_seq = 0
        if n:
            # The source's address without a copy, read-only buffers (rosbags' serialised
            # messages) included.
            source = np.frombuffer(data, dtype=np.uint8)
            ctypes.memmove(sample.payload_ptr, source.ctypes.data, n)
        # Stamped after the payload was written: publish-to-written latency starts here.
        header.publish_wall_ns = time.time_ns()
        receivers = sample.assume_init().send()
        if receivers > 0:
            self.notifier.notify()
        return receivers

    def close(self) -> None:
        """Drops the ports."""
        for port in (self.port, self.notifier, self.listener):
            port.delete()
