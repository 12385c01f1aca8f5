//! The same-host transport: iceoryx2 zero-copy shared memory.
//!
//! One publish-subscribe service per topic carries `[u8]` slices with a [`SampleHeader`] user header; the
//! slice length is dynamic (a publisher's reservation grows to the next power of two on demand). One event
//! service per domain wakes receivers: a publisher notifies it after every sample that reached a receiver,
//! and the receiver sleeps on an iceoryx2 `WaitSet` until then, so an idle receiver costs no CPU.
//!
//! A latched topic ([`TopicSpec::latched`], ROS 2 transient local) is a service with a history: the
//! publisher keeps its newest samples and iceoryx2 hands them to a subscriber when the publisher
//! connects to it. iceoryx2 connects a publisher to new subscribers only when it sends or is told
//! to update its connections, and a latched topic may never send again, so each latched publisher
//! has a thread (`bus-latch`) that updates its connections every [`LATCH_REFRESH`] and wakes the
//! receivers when a subscriber arrived. A subscriber connected before a sample was sent gets it
//! once, as it is sent (iceoryx2 delivers the history only on a new connection). The history lives
//! in the publisher's shared memory: it ends with the publisher.
//!
//! Ports use the `ipc_threadsafe` service type: the same inter-process shared-memory transport as `ipc`,
//! with ports that are `Send`, so a device may create its publisher on one thread and run it on another.
//!
//! Liveness comes from iceoryx2's node monitoring: every process on the bus owns a node; when its process
//! dies the node turns dead, the receiver notices on its next liveness check, reports which device died,
//! and removes the dead node's stale resources.

use std::collections::BTreeMap;
use std::mem::MaybeUninit;
use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime};

use iceoryx2::identifiers::{UniqueNodeId, UniquePublisherId};
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::{
    AllocationStrategy, BackpressureStrategy, CallbackProgression, Config, EventId, FileName, Node,
    NodeBuilder, NodeName, PortFactory as _, SemanticString, ServiceName, SignalHandlingMode,
    WaitSetBuilder, ipc_threadsafe,
};
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe};
use iceoryx2::waitset::WaitSetRunResult;

use crate::error::{BusError, ServiceMismatch};
use crate::header::{SampleHeader, SampleTimes};
use crate::stats::{PublisherStats, SeqTracker, TopicStats};
use crate::topic::{BusDomain, TopicSpec};
use crate::writer::SliceWriter;
use crate::{BusEvent, PeerInfo, Publisher, Receiver, RunEnd, Transport};

type Svc = ipc_threadsafe::Service;
type PubSubService = publish_subscribe::PortFactory<Svc, [u8], SampleHeader>;
type EventService = event_factory::PortFactory<Svc>;
type IoxPublisherPort = iceoryx2::port::publisher::Publisher<Svc, [u8], SampleHeader>;
type IoxSubscriberPort = iceoryx2::port::subscriber::Subscriber<Svc, [u8], SampleHeader>;

/// The largest payload the bus carries (the header stores lengths as `u64`; shared memory is the real limit).
pub const MAX_PAYLOAD_LEN: usize = 1 << 31;

/// The service name of a domain's wake-up event (`~` cannot occur in a ROS topic, so it never collides).
const WAKE_SERVICE: &str = "flexrec/~wake";
/// The service name of a domain's attach acknowledgement: receivers notify it after attaching to new
/// publishers, reliable publishers wait for it before their first sample.
const ATTACHED_SERVICE: &str = "flexrec/~attached";
/// Wake-up event id of a new publisher's hello (data wake-ups use the default id 0).
const HELLO_EVENT: EventId = EventId::new(1);
/// Notifiers and nodes a domain's wake-up service admits (one notifier per publisher).
const WAKE_MAX_NOTIFIERS: usize = 256;
/// Listeners a domain's wake-up service admits (one per receiver).
const WAKE_MAX_LISTENERS: usize = 16;
/// Samples a publisher may hold loaned at once.
const MAX_LOANED: usize = 2;
/// Samples a receiver holds at once (one is handed to the handler at a time).
const MAX_BORROWED: usize = 2;
/// How often a latched topic's publisher looks for receivers that subscribed since, to hand
/// them its history.
pub const LATCH_REFRESH: Duration = Duration::from_millis(20);

/// The iceoryx2 transport of one process in one domain: owns the process's bus node.
#[derive(Debug)]
pub struct IoxTransport {
    domain: BusDomain,
    node_name: String,
    config: Config,
    node: Node<Svc>,
    liveness_interval: Duration,
}

