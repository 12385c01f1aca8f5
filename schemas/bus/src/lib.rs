//! The flexrec bus: same-host zero-copy publish-subscribe of recorded streams over iceoryx2 shared memory.
//!
//! Devices publish samples (a [`SampleHeader`] with sequence number and times, plus payload bytes written
//! straight into shared memory); the recorder's writer receives many topics through one [`Receiver`] that
//! sleeps until data arrives, counts every lost sample per topic and reports publishers whose process died.
//!
//! The transport sits behind the [`Transport`], [`Publisher`] and [`Receiver`] traits; [`iox`] is the
//! iceoryx2 implementation. A network transport can implement the same traits beside it.
//!
//! ```no_run
//! use flexrec_bus::{BusDomain, BusEvent, IoxTransport, Publisher, QosClass, Receiver, SampleTimes,
//!                   TopicSpec, Transport};
//! # fn main() -> Result<(), flexrec_bus::BusError> {
//! let domain = BusDomain::new("session_0042")?;
//! let topic = TopicSpec::new("/kinect_0/color/image_raw", QosClass::BestEffort { depth: 4 })?
//!     .initial_max_len(1280 * 720 * 3);
//!
//! // device process
//! let device = IoxTransport::new(&domain, "kinect_0")?;
//! let mut publisher = device.publisher(&topic)?;
//! publisher.publish_with(1280 * 720 * 3, SampleTimes::device(123), |frame| frame.fill(7))?;
//!
//! // recorder process
//! let recorder = IoxTransport::new(&domain, "writer")?;
//! let mut receiver = recorder.receiver(&[topic])?;
//! receiver.wait(std::time::Duration::from_millis(100), |event| {
//!     if let BusEvent::Sample { topic, header, payload } = event {
//!         println!("topic {topic}: seq {} with {} bytes", header.seq, payload.len());
//!     }
//! })?;
//! # Ok(())
//! # }
//! ```

pub mod bench;
mod error;
pub mod fuzz;
mod header;
pub mod iox;
pub mod realtime;
mod stats;
mod topic;
mod writer;

use std::ops::ControlFlow;
use std::time::Duration;

pub use error::{BusError, ServiceMismatch};
pub use header::{
    BUS_FLAGS_MASK, DEVICE_CONTRACT_VERSION, FLAG_LOG_TIME_VALID, FLAG_SOURCE_SEQ_VALID,
    SAMPLE_HEADER_TYPE_NAME, SampleHeader, SampleTimes, sample_header_type_name, wall_now_ns,
};
pub use iox::{
    DomainCleanup, IoxAnnouncementListener, IoxAnnouncer, IoxPublisher, IoxReceiver, IoxTransport,
    MAX_PAYLOAD_LEN, OtherTopic, abandon_blocked_sends, handshake, receiver_nodes,
    remove_domain_files, remove_stale_domains,
};
pub use stats::{PublisherStats, TopicStats};
pub use topic::{BusDomain, MAX_DOMAIN_LEN, MAX_TOPIC_LEN, QosClass, TopicSpec};
pub use writer::SliceWriter;

/// The process on the other end of a topic, as far as the transport knows it.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PeerInfo {
    /// The node (device) name the process joined the bus with; empty if unknown.
    pub node_name: String,
    /// The process id, if known.
    pub pid: Option<i32>,
}

/// What a [`Receiver`] hands to its handler.
#[derive(Debug)]
pub enum BusEvent<'a> {
    /// A sample of topic number `topic` (its index in the receiver's topic list). `payload` points into
    /// shared memory and is valid for the duration of the handler call.
    Sample {
        /// Index of the topic in the list the receiver was created with.
        topic: usize,
        /// The sample header.
        header: SampleHeader,
        /// The payload bytes.
        payload: &'a [u8],
    },
    /// A publisher connected to topic number `topic`.
    PublisherJoined {
        /// Index of the topic.
        topic: usize,
        /// The publishing process.
        peer: PeerInfo,
    },
    /// A publisher of topic number `topic` disconnected cleanly.
    PublisherLeft {
        /// Index of the topic.
        topic: usize,
        /// The publishing process.
        peer: PeerInfo,
    },
    /// The process of a publisher of topic number `topic` died without disconnecting.
    PublisherDied {
        /// Index of the topic.
        topic: usize,
        /// The dead process.
        peer: PeerInfo,
    },
    /// A liveness interval passed ([`Receiver::run`] only); lets the handler stop an idle loop.
    Tick,
}