impl IoxTransport {
    /// Joins `domain` as the node `node_name` (the device or process name that liveness reports give when
    /// this process dies; at most 128 bytes).
    pub fn new(domain: &BusDomain, node_name: &str) -> Result<Self, BusError> {
        let config = domain_config(domain)?;
        let name = NodeName::new(node_name).map_err(|e| BusError::InvalidNodeName {
            name: node_name.to_owned(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| BusError::CreateNode {
                domain: domain.name().to_owned(),
                node: node_name.to_owned(),
                reason: format!("{e:?}"),
            })?;
        Ok(Self {
            domain: domain.clone(),
            node_name: node_name.to_owned(),
            config,
            node,
            liveness_interval: Duration::from_millis(200),
        })
    }

    /// How often receivers created by this transport check whether their publishers' processes are alive.
    /// Default: 200 ms.
    pub fn liveness_interval(mut self, interval: Duration) -> Self {
        self.liveness_interval = interval.max(Duration::from_millis(1));
        self
    }

    /// The domain.
    pub fn domain(&self) -> &BusDomain {
        &self.domain
    }

    /// This process's node name.
    pub fn node_name(&self) -> &str {
        &self.node_name
    }

    fn open_topic(&self, spec: &TopicSpec) -> Result<PubSubService, BusError> {
        let service = spec.service_name();
        let open_err = |reason: String| BusError::OpenService {
            topic: spec.name().to_owned(),
            service: service.clone(),
            reason,
        };
        let name = ServiceName::new(&service).map_err(|e| open_err(format!("{e:?}")))?;
        let depth = spec.qos().depth();
        self.node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<SampleHeader>()
            .enable_safe_overflow(spec.qos().overwrites_oldest())
            .subscriber_max_buffer_size(depth)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .history_size(spec.history())
            .max_publishers(spec.publisher_limit())
            .max_subscribers(spec.subscriber_limit())
            .open_or_create()
            .map_err(|e| {
                self.service_mismatch(spec, &name)
                    .unwrap_or_else(|| open_err(format!("{e:?}")))
            })
    }

    /// When a topic's service exists with settings other than `spec`'s (another process created
    /// it, from other stream specifications), the first setting that differs, with both values.
    fn service_mismatch(&self, spec: &TopicSpec, name: &ServiceName) -> Option<BusError> {
        let existing = self
            .node
            .service_builder(name)
            .publish_subscribe::<[u8]>()
            .user_header::<SampleHeader>()
            .open()
            .ok()?;
        let config = existing.static_config();
        let policy = |overwrites: bool| {
            if overwrites {
                "best effort (overwrite the oldest)"
            } else {
                "reliable (the publisher waits)"
            }
        };
        let (setting, existing, requested) =
            if config.has_safe_overflow() != spec.qos().overwrites_oldest() {
                (
                    "delivery policy",
                    policy(config.has_safe_overflow()).to_owned(),
                    policy(spec.qos().overwrites_oldest()).to_owned(),
                )
            } else if config.subscriber_max_buffer_size() < spec.qos().depth() {
                (
                    "receiver queue depth",
                    config.subscriber_max_buffer_size().to_string(),
                    spec.qos().depth().to_string(),
                )
            } else if config.max_publishers() < spec.publisher_limit() {
                (
                    "publishers admitted",
                    config.max_publishers().to_string(),
                    spec.publisher_limit().to_string(),
                )
            } else if config.max_subscribers() < spec.subscriber_limit() {
                (
                    "receivers admitted",
                    config.max_subscribers().to_string(),
                    spec.subscriber_limit().to_string(),
                )
            } else if config.subscriber_max_borrowed_samples() < MAX_BORROWED {
                (
                    "samples a receiver may hold",
                    config.subscriber_max_borrowed_samples().to_string(),
                    MAX_BORROWED.to_string(),
                )
            } else if config.history_size() < spec.history() {
                (
                    "history (samples kept for late receivers)",
                    config.history_size().to_string(),
                    spec.history().to_string(),
                )
            } else {
                return None;
            };
        Some(BusError::ServiceMismatch(Box::new(ServiceMismatch {
            topic: spec.name().to_owned(),
            domain: self.domain.name().to_owned(),
            setting,
            existing,
            requested,
        })))
    }

    /// The domain's wake-up service (`ATTACHED_SERVICE` has the roles swapped: one notifier per receiver,
    /// one listener per publisher).
    fn open_event(&self, service: &str, topic: &str) -> Result<EventService, BusError> {
        let open_err = |reason: String| BusError::OpenService {
            topic: topic.to_owned(),
            service: service.to_owned(),
            reason,
        };
        let name = ServiceName::new(service).map_err(|e| open_err(format!("{e:?}")))?;
        let (notifiers, listeners) = if service == WAKE_SERVICE {
            (WAKE_MAX_NOTIFIERS, WAKE_MAX_LISTENERS)
        } else {
            (WAKE_MAX_LISTENERS, WAKE_MAX_NOTIFIERS)
        };
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(notifiers)
            .max_listeners(listeners)
            .max_nodes(WAKE_MAX_NOTIFIERS + WAKE_MAX_LISTENERS)
            .open_or_create()
            .map_err(|e| open_err(format!("{e:?}")))
    }
}

fn domain_config(domain: &BusDomain) -> Result<Config, BusError> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(domain.file_prefix().as_bytes()).map_err(|e| BusError::InvalidDomain {
            domain: domain.name().to_owned(),
            reason: if matches!(
                e,
                iceoryx2::prelude::SemanticStringError::ExceedsMaximumLength
            ) {
                "too long for a file name prefix"
            } else {
                "not usable as a file name prefix"
            },
        })?;
    // Dead nodes are cleaned up by receivers only, after they have reported them: otherwise any process
    // joining the domain could erase a crashed device before the recorder noticed it.
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    Ok(config)
}

impl Transport for IoxTransport {
    type Publisher = IoxPublisher;
    type Receiver = IoxReceiver;

    fn publisher(&self, spec: &TopicSpec) -> Result<IoxPublisher, BusError> {
        let service = self.open_topic(spec)?;
        let port_err = |port, reason: String| BusError::CreatePort {
            topic: spec.name().to_owned(),
            port,
            reason,
        };
        let backpressure = if spec.qos().overwrites_oldest() {
            BackpressureStrategy::DiscardData
        } else {
            BackpressureStrategy::RetryUntilDelivered
        };
        let delivery_timeouts = Arc::new(AtomicU64::new(0));
        let wedged = Arc::new(AtomicBool::new(false));
        let (timeouts, is_wedged) = (Arc::clone(&delivery_timeouts), Arc::clone(&wedged));
        let block_timeout = spec.reliable_block_timeout();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(spec.initial_len())
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(MAX_LOANED)
            .backpressure_strategy(backpressure)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                // Once a receiver has stalled past the timeout, later samples do not wait for it again
                // until one gets through to every receiver (see `IoxPublisher::send`).
                if is_wedged.load(Ordering::Relaxed)
                    || info.elapsed_time >= block_timeout
                    || SENDS_ABANDONED.load(Ordering::Relaxed)
                {
                    is_wedged.store(true, Ordering::Relaxed);
                    timeouts.fetch_add(1, Ordering::Relaxed);
                    BackpressureAction::DiscardData
                } else {
                    // Wait without spinning: a publisher held back by a slow receiver must not
                    // take the CPU the receiver needs to catch up (two cores are common).
                    if info.elapsed_time > Duration::from_micros(20) {
                        std::thread::sleep(Duration::from_micros(50));
                    } else {
                        std::thread::yield_now();
                    }
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| port_err("publisher", format!("{e:?}")))?;
        let wake = self.open_event(WAKE_SERVICE, spec.name())?;
        let notifier = wake
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notifier", format!("{e:?}")))?;
        let attached = self.open_event(ATTACHED_SERVICE, spec.name())?;
        let attached_listener = attached
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", format!("{e:?}")))?;
        // A receiver attaches to a publisher on its first drain after the publisher appeared; until then a
        // reliable publisher cannot hold back for it, and samples beyond its queue depth would be lost.
        // So say hello and, for reliable topics, wait until every connected receiver has acknowledged.
        let receivers = service.dynamic_config().number_of_subscribers();
        notifier
            .notify_with_custom_event_id(HELLO_EVENT)
            .map_err(|e| BusError::Notify {
                topic: spec.name().to_owned(),
                reason: format!("{e:?}"),
            })?;
        if !spec.qos().overwrites_oldest() && receivers > 0 {
            let deadline = Instant::now() + spec.reliable_block_timeout();
            let mut acks = 0u64;
            while acks < receivers as u64 {
                // A process that gave its sends up (its session is gone) does not wait either.
                if SENDS_ABANDONED.load(Ordering::Relaxed) {
                    break;
                }
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    tracing::warn!(
                        topic = spec.name(),
                        acks,
                        receivers,
                        "bus receivers did not acknowledge a new reliable publisher in time"
                    );
                    break;
                }
                attached_listener
                    .timed_wait(
                        |activation| acks += activation.count,
                        left.min(ABANDON_CHECK),
                    )
                    .map_err(|e| port_err("listener", format!("{e:?}")))?;
            }
        }
        let publisher = Arc::new(publisher);
        let latch = if spec.history() > 0 {
            let notifier = wake
                .notifier_builder()
                .create()
                .map_err(|e| port_err("notifier", format!("{e:?}")))?;
            let (port, service) = (Arc::clone(&publisher), self.open_topic(spec)?);
            Some(LatchKeeper::spawn(
                spec.name(),
                move || {
                    use iceoryx2::port::update_connections::UpdateConnections as _;
                    // Counted first: every subscriber counted is connected by the update.
                    let receivers = service.dynamic_config().number_of_subscribers();
                    port.update_connections()
                        .map(|()| receivers)
                        .map_err(|e| format!("{e:?}"))
                },
                Some(notifier),
            )?)
        } else {
            None
        };
        tracing::debug!(topic = spec.name(), node = %self.node_name, "bus publisher ready");
        Ok(IoxPublisher {
            _latch: latch,
            spec: spec.clone(),
            service,
            publisher,
            _wake: wake,
            notifier,
            _attached: (attached, attached_listener),
            stats: PublisherStats::default(),
            skipped: 0,
            delivery_timeouts,
            wedged,
        })
    }

    fn receiver(&self, specs: &[TopicSpec]) -> Result<IoxReceiver, BusError> {
        // The wake listener and the acknowledgement notifier exist before any subscriber: a
        // publisher that sees this receiver subscribed may say hello at once (the start-up
        // handshake), and a hello sent before the listener exists is heard by no one.
        let wake = self.open_event(WAKE_SERVICE, WAKE_SERVICE)?;
        let listener = wake
            .listener_builder()
            .create()
            .map_err(|e| BusError::CreatePort {
                topic: WAKE_SERVICE.to_owned(),
                port: "listener",
                reason: format!("{e:?}"),
            })?;
        let attached = self.open_event(ATTACHED_SERVICE, ATTACHED_SERVICE)?;
        let ack = attached
            .notifier_builder()
            .create()
            .map_err(|e| BusError::CreatePort {
                topic: ATTACHED_SERVICE.to_owned(),
                port: "notifier",
                reason: format!("{e:?}"),
            })?;
        let mut ports = Vec::with_capacity(specs.len());
        let mut stats = Vec::with_capacity(specs.len());
        for spec in specs {
            let service = self.open_topic(spec)?;
            let subscriber = service
                .subscriber_builder()
                .buffer_size(spec.qos().depth())
                .create()
                .map_err(|e| BusError::CreatePort {
                    topic: spec.name().to_owned(),
                    port: "subscriber",
                    reason: format!("{e:?}"),
                })?;
            stats.push(TopicStats::new(spec.name(), subscriber.buffer_size()));
            ports.push(TopicPort {
                service,
                subscriber,
                tracker: SeqTracker::default(),
                known: Vec::new(),
            });
        }
        Ok(IoxReceiver {
            wake: Wake {
                _service: wake,
                listener,
                _attached: attached,
                ack,
            },
            state: ReceiverState {
                domain: self.domain.clone(),
                config: self.config.clone(),
                specs: specs.to_vec(),
                ports,
                stats,
                liveness_interval: self.liveness_interval,
                last_liveness: None,
            },
        })
    }
}

/// The thread of a latched publisher that hands its history to receivers that subscribe later
/// (see the module documentation). Stopped and joined when dropped.
#[derive(Debug)]
struct LatchKeeper {
    stop: Option<std::sync::mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LatchKeeper {
    /// Runs `refresh` (update the publisher's connections, return the receivers it counted
    /// before) every [`LATCH_REFRESH`], and wakes the receivers through `notifier` when more
    /// receivers were counted than the last time.
    fn spawn(
        topic: &str,
        mut refresh: impl FnMut() -> Result<usize, String> + Send + 'static,
        notifier: Option<Notifier<Svc>>,
    ) -> Result<Self, BusError> {
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let name = topic.to_owned();
        let thread = std::thread::Builder::new()
            .name("bus-latch".into())
            .spawn(move || {
                let mut known = 0;
                let mut warned = false;
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                    stopped.recv_timeout(LATCH_REFRESH)
                {
                    let receivers = match refresh() {
                        Ok(n) => n,
                        Err(e) => {
                            if !warned {
                                tracing::warn!(topic = %name, "cannot hand a latched topic's history to a new receiver: {e}");
                                warned = true;
                            }
                            continue;
                        }
                    };
                    if receivers > known
                        && let Some(notifier) = &notifier
                        && let Err(e) = notifier.notify()
                    {
                        tracing::warn!(topic = %name, "cannot wake the receivers of a latched topic: {e:?}");
                    }
                    known = receivers;
                }
            })
            .map_err(|e| BusError::CreatePort {
                topic: topic.to_owned(),
                port: "latched history thread",
                reason: e.to_string(),
            })?;
        Ok(Self {
            stop: Some(stop),
            thread: Some(thread),
        })
    }
}

impl Drop for LatchKeeper {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// How often a new reliable publisher waiting for its receivers' acknowledgements looks whether
/// the process gave its sends up.
const ABANDON_CHECK: Duration = Duration::from_millis(50);

/// Set once the process gives its sends up ([`abandon_blocked_sends`]).
static SENDS_ABANDONED: AtomicBool = AtomicBool::new(false);

/// Makes every reliable send of this process that waits for a full receiver queue give its
/// sample up at once (counted as a delivery timeout), now and from now on: for a device process
/// whose session is gone, whose writer will never take the samples a lossless publisher would
/// otherwise wait for, [`TopicSpec::block_timeout`] per topic.
pub fn abandon_blocked_sends() {
    SENDS_ABANDONED.store(true, Ordering::Relaxed);
}

/// A publisher of one topic. Sequence numbers start at 0 and grow by one per sample sent.
#[derive(Debug)]
pub struct IoxPublisher {
    /// First, so that the thread ends before the ports it uses are dropped.
    _latch: Option<LatchKeeper>,
    spec: TopicSpec,
    service: PubSubService,
    publisher: Arc<IoxPublisherPort>,
    _wake: EventService,
    notifier: Notifier<Svc>,
    _attached: (EventService, Listener<Svc>),
    stats: PublisherStats,
    /// Sequence numbers passed over without a sample ([`IoxPublisher::skip_sequence`]).
    skipped: u64,
    delivery_timeouts: Arc<AtomicU64>,
    /// A receiver's queue stayed full past the block timeout and has not taken a sample since.
    wedged: Arc<AtomicBool>,
}

impl IoxPublisher {
    /// Passes over the next sequence number without sending a sample: a device that joins a
    /// session late (restarted after a crash) numbers its samples as if it had run all along, so
    /// the numbering continues and the receiver counts the samples of the outage as a gap.
    pub fn skip_sequence(&mut self) {
        self.skipped = self.skipped.saturating_add(1);
    }

    /// Sends a sample another publisher sent (on another host, carried here by a link) with its
    /// header as it was: sequence number, device and log times, flags and publish wall time.
    /// Sequence numbers skipped since the previous forward stay a gap the receiver counts.
    /// Returns false, sending nothing, for a sample whose sequence number is not newer than the
    /// last one forwarded (a duplicate or a late repeat).
    pub fn forward(&mut self, header: &SampleHeader, payload: &[u8]) -> Result<bool, BusError> {
        let next = self.next_seq();
        if header.seq < next {
            return Ok(false);
        }
        self.skipped = self.skipped.saturating_add(header.seq - next);
        let len = payload.len();
        let mut sample = self.loan_uninit(len)?;
        *sample.user_header_mut() = SampleHeader {
            seq: header.seq,
            payload_len: len as u64,
            ..*header
        };
        let sample = if len == 0 {
            sample.write_from_fn(|_| 0u8)
        } else {
            sample.write_from_slice(payload)
        };
        self.send_stamped(sample, len, Some(header.publish_wall_ns))?;
        Ok(true)
    }