/// Why [`Receiver::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// The handler returned `ControlFlow::Break`.
    Stopped,
    /// The wait was interrupted by a signal (`SIGINT`).
    Interrupted,
    /// A termination request (`SIGTERM`) arrived.
    TerminationRequested,
}

/// A transport: creates publishers and receivers within one domain.
pub trait Transport {
    /// The transport's publisher.
    type Publisher: Publisher;
    /// The transport's receiver.
    type Receiver: Receiver;

    /// A publisher of `topic`.
    fn publisher(&self, topic: &TopicSpec) -> Result<Self::Publisher, BusError>;

    /// One receiver of all `topics`; events name topics by their index in this slice.
    fn receiver(&self, topics: &[TopicSpec]) -> Result<Self::Receiver, BusError>;
}

/// The sending end of one topic. Each successful publish returns the sample's sequence number.
pub trait Publisher: Send {
    /// The topic.
    fn topic(&self) -> &TopicSpec;

    /// Loans `len` bytes of shared memory, zero-filled, and lets `fill` write the payload in place.
    fn publish_with<F: FnOnce(&mut [u8])>(
        &mut self,
        len: usize,
        times: SampleTimes,
        fill: F,
    ) -> Result<u64, BusError>;

    /// Loans `max_len` bytes of shared memory and lets `write` serialise into it through a
    /// `std::io::Write`; the sample carries as many bytes as were written. Nothing is sent if `write` fails.
    fn publish_with_writer<F>(
        &mut self,
        max_len: usize,
        times: SampleTimes,
        write: F,
    ) -> Result<u64, BusError>
    where
        F: FnOnce(&mut SliceWriter<'_>) -> std::io::Result<()>;

    /// Copies `bytes` into a loaned sample (one copy, no zero-fill) and sends it.
    fn publish_bytes(&mut self, bytes: &[u8], times: SampleTimes) -> Result<u64, BusError>;

    /// Receivers currently connected to the topic.
    fn receivers(&self) -> usize;

    /// The publisher's counters.
    fn stats(&self) -> PublisherStats;
}

/// The receiving end of many topics.
pub trait Receiver: Send {
    /// The topics, in the order events number them.
    fn topics(&self) -> &[TopicSpec];

    /// Delivers everything queued now without waiting (and liveness events, if a check is due). Returns
    /// the number of samples delivered.
    fn poll<F: FnMut(BusEvent<'_>)>(&mut self, on_event: F) -> Result<usize, BusError>;

    /// Like [`Receiver::poll`], but if nothing is queued sleeps until a sample arrives, `timeout` passes or a
    /// liveness check is due.
    fn wait<F: FnMut(BusEvent<'_>)>(
        &mut self,
        timeout: Duration,
        on_event: F,
    ) -> Result<usize, BusError>;

    /// Delivers samples and liveness events as they come, sleeping in between, until the handler returns
    /// `ControlFlow::Break` (it also gets a [`BusEvent::Tick`] every liveness interval).
    fn run<F: FnMut(BusEvent<'_>) -> ControlFlow<()>>(
        &mut self,
        on_event: F,
    ) -> Result<RunEnd, BusError>;

    /// Delivers what is queued, then checks now whether publishers joined, left or died.
    fn check_liveness<F: FnMut(BusEvent<'_>)>(&mut self, on_event: F) -> Result<(), BusError>;

    /// Per-topic counters, in topic order.
    fn stats(&self) -> &[TopicStats];
}