    /// The sequence number of the next sample.
    fn next_seq(&self) -> u64 {
        self.stats.published.saturating_add(self.skipped)
    }

    /// The sequence number the next sample sent or skipped gets.
    pub fn next_sequence(&self) -> u64 {
        self.next_seq()
    }

    fn check_len(&self, len: usize) -> Result<(), BusError> {
        if len > MAX_PAYLOAD_LEN {
            return Err(BusError::PayloadTooLarge {
                topic: self.spec.name().to_owned(),
                len,
                max: MAX_PAYLOAD_LEN,
            });
        }
        Ok(())
    }

    /// Loans `len` bytes (at least one: the transport has no empty slices; `payload_len` says 0 then).
    fn loan_uninit(
        &self,
        len: usize,
    ) -> Result<SampleMutUninit<Svc, [MaybeUninit<u8>], SampleHeader>, BusError> {
        self.check_len(len)?;
        self.publisher
            .loan_slice_uninit(len.max(1))
            .map_err(|e| BusError::Loan {
                topic: self.spec.name().to_owned(),
                len,
                reason: format!("{e:?}"),
            })
    }

    fn send(
        &mut self,
        sample: SampleMut<Svc, [u8], SampleHeader>,
        len: usize,
    ) -> Result<u64, BusError> {
        self.send_stamped(sample, len, None)
    }

    /// Sends `sample`, stamped with `publish_wall_ns` (a forwarded sample keeps its origin's)
    /// or, when `None`, now.
    fn send_stamped(
        &mut self,
        sample: SampleMut<Svc, [u8], SampleHeader>,
        len: usize,
        publish_wall_ns: Option<i64>,
    ) -> Result<u64, BusError> {
        let seq = self.next_seq();
        let mut sample = sample;
        // Stamped as the sample is handed over, after its payload was written into the loan.
        sample.user_header_mut().publish_wall_ns =
            publish_wall_ns.unwrap_or_else(crate::header::wall_now_ns);
        let delivered = sample.send().map_err(|e| BusError::Send {
            topic: self.spec.name().to_owned(),
            seq,
            reason: format!("{e:?}"),
        })?;
        self.stats.published += 1;
        self.stats.bytes += len as u64;
        if self.wedged.load(Ordering::Relaxed)
            && delivered >= self.service.dynamic_config().number_of_subscribers()
        {
            tracing::info!(
                topic = self.spec.name(),
                "bus receiver is taking samples again"
            );
            self.wedged.store(false, Ordering::Relaxed);
        }
        if delivered == 0 {
            self.stats.sent_without_receiver += 1;
        } else {
            self.notifier.notify().map_err(|e| BusError::Notify {
                topic: self.spec.name().to_owned(),
                reason: format!("{e:?}"),
            })?;
        }
        Ok(seq)
    }
}

impl Publisher for IoxPublisher {
    fn topic(&self) -> &TopicSpec {
        &self.spec
    }

    fn publish_with<F: FnOnce(&mut [u8])>(
        &mut self,
        len: usize,
        times: SampleTimes,
        fill: F,
    ) -> Result<u64, BusError> {
        let mut sample = self.loan_uninit(len)?.write_from_fn(|_| 0u8);
        *sample.user_header_mut() = times.header(self.next_seq(), len);
        fill(&mut sample.payload_mut()[..len]);
        self.send(sample, len)
    }

    fn publish_with_writer<F>(
        &mut self,
        max_len: usize,
        times: SampleTimes,
        write: F,
    ) -> Result<u64, BusError>
    where
        F: FnOnce(&mut SliceWriter<'_>) -> std::io::Result<()>,
    {
        let mut sample = self.loan_uninit(max_len)?;
        let loaned = &mut sample.payload_mut()[..max_len];
        let mut writer = SliceWriter::new(loaned);
        let outcome = write(&mut writer);
        let written = writer.finish();
        if let Err(source) = outcome {
            return Err(BusError::Serialize {
                topic: self.spec.name().to_owned(),
                max_len,
                source,
            });
        }
        // The loan can be longer than `max_len` (an empty payload still loans one byte).
        for byte in &mut sample.payload_mut()[max_len..] {
            byte.write(0);
        }
        *sample.user_header_mut() = times.header(self.next_seq(), written);
        let sample = assume_init(sample);
        self.send(sample, written)
    }

    fn publish_bytes(&mut self, bytes: &[u8], times: SampleTimes) -> Result<u64, BusError> {
        let len = bytes.len();
        let mut sample = self.loan_uninit(len)?;
        *sample.user_header_mut() = times.header(self.next_seq(), len);
        let sample = if len == 0 {
            sample.write_from_fn(|_| 0u8)
        } else {
            sample.write_from_slice(bytes)
        };
        self.send(sample, len)
    }

    fn receivers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    fn stats(&self) -> PublisherStats {
        PublisherStats {
            delivery_timeouts: self.delivery_timeouts.load(Ordering::Relaxed),
            ..self.stats
        }
    }
}

/// Marks a loaned sample whose payload has been completely written as initialised.
#[allow(unsafe_code)]
fn assume_init(
    sample: SampleMutUninit<Svc, [MaybeUninit<u8>], SampleHeader>,
) -> SampleMut<Svc, [u8], SampleHeader> {
    // SAFETY: the only caller, `publish_with_writer`, has initialised every byte of the loan:
    // `SliceWriter::finish` writes the bytes of `..max_len` the writer did not, and the loop after it
    // writes everything past `max_len`.
    unsafe { sample.assume_init() }
}

#[derive(Debug)]
struct Wake {
    _service: EventService,
    listener: Listener<Svc>,
    _attached: EventService,
    ack: Notifier<Svc>,
}

impl Wake {
    /// Consumes pending wake-ups; returns whether a new publisher said hello.
    fn consume(&self, domain: &BusDomain) -> Result<bool, BusError> {
        let mut hello = false;
        self.listener
            .try_wait(|activation| hello |= activation.id == HELLO_EVENT)
            .map_err(|e| BusError::Wait {
                domain: domain.name().to_owned(),
                reason: format!("{e:?}"),
            })?;
        Ok(hello)
    }

    /// Tells waiting reliable publishers that this receiver has attached to them (call after a drain).
    fn acknowledge(&self, domain: &BusDomain) -> Result<(), BusError> {
        self.ack.notify().map(|_| ()).map_err(|e| BusError::Wait {
            domain: domain.name().to_owned(),
            reason: format!("cannot acknowledge new publishers: {e:?}"),
        })
    }
}

#[derive(Debug)]
struct KnownPublisher {
    publisher_id: UniquePublisherId,
    node_id: UniqueNodeId,
    peer: PeerInfo,
}

#[derive(Debug)]
struct TopicPort {
    service: PubSubService,
    subscriber: IoxSubscriberPort,
    tracker: SeqTracker<UniquePublisherId>,
    known: Vec<KnownPublisher>,
}

#[derive(Debug)]
struct ReceiverState {
    domain: BusDomain,
    config: Config,
    specs: Vec<TopicSpec>,
    ports: Vec<TopicPort>,
    stats: Vec<TopicStats>,
    liveness_interval: Duration,
    last_liveness: Option<Instant>,
}

type Handler<'h> = dyn FnMut(BusEvent<'_>) -> ControlFlow<()> + 'h;

impl ReceiverState {
    /// Takes every queued sample of every topic, round-robin one queue's worth per topic and round, so a
    /// busy camera cannot starve the other topics. Returns the samples delivered and whether the handler
    /// asked to stop.
    fn drain(&mut self, on_event: &mut Handler<'_>) -> Result<(usize, ControlFlow<()>), BusError> {
        let mut total = 0;
        let mut first_round = true;
        loop {
            let mut round = 0;
            for (topic, port) in self.ports.iter_mut().enumerate() {
                let stats = &mut self.stats[topic];
                let mut taken = 0;
                while taken < stats.queue_capacity.max(1) {
                    let sample = port.subscriber.receive().map_err(|e| BusError::Receive {
                        topic: stats.topic.clone(),
                        reason: format!("{e:?}"),
                    })?;
                    let Some(sample) = sample else { break };
                    taken += 1;
                    let header = *sample.user_header();
                    let payload = sample.payload();
                    let Some(payload) = crate::header::payload_of(&header, payload) else {
                        stats.malformed += 1;
                        tracing::warn!(
                            topic = %stats.topic,
                            seq = header.seq,
                            payload_len = header.payload_len,
                            slice_len = payload.len(),
                            "bus sample claims more payload than it carries; skipped"
                        );
                        continue;
                    };
                    port.tracker
                        .observe(stats, sample.origin(), header.seq, payload.len());
                    let flow = on_event(BusEvent::Sample {
                        topic,
                        header,
                        payload,
                    });
                    if flow.is_break() {
                        return Ok((total + round + taken, flow));
                    }
                }
                if first_round {
                    stats.queue_high_water = stats.queue_high_water.max(taken);
                }
                round += taken;
            }
            first_round = false;
            total += round;
            if round == 0 {
                return Ok((total, ControlFlow::Continue(())));
            }
        }
    }

    fn liveness_due(&self) -> bool {
        self.last_liveness
            .is_none_or(|t| t.elapsed() >= self.liveness_interval)
    }

    /// Compares every topic's connected publishers with the domain's node list: reports publishers that
    /// joined, left cleanly, or whose process died, then removes the stale resources of dead nodes.
    fn check_liveness(&mut self, on_event: &mut Handler<'_>) -> Result<ControlFlow<()>, BusError> {
        self.last_liveness = Some(Instant::now());
        let mut nodes: Vec<(UniqueNodeId, bool, PeerInfo)> = Vec::new();
        let mut dead_views = Vec::new();
        Node::<Svc>::list(&self.config, |state| {
            match state {
                NodeState::Alive(view) => {
                    nodes.push((*view.id(), false, peer_info(view.details())));
                }
                NodeState::Dead(view) => {
                    nodes.push((*view.id(), true, peer_info(view.details())));
                    dead_views.push(view);
                }
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::Liveness {
            domain: self.domain.name().to_owned(),
            reason: format!("{e:?}"),
        })?;

        let mut flow = ControlFlow::Continue(());
        for (topic, port) in self.ports.iter_mut().enumerate() {
            let stats = &mut self.stats[topic];
            let mut current: Vec<(UniquePublisherId, UniqueNodeId)> = Vec::new();
            port.service.dynamic_config().list_publishers(|details| {
                current.push((details.publisher_id, details.node_id));
                CallbackProgression::Continue
            });
            for &(publisher_id, node_id) in &current {
                if port.known.iter().any(|k| k.publisher_id == publisher_id) {
                    continue;
                }
                let peer = nodes
                    .iter()
                    .find(|(id, _, _)| *id == node_id)
                    .map(|(_, _, peer)| peer.clone())
                    .unwrap_or_default();
                tracing::debug!(topic = %stats.topic, node = %peer.node_name, "bus publisher joined");
                port.known.push(KnownPublisher {
                    publisher_id,
                    node_id,
                    peer: peer.clone(),
                });
                flow = on_event(BusEvent::PublisherJoined { topic, peer });
            }
            let mut kept = Vec::with_capacity(port.known.len());
            for known in port.known.drain(..) {
                let dead = nodes
                    .iter()
                    .any(|(id, dead, _)| *id == known.node_id && *dead);
                let connected = current.iter().any(|(id, _)| *id == known.publisher_id);
                if dead {
                    tracing::warn!(topic = %stats.topic, node = %known.peer.node_name,
                        pid = ?known.peer.pid, "bus publisher process died");
                    stats.publishers_died += 1;
                    port.tracker.forget(known.publisher_id);
                    flow = on_event(BusEvent::PublisherDied {
                        topic,
                        peer: known.peer,
                    });
                } else if !connected {
                    tracing::debug!(topic = %stats.topic, node = %known.peer.node_name, "bus publisher left");
                    port.tracker.forget(known.publisher_id);
                    flow = on_event(BusEvent::PublisherLeft {
                        topic,
                        peer: known.peer,
                    });
                } else {
                    kept.push(known);
                }
            }
            port.known = kept;
            stats.publishers_alive = port.known.len();
        }

        for view in dead_views {
            let node = peer_info(view.details()).node_name;
            if let Err(e) = view.try_remove_stale_resources() {
                tracing::warn!(domain = %self.domain.name(), node = %node,
                    "cannot remove the stale bus resources of a dead node: {e:?}");
            }
        }
        Ok(flow)
    }
}

fn step(
    wake: &Wake,
    state: &mut ReceiverState,
    on_event: &mut Handler<'_>,
) -> Result<(usize, ControlFlow<()>), BusError> {
    let hello = wake.consume(&state.domain)?;
    let (n, flow) = state.drain(on_event)?;
    if hello {
        wake.acknowledge(&state.domain)?;
    }
    if flow.is_break() || !(hello || state.liveness_due()) {
        return Ok((n, flow));
    }
    Ok((n, state.check_liveness(on_event)?))
}

fn peer_info(details: &Option<iceoryx2::node::NodeDetails>) -> PeerInfo {
    match details {
        Some(d) => PeerInfo {
            node_name: d.name().as_str().to_owned(),
            pid: Some(d.process_id().value()),
        },
        None => PeerInfo::default(),
    }
}

/// A receiver of many topics. Samples are handed to the handler straight out of shared memory, as
/// `&[u8]` borrowed from the sample, which is released when the handler returns.
#[derive(Debug)]
pub struct IoxReceiver {
    wake: Wake,
    state: ReceiverState,
}

impl IoxReceiver {
    fn wait_err(&self, reason: String) -> BusError {
        BusError::Wait {
            domain: self.state.domain.name().to_owned(),
            reason,
        }
    }

    /// Consumes pending wake-ups, drains all topics (which attaches new publishers), acknowledges new
    /// publishers and checks liveness when one said hello or a check is due.
    fn step(&mut self, on_event: &mut Handler<'_>) -> Result<(usize, ControlFlow<()>), BusError> {
        step(&self.wake, &mut self.state, on_event)
    }
}

impl Receiver for IoxReceiver {
    fn topics(&self) -> &[TopicSpec] {
        &self.state.specs
    }

    fn poll<F: FnMut(BusEvent<'_>)>(&mut self, mut on_event: F) -> Result<usize, BusError> {
        let mut handler = |e: BusEvent<'_>| {
            on_event(e);
            ControlFlow::Continue(())
        };
        Ok(self.step(&mut handler)?.0)
    }

    fn wait<F: FnMut(BusEvent<'_>)>(
        &mut self,
        timeout: Duration,
        mut on_event: F,
    ) -> Result<usize, BusError> {
        let mut handler = |e: BusEvent<'_>| {
            on_event(e);
            ControlFlow::Continue(())
        };
        let (n, _) = self.step(&mut handler)?;
        if n > 0 {
            return Ok(n);
        }
        let until_liveness = self
            .state
            .last_liveness
            .map(|t| self.state.liveness_interval.saturating_sub(t.elapsed()))
            .unwrap_or(Duration::ZERO);
        let timeout = timeout.min(until_liveness.max(Duration::from_millis(1)));
        {
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<Svc>()
                .map_err(|e| self.wait_err(format!("{e:?}")))?;
            let _guard = waitset
                .attach_notification(&self.wake.listener)
                .map_err(|e| self.wait_err(format!("{e:?}")))?;
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
                .map_err(|e| self.wait_err(format!("{e:?}")))?;
        }
        Ok(self.step(&mut handler)?.0)
    }

    fn run<F: FnMut(BusEvent<'_>) -> ControlFlow<()>>(
        &mut self,
        mut on_event: F,
    ) -> Result<RunEnd, BusError> {
        let domain = self.state.domain.name().to_owned();
        let wait_err = |reason: String| BusError::Wait {
            domain: domain.clone(),
            reason,
        };
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| wait_err(format!("{e:?}")))?;
        let wake_guard = waitset
            .attach_notification(&self.wake.listener)
            .map_err(|e| wait_err(format!("{e:?}")))?;
        let tick_guard = waitset
            .attach_interval(self.state.liveness_interval)
            .map_err(|e| wait_err(format!("{e:?}")))?;

        // Samples queued before the wait started would not raise a new wake-up.
        self.state.last_liveness = None;
        if step(&self.wake, &mut self.state, &mut on_event)?
            .1
            .is_break()
        {
            return Ok(RunEnd::Stopped);
        }

        let mut failure: Option<BusError> = None;
        let wake = &self.wake;
        let state = &mut self.state;
        let outcome = waitset.wait_and_process(|id| {
            let mut run_step = || -> Result<ControlFlow<()>, BusError> {
                let mut flow = ControlFlow::Continue(());
                if id.has_event_from(&wake_guard) {
                    flow = step(wake, state, &mut on_event)?.1;
                }
                if flow.is_continue() && id.has_event_from(&tick_guard) {
                    state.last_liveness = None;
                    flow = step(wake, state, &mut on_event)?.1;
                    if flow.is_continue() {
                        flow = on_event(BusEvent::Tick);
                    }
                }
                Ok(flow)
            };
            match run_step() {
                Ok(ControlFlow::Continue(())) => CallbackProgression::Continue,
                Ok(ControlFlow::Break(())) => CallbackProgression::Stop,
                Err(e) => {
                    failure = Some(e);
                    CallbackProgression::Stop
                }
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        match outcome.map_err(|e| wait_err(format!("{e:?}")))? {
            WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {
                Ok(RunEnd::Stopped)
            }
            WaitSetRunResult::Interrupt => Ok(RunEnd::Interrupted),
            WaitSetRunResult::TerminationRequest => Ok(RunEnd::TerminationRequested),
        }
    }

    fn check_liveness<F: FnMut(BusEvent<'_>)>(&mut self, mut on_event: F) -> Result<(), BusError> {
        let mut handler = |e: BusEvent<'_>| {
            on_event(e);
            ControlFlow::Continue(())
        };
        // Deliver what the dying publishers sent before their resources are removed.
        self.state.last_liveness = None;
        let _ = self.step(&mut handler)?;
        Ok(())
    }

    fn stats(&self) -> &[TopicStats] {
        &self.state.stats
    }
}

/// What [`remove_domain_files`] and [`remove_stale_domains`] found and removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DomainCleanup {
    /// Nodes of the domain still alive (nothing is removed then).
    pub alive_nodes: usize,
    /// Dead nodes whose stale resources were removed.
    pub dead_nodes: usize,
    /// Files of the domain removed afterwards (shared memory, events, node records).
    pub files_removed: usize,
    /// Bytes those files held (their size before removal; shared memory is freed with them).
    pub bytes_freed: u64,
}

impl DomainCleanup {
    fn add(&mut self, other: DomainCleanup) {
        self.alive_nodes += other.alive_nodes;
        self.dead_nodes += other.dead_nodes;
        self.files_removed += other.files_removed;
        self.bytes_freed += other.bytes_freed;
    }
}

/// The directories iceoryx2 keeps a domain's files in: `/dev/shm` (shared memory), its root
/// directory, and the root's `services/` and `nodes/` trees (one directory per node).
fn domain_dirs(config: &Config) -> Vec<std::path::PathBuf> {
    let root = std::path::PathBuf::from(config.global.root_path().to_string());
    let mut dirs = vec![
        std::path::PathBuf::from("/dev/shm"),
        root.clone(),
        root.join("services"),
        root.join("nodes"),
    ];
    if let Ok(entries) = std::fs::read_dir(root.join("nodes")) {
        dirs.extend(
            entries
                .flatten()
                .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
                .map(|e| e.path()),
        );
    }
    dirs
}

/// Lists the domain's nodes: (alive or inaccessible, dead views).
fn domain_nodes(
    domain: &BusDomain,
    config: &Config,
) -> Result<(usize, Vec<iceoryx2::node::DeadNodeView<Svc>>), BusError> {
    let mut alive = 0;
    let mut dead = Vec::new();
    Node::<Svc>::list(config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            // Another user's node, or one being set up or cleaned up: not ours to judge.
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => alive += 1,
            NodeState::Dead(view) => dead.push(view),
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::Liveness {
        domain: domain.name().to_owned(),
        reason: format!("{e:?}"),
    })?;
    Ok((alive, dead))
}

/// Whether `name` belongs to the domain of `prefix`: it starts with it, and with no longer prefix
/// of `others` (a domain `a_b` shares the prefix of domain `a`).
fn owned_by(name: &str, prefix: &str, others: &[String]) -> bool {
    name.starts_with(prefix)
        && !others
            .iter()
            .any(|o| o.len() > prefix.len() && name.starts_with(o.as_str()))
}

/// The domain's files: how many, and their bytes.
fn count_prefixed(config: &Config, prefix: &str, others: &[String]) -> (usize, u64) {
    let (mut files, mut bytes) = (0, 0);
    for dir in domain_dirs(config) {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            if owned_by(&entry.file_name().to_string_lossy(), prefix, others)
                && entry.file_type().is_ok_and(|t| t.is_file())
            {
                files += 1;
                bytes += entry.metadata().map(|m| m.len()).unwrap_or(0);
            }
        }
    }
    (files, bytes)
}

/// Removes every file of the domain of `prefix` (see [`owned_by`]) in its directories, then
/// node directories left empty.
fn remove_prefixed(config: &Config, prefix: &str, others: &[String]) -> (usize, u64) {
    let (mut files, mut bytes) = (0, 0);
    let nodes_dir = std::path::PathBuf::from(config.global.root_path().to_string()).join("nodes");
    for dir in domain_dirs(config) {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut emptied = true;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let ours = owned_by(&name, prefix, others);
            let is_file = entry.file_type().is_ok_and(|t| t.is_file());
            if !(ours && is_file) {
                emptied = false;
                continue;
            }
            let len = entry.metadata().map(|m| m.len()).unwrap_or(0);
            if std::fs::remove_file(entry.path()).is_ok() {
                files += 1;
                bytes += len;
            } else {
                emptied = false;
            }
        }
        // A node's directory holds that node's files only: once they are gone it goes too.
        if emptied && dir.parent() == Some(nodes_dir.as_path()) {
            let _ = std::fs::remove_dir(&dir);
        }
    }
    (files, bytes)
}

/// Removes what a finished domain left behind: the stale resources of its dead nodes, then every
/// remaining file named with the domain's prefix in `/dev/shm` and iceoryx2's root directory
/// (iceoryx2 keeps a few, e.g. one 16-byte management file per domain, which would otherwise pile
/// up, one per session). Does nothing while a node of the domain is alive. Domain names that
/// extend this one with `_...` share its prefix: use it for domains unique to one run.
pub fn remove_domain_files(domain: &BusDomain) -> Result<DomainCleanup, BusError> {
    remove_domain_files_except(domain, &[])
}

fn remove_domain_files_except(
    domain: &BusDomain,
    others: &[String],
) -> Result<DomainCleanup, BusError> {
    let config = domain_config(domain)?;
    let mut report = DomainCleanup::default();
    let (alive, dead) = domain_nodes(domain, &config)?;
    report.alive_nodes = alive;
    if report.alive_nodes > 0 {
        return Ok(report);
    }
    let prefix = domain.file_prefix();
    let (files_before, bytes_before) = count_prefixed(&config, &prefix, others);
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            report.dead_nodes += 1;
        }
    }
    remove_prefixed(&config, &prefix, others);
    // Counted before and after: iceoryx2's dead-node cleanup removes most of them itself.
    let (files_after, bytes_after) = count_prefixed(&config, &prefix, others);
    report.files_removed = files_before.saturating_sub(files_after);
    report.bytes_freed = bytes_before.saturating_sub(bytes_after);
    tracing::debug!(domain = %domain.name(), ?report, "bus domain cleaned up");
    Ok(report)
}

/// The domain prefix (`flexrec_<domain>_`) a file of iceoryx2 is named with, if it is one of
/// flexrec's: iceoryx2 appends to the prefix a 40-digit hex service hash, a decimal id of 20 or
/// more digits (node, port and event ids) or `node.details`.
fn prefix_of(file_name: &str) -> Option<&str> {
    let rest = file_name.strip_prefix("flexrec_")?;
    let base = "flexrec_".len();
    for (i, _) in rest.match_indices('_') {
        let tail = &rest[i + 1..];
        let hex = tail.len() >= 40
            && tail.as_bytes()[..40].iter().all(u8::is_ascii_hexdigit)
            && tail
                .as_bytes()
                .get(40)
                .is_none_or(|b| *b == b'_' || *b == b'.');
        let digits = tail.bytes().take_while(u8::is_ascii_digit).count();
        let id = digits >= 20
            && tail
                .as_bytes()
                .get(digits)
                .is_none_or(|b| *b == b'_' || *b == b'.');
        if hex || id || tail == "node.details" {
            return Some(&file_name[..base + i + 1]);
        }
    }
    None
}

/// Domains with no file younger than this and no node at all are left alone (their first
/// process may be starting).
const FRESH_DOMAIN: Duration = Duration::from_secs(2);

/// Removes the files of every flexrec bus domain on this host whose processes are all dead
/// (iceoryx2's dead-node cleanup, then the domain's remaining files, as
/// [`remove_domain_files`]), for example what a killed session left in `/dev/shm`. A domain
/// with a live (or inaccessible) node is left alone, and so is a domain without any node whose
/// files are younger than two seconds (its first process may be starting). Returns the sum over
/// the domains cleaned, with `alive_nodes` the live nodes of the domains left alone.
pub fn remove_stale_domains() -> Result<DomainCleanup, BusError> {
    let config = Config::default();
    let mut prefixes: BTreeMap<String, SystemTime> = BTreeMap::new();
    for dir in domain_dirs(&config) {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let Some(prefix) = prefix_of(&name.to_string_lossy()).map(str::to_owned) else {
                continue;
            };
            let modified = entry
                .metadata()
                .and_then(|m| m.modified())
                .unwrap_or(SystemTime::UNIX_EPOCH);
            let newest = prefixes.entry(prefix).or_insert(modified);
            *newest = (*newest).max(modified);
        }
    }
    let all: Vec<String> = prefixes.keys().cloned().collect();
    let mut total = DomainCleanup::default();
    let mut domains = 0;
    for (prefix, newest) in &prefixes {
        let name = &prefix["flexrec_".len()..prefix.len() - 1];
        let Ok(domain) = BusDomain::new(name) else {
            continue;
        };
        let config = domain_config(&domain)?;
        let (alive, dead) = domain_nodes(&domain, &config)?;
        let fresh = newest.elapsed().unwrap_or_default() < FRESH_DOMAIN;
        if alive > 0 || (dead.is_empty() && fresh) {
            total.alive_nodes += alive;
            continue;
        }
        drop(dead);
        let report = remove_domain_files_except(&domain, &all)?;
        if report.files_removed > 0 || report.dead_nodes > 0 {
            domains += 1;
            tracing::debug!(domain = name, ?report, "stale bus domain removed");
        }
        total.add(report);
    }
    tracing::debug!(domains, ?total, "stale bus domains cleaned up");
    Ok(total)
}

/// Bus nodes (receiving processes) subscribed to at least one of the `publishers`' topics.
pub fn receiver_nodes(publishers: &[&IoxPublisher]) -> usize {
    let mut nodes: Vec<UniqueNodeId> = Vec::new();
    for publisher in publishers {
        publisher
            .service
            .dynamic_config()
            .list_subscribers(|details| {
                if !nodes.contains(&details.node_id) {
                    nodes.push(details.node_id);
                }
                CallbackProgression::Continue
            });
    }
    nodes.len()
}

/// The start-up handshake for receivers that subscribed after the `publishers` were created: says
/// hello on the domain and waits until `receivers` acknowledgements arrived (a receiver
/// acknowledges after a drain, which attaches it to every publisher that existed when the drain
/// began) or `timeout` passed. Runs two rounds, so an acknowledgement of an earlier hello that
/// arrives late cannot stand in for a receiver that has not attached yet. Returns the
/// acknowledgements of the last round; fewer than `receivers` means the timeout passed.
pub fn handshake(
    publishers: &[&IoxPublisher],
    receivers: usize,
    timeout: Duration,
) -> Result<u64, BusError> {
    let Some(first) = publishers.first() else {
        return Ok(0);
    };
    let topic = first.spec.name();
    let listener = &first._attached.1;
    let listen_err = |e: String| BusError::CreatePort {
        topic: topic.to_owned(),
        port: "listener",
        reason: e,
    };
    let mut acks = 0u64;
    for _round in 0..2 {
        for p in publishers {
            p._attached
                .1
                .try_wait(|_| {})
                .map_err(|e| listen_err(format!("{e:?}")))?;
        }
        first
            .notifier
            .notify_with_custom_event_id(HELLO_EVENT)
            .map_err(|e| BusError::Notify {
                topic: topic.to_owned(),
                reason: format!("{e:?}"),
            })?;
        let deadline = Instant::now() + timeout;
        acks = 0;
        while acks < receivers as u64 {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(acks);
            }
            listener
                .timed_wait(|activation| acks += activation.count, left)
                .map_err(|e| listen_err(format!("{e:?}")))?;
        }
    }
    Ok(acks)
}

/// A topic of the domain that someone opened but the caller does not receive
/// ([`IoxTransport::other_topics`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OtherTopic {
    /// The topic (the service name without its `flexrec` prefix).
    pub topic: String,
    /// The names of the live nodes on its service.
    pub nodes: Vec<String>,
}

impl IoxTransport {
    /// The topic services of this domain other than `known`'s and the bus's own (`~` names):
    /// what a process published under a topic the caller does not record. A service whose
    /// details cannot be read (being created or removed) is left out.
    pub fn other_topics(&self, known: &[TopicSpec]) -> Result<Vec<OtherTopic>, BusError> {
        use iceoryx2::service::Service as _;
        let known: Vec<String> = known.iter().map(TopicSpec::service_name).collect();
        let mut out = Vec::new();
        Svc::list(&self.config, |service| {
            let name = service.static_details.name().as_str();
            let pubsub = matches!(
                service.static_details.messaging_pattern(),
                iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(_)
            );
            if pubsub
                && !name.contains('~')
                && !known.iter().any(|k| k == name)
                && let Some(topic) = name.strip_prefix(crate::topic::SERVICE_PREFIX)
            {
                let nodes = service
                    .dynamic_details
                    .as_ref()
                    .map(|d| {
                        d.nodes
                            .iter()
                            .filter_map(|n| match n {
                                NodeState::Alive(view) => Some(peer_info(view.details()).node_name),
                                _ => None,
                            })
                            .filter(|n| n != &self.node_name)
                            .collect()
                    })
                    .unwrap_or_default();
                out.push(OtherTopic {
                    topic: topic.to_owned(),
                    nodes,
                });
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::Liveness {
            domain: self.domain.name().to_owned(),
            reason: format!("listing the domain's services: {e:?}"),
        })?;
        Ok(out)
    }
}

/// The service name of a domain's announcement `name`.
fn announce_service(name: &str) -> String {
    format!("flexrec/~announce/{name}")
}

type AnnounceService = publish_subscribe::PortFactory<Svc, [u8], ()>;

impl IoxTransport {
    fn open_announce(&self, name: &str) -> Result<AnnounceService, BusError> {
        let service = announce_service(name);
        let open_err = |reason: String| BusError::OpenService {
            topic: format!("announcement {name}"),
            service: service.clone(),
            reason,
        };
        let service_name = ServiceName::new(&service).map_err(|e| open_err(format!("{e:?}")))?;
        self.node
            .service_builder(&service_name)
            .publish_subscribe::<[u8]>()
            .enable_safe_overflow(true)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .max_publishers(1)
            .max_subscribers(WAKE_MAX_LISTENERS)
            .open_or_create()
            .map_err(|e| open_err(format!("{e:?}")))
    }

    /// Publishes `bytes` as the domain's announcement `name` (for example what a player is about to
    /// publish): every listener gets it, also one that starts listening later (within
    /// [`LATCH_REFRESH`], or at once on [`IoxAnnouncer::refresh`]), while the returned announcer
    /// lives. One announcer per name and domain.
    pub fn announce(&self, name: &str, bytes: &[u8]) -> Result<IoxAnnouncer, BusError> {
        let service = self.open_announce(name)?;
        let topic = format!("announcement {name}");
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(bytes.len().max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| BusError::CreatePort {
                topic: topic.clone(),
                port: "publisher",
                reason: if service.dynamic_config().number_of_publishers() > 0 {
                    format!("another process announces {name} on this domain ({e:?})")
                } else {
                    format!("{e:?}")
                },
            })?;
        let sample = publisher
            .loan_slice_uninit(bytes.len().max(1))
            .map_err(|e| BusError::Loan {
                topic: topic.clone(),
                len: bytes.len(),
                reason: format!("{e:?}"),
            })?;
        let sample = if bytes.is_empty() {
            sample.write_from_fn(|_| 0u8)
        } else {
            sample.write_from_slice(bytes)
        };
        sample.send().map_err(|e| BusError::Send {
            topic: topic.clone(),
            seq: 0,
            reason: format!("{e:?}"),
        })?;
        let publisher = Arc::new(publisher);
        let (port, counted) = (Arc::clone(&publisher), self.open_announce(name)?);
        let keeper = LatchKeeper::spawn(
            &topic,
            move || {
                use iceoryx2::port::update_connections::UpdateConnections as _;
                let listeners = counted.dynamic_config().number_of_subscribers();
                port.update_connections()
                    .map(|()| listeners)
                    .map_err(|e| format!("{e:?}"))
            },
            None,
        )?;
        Ok(IoxAnnouncer {
            _keeper: keeper,
            topic,
            service,
            publisher,
        })
    }

    /// Listens for the domain's announcement `name` ([`IoxTransport::announce`]); also counts as a
    /// listener the announcer sees ([`IoxAnnouncer::listeners`]) while it lives.
    pub fn announcement_listener(&self, name: &str) -> Result<IoxAnnouncementListener, BusError> {
        let service = self.open_announce(name)?;
        let topic = format!("announcement {name}");
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| BusError::CreatePort {
                topic: topic.clone(),
                port: "subscriber",
                reason: format!("{e:?}"),
            })?;
        Ok(IoxAnnouncementListener {
            topic,
            _service: service,
            subscriber,
        })
    }
}

/// The sending end of a domain's announcement.
#[derive(Debug)]
pub struct IoxAnnouncer {
    /// First, so that the thread ends before the port it uses is dropped.
    _keeper: LatchKeeper,
    topic: String,
    service: AnnounceService,
    publisher: Arc<iceoryx2::port::publisher::Publisher<Svc, [u8], ()>>,
}

impl IoxAnnouncer {
    /// Hands the announcement to listeners that started listening since the last call.
    pub fn refresh(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections as _;
        self.publisher
            .update_connections()
            .map_err(|e| BusError::Send {
                topic: self.topic.clone(),
                seq: 0,
                reason: format!("{e:?}"),
            })
    }

    /// Listeners currently listening.
    pub fn listeners(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// The receiving end of a domain's announcement.
#[derive(Debug)]
pub struct IoxAnnouncementListener {
    topic: String,
    _service: AnnounceService,
    subscriber: iceoryx2::port::subscriber::Subscriber<Svc, [u8], ()>,
}

impl IoxAnnouncementListener {
    /// The announcement, if one arrived since the last call.
    pub fn try_take(&self) -> Result<Option<Vec<u8>>, BusError> {
        let sample = self.subscriber.receive().map_err(|e| BusError::Receive {
            topic: self.topic.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok(sample.map(|s| s.payload().to_vec()))
    }
}
