//! The recording host's end: zenoh samples onto the local bus, headers unchanged.

use crate::{LinkError, LinkTopic, Result, key_topic, topic_key, wire};
use flexrec_bus::{BusDomain, IoxPublisher, IoxTransport, Publisher, Transport};
use flexrec_schemas::builtin_interfaces::Time;
use flexrec_schemas::flexrec_msgs::LinkCounters;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The most bytes (wire form) of samples the link has delivered that wait for the forwarding
/// thread: past it zenoh's delivery waits (as a full bounded queue makes it), which pushes back
/// to the sender, so a peer that sends faster than the downlink checks and forwards makes this
/// host hold no more than this (and one message of at most zenoh's `max_message_size`).
pub const INBOX_BYTES: usize = 64 << 20;

/// What a sample waiting in the inbox is counted as on top of its payload, bytes: its key
/// expression, its fields and zenoh's buffer of it (so a flood of empty samples is bounded too,
/// to at most 65 536 of them).
const INBOX_SAMPLE_OVERHEAD: usize = 1024;

/// At most this many latency readings are kept per link (about 20 min of the Kinect PC's
/// streams); later samples are counted but not timed.
const MAX_LATENCIES: usize = 1 << 20;

/// What a [`Downlink`] received from one remote host.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinkFigures {
    /// Samples published onto the local bus.
    pub samples: u64,
    /// Bytes received (wire form).
    pub bytes: u64,
    /// Samples that were not a sample (bad header, wrong size): counted, logged, skipped.
    pub malformed: u64,
    /// Samples on a key under the prefix that names no topic of the link.
    pub unknown_topic: u64,
    /// Samples whose sequence number was not newer than the last one of their topic.
    pub duplicates: u64,
    /// Publish-to-forward latency of each sample, µs: this host's wall clock at the forward
    /// minus the sending host's wall clock at its bus publish (so it includes the two clocks'
    /// offset when they are not synchronised).
    latencies_us: Vec<u32>,
    /// The last sequence number forwarded, per topic.
    pub last_seq: HashMap<String, u64>,
    /// Silences of the link longer than [`OUTAGE_GAP`] while it carried streams.
    pub outages: Vec<LinkOutage>,
    /// When the last sample arrived (this host's monotonic clock).
    pub last_arrival: Option<Instant>,
}

/// A stretch without any sample arriving: the link (or the far host) was down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkOutage {
    /// This host's wall clock at the last sample before it, ns since the Unix epoch.
    pub from_wall_ns: i64,
    /// How long no sample arrived, s.
    pub duration_s: f64,
}

/// A link that carries 30 Hz streams and delivers nothing for this long is counted as out.
pub const OUTAGE_GAP: Duration = Duration::from_secs(1);

impl LinkFigures {
    /// The `q` quantile (0..=1) of the publish-to-forward latency, ms; `None` before a sample.
    pub fn latency_ms(&self, q: f64) -> Option<f64> {
        if self.latencies_us.is_empty() {
            return None;
        }
        let mut values = self.latencies_us.clone();
        let i = ((values.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        let (_, v, _) = values.select_nth_unstable(i);
        Some(*v as f64 * 1e-3)
    }

    /// The figures as the `links` entry of `host` in `/flexrec/stream_status`.
    pub fn counters(&self, host: &str) -> LinkCounters {
        let silent_s = self
            .last_arrival
            .map_or(0.0, |at| at.elapsed().as_secs_f64());
        LinkCounters {
            host: host.to_string(),
            samples: self.samples,
            bytes: self.bytes,
            latency_p50_ms: self.latency_ms(0.5).unwrap_or(f64::NAN),
            latency_p99_ms: self.latency_ms(0.99).unwrap_or(f64::NAN),
            malformed: self.malformed,
            unknown_topic: self.unknown_topic,
            duplicates: self.duplicates,
            outage_start: self
                .outages
                .iter()
                .map(|o| Time::from_ns(o.from_wall_ns))
                .collect(),
            outage_duration_s: self.outages.iter().map(|o| o.duration_s).collect(),
            // Under a second is a sample still on its way, not a silence.
            silent_s: if silent_s >= OUTAGE_GAP.as_secs_f64() {
                silent_s
            } else {
                0.0
            },
        }
    }

    /// One line for the file's stream status.
    pub fn summary(&self) -> String {
        let ms = |v: Option<f64>| v.map_or("unknown".to_string(), |v| format!("{v:.2}"));
        let outages: Vec<String> = self
            .outages
            .iter()
            .map(|o| format!("{:.2}s@{}", o.duration_s, o.from_wall_ns))
            .collect();
        format!(
            "samples={} bytes={} latency_p50_ms={} latency_p99_ms={} malformed={} unknown_topic={} duplicates={} outages={} outage_list={}",
            self.samples,
            self.bytes,
            ms(self.latency_ms(0.5)),
            ms(self.latency_ms(0.99)),
            self.malformed,
            self.unknown_topic,
            self.duplicates,
            self.outages.len(),
            if outages.is_empty() {
                "none".to_string()
            } else {
                outages.join(",")
            }
        )
    }
}

/// Subscribes to a remote host's topics and publishes every sample onto this host's bus with
/// its header unchanged, on a thread of its own.
#[derive(Debug)]
pub struct Downlink {
    name: String,
    stop: Arc<AtomicBool>,
    figures: Arc<Mutex<LinkFigures>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

/// How long after the writer subscribed to a new publisher it attaches (its next drain).
const ATTACH_LINGER: Duration = Duration::from_millis(100);

impl Downlink {
    /// Creates the bus publishers of `topics` on `domain` (node `name`), waits until a receiver
    /// (the writer) is attached to each, or `attach_timeout`, then subscribes to the topics' keys
    /// under `prefix`: the sending side's publications match from then on. A payload that does
    /// not decode as its topic's message type is counted as malformed and not forwarded.
    ///
    /// On a reliable topic a forward waits while the writer's queue is full, so a burst (what
    /// the sending host spooled during an outage) reaches the writer only as fast as it takes
    /// it: the samples behind it wait in the subscriber's queue, then in zenoh's, then in the
    /// sending host's spool, and none is overwritten on the bus.
    pub fn start(
        session: &zenoh::Session,
        prefix: &str,
        domain: &BusDomain,
        name: &str,
        topics: &[LinkTopic],
        attach_timeout: Duration,
    ) -> Result<Self> {
        let transport = IoxTransport::new(domain, name)?;
        let mut publishers: HashMap<String, Forward> = HashMap::new();
        for t in topics {
            topic_key(prefix, t.spec.name())?;
            publishers.insert(
                t.spec.name().to_string(),
                Forward {
                    publisher: transport.publisher(&t.spec)?,
                    type_name: t.type_name.clone(),
                    max_bytes: t.max_bytes,
                },
            );
        }
        let deadline = Instant::now() + attach_timeout;
        loop {
            let missing: Vec<&str> = publishers
                .iter()
                .filter(|(_, p)| p.publisher.receivers() == 0)
                .map(|(t, _)| t.as_str())
                .collect();
            if missing.is_empty() {
                break;
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout {
                    what: format!("the writer subscribing to {}", missing.join(", ")),
                    waited_s: attach_timeout.as_secs_f64(),
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(ATTACH_LINGER);
        let key = format!("{prefix}/**");
        let inbox = Arc::new(Inbox::new(INBOX_BYTES));
        let subscriber = session
            .declare_subscriber(key.clone())
            .callback({
                let inbox = inbox.clone();
                move |sample| inbox.push(sample)
            })
            .wait()
            .map_err(|e| LinkError::Zenoh {
                what: "subscriber",
                key: key.clone(),
                reason: e.to_string(),
            })?;
        let stop = Arc::new(AtomicBool::new(false));
        let figures = Arc::new(Mutex::new(LinkFigures::default()));
        let prefix = prefix.to_string();
        let thread = std::thread::Builder::new()
            .name(format!("downlink-{name}"))
            .spawn({
                let stop = stop.clone();
                let figures = figures.clone();
                let name = name.to_string();
                move || {
                    let _transport = transport;
                    let outcome = forward_loop(&name, &prefix, &inbox, publishers, &stop, &figures);
                    // A delivery waiting for room returns, then no more come.
                    inbox.close();
                    drop(subscriber);
                    outcome
                }
            })
            .map_err(|e| LinkError::Zenoh {
                what: "thread",
                key,
                reason: e.to_string(),
            })?;
        Ok(Self {
            name: name.to_string(),
            stop,
            figures,
            thread: Some(thread),
        })
    }

    /// The figures so far.
    pub fn figures(&self) -> LinkFigures {
        self.figures.lock().map(|f| f.clone()).unwrap_or_default()
    }

    /// The figures as they grow, shared with the forwarding thread (for a live status).
    pub fn live_figures(&self) -> Arc<Mutex<LinkFigures>> {
        self.figures.clone()
    }

    /// Waits until every topic of `last_seq` has had its sample of that sequence number (or a
    /// later one), or `timeout` passed; returns whether all had.
    pub fn wait_for(&self, last_seq: &HashMap<String, u64>, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            let done = {
                let f = self.figures();
                last_seq
                    .iter()
                    .all(|(t, s)| f.last_seq.get(t).is_some_and(|l| l >= s))
            };
            if done {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops forwarding and removes the bus publishers (the writer sees them leave); returns
    /// the final figures.
    pub fn finish(mut self) -> Result<LinkFigures> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| LinkError::Zenoh {
                what: "thread",
                key: self.name.clone(),
                reason: "the downlink thread panicked".into(),
            })??;
        }
        Ok(self.figures())
    }
}

impl Drop for Downlink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A topic's bus publisher and the message type its payloads must decode as.
struct Forward {
    publisher: IoxPublisher,
    type_name: String,
    /// The largest payload the topic carries, decompressed ([`LinkTopic::max_bytes`]).
    max_bytes: usize,
}

/// The samples zenoh delivered, waiting for the forwarding thread: a queue bounded in bytes
/// ([`INBOX_BYTES`]) whose push waits for room.
struct Inbox {
    state: Mutex<InboxState>,
    /// Signalled when a sample arrives or the inbox closes.
    arrived: Condvar,
    /// Signalled when the forwarding thread takes a sample or the inbox closes.
    taken: Condvar,
    budget: usize,
}

#[derive(Default)]
struct InboxState {
    queue: VecDeque<zenoh::sample::Sample>,
    bytes: usize,
    closed: bool,
}

impl Inbox {
    fn new(budget: usize) -> Self {
        Self {
            state: Mutex::default(),
            arrived: Condvar::new(),
            taken: Condvar::new(),
            budget,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, InboxState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues `sample`, waiting while the queue holds samples and `sample` would take it past
    /// its budget; drops it once the inbox is closed.
    fn push(&self, sample: zenoh::sample::Sample) {
        let len = sample.payload().len() + INBOX_SAMPLE_OVERHEAD;
        let mut s = self.lock();
        while !s.closed && !s.queue.is_empty() && s.bytes + len > self.budget {
            s = self
                .taken
                .wait_timeout(s, Duration::from_millis(50))
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
        if s.closed {
            return;
        }
        s.bytes += len;
        s.queue.push_back(sample);
        drop(s);
        self.arrived.notify_one();
    }

    /// The oldest sample, waiting up to `timeout` for one.
    fn pop(&self, timeout: Duration) -> Option<zenoh::sample::Sample> {
        let mut s = self.lock();
        if s.queue.is_empty() && !s.closed {
            s = self
                .arrived
                .wait_timeout(s, timeout)
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
        let sample = s.queue.pop_front()?;
        s.bytes -= sample.payload().len() + INBOX_SAMPLE_OVERHEAD;
        drop(s);
        self.taken.notify_all();
        Some(sample)
    }

    fn close(&self) {
        let mut s = self.lock();
        s.closed = true;
        s.queue.clear();
        s.bytes = 0;
        drop(s);
        self.taken.notify_all();
        self.arrived.notify_all();
    }
}

fn forward_loop(
    name: &str,
    prefix: &str,
    inbox: &Inbox,
    mut publishers: HashMap<String, Forward>,
    stop: &AtomicBool,
    figures: &Mutex<LinkFigures>,
) -> Result<()> {
    let lock = || figures.lock().unwrap_or_else(|e| e.into_inner());
    let mut warned = SkipLog::default();
    // When the loop last began to wait for a sample (this host's monotonic and wall clocks).
    // A silence is the time spent waiting: a forward waits for the writer (the bus topics are
    // reliable) while samples that have arrived queue behind it, and that is no outage.
    let mut waiting_since: Option<(Instant, i64)> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(sample) = inbox.pop(Duration::from_millis(50)) else {
            continue;
        };
        let bytes = sample.payload().to_bytes();
        let key = sample.key_expr().as_str();
        let now = Instant::now();
        {
            let mut f = lock();
            if let Some((at, wall)) = waiting_since {
                let gap = now.duration_since(at);
                if gap >= OUTAGE_GAP {
                    tracing::warn!(
                        "downlink {name}: nothing arrived for {:.2} s; the link is back",
                        gap.as_secs_f64()
                    );
                    f.outages.push(LinkOutage {
                        from_wall_ns: wall,
                        duration_s: gap.as_secs_f64(),
                    });
                }
            }
            f.last_arrival = Some(now);
            f.bytes += bytes.len() as u64;
        }
        let forwarded = forward_one(name, prefix, key, &bytes, &mut publishers, &mut warned);
        // The figures' lock is not held while the sample waits for the writer: the writer
        // reads these figures for its status messages between its drains.
        let done = Instant::now();
        waiting_since = Some((done, flexrec_bus::wall_now_ns()));
        let mut f = lock();
        f.last_arrival = Some(done);
        match forwarded {
            Forwarded::Sent {
                topic,
                seq,
                publish_wall_ns,
            } => {
                f.samples += 1;
                f.last_seq.insert(topic, seq);
                let latency_us = (flexrec_bus::wall_now_ns() - publish_wall_ns) / 1000;
                if f.latencies_us.len() < MAX_LATENCIES {
                    f.latencies_us
                        .push(latency_us.clamp(0, u32::MAX as i64) as u32);
                }
            }
            Forwarded::Duplicate => f.duplicates += 1,
            Forwarded::UnknownTopic => f.unknown_topic += 1,
            Forwarded::Malformed => f.malformed += 1,
        }
    }
    warned.flush(name);
    Ok(())
}

/// What became of one sample the link delivered.
enum Forwarded {
    /// Published onto the bus.
    Sent {
        topic: String,
        seq: u64,
        publish_wall_ns: i64,
    },
    /// Not newer than the last sample of its topic.
    Duplicate,
    /// On a key that names no topic of this link.
    UnknownTopic,
    /// Not a sample of its topic (bad header, bad payload, too large for the bus).
    Malformed,
}

/// Checks the sample `bytes` that arrived on `key` and publishes it onto its topic's bus
/// publisher, waiting for the writer when its queue is full.
fn forward_one(
    name: &str,
    prefix: &str,
    key: &str,
    bytes: &[u8],
    publishers: &mut HashMap<String, Forward>,
    warned: &mut SkipLog,
) -> Forwarded {
    let Some(topic) = key_topic(prefix, key) else {
        return Forwarded::UnknownTopic;
    };
    let Some(Forward {
        publisher,
        type_name,
        max_bytes,
    }) = publishers.get_mut(&topic)
    else {
        warn_skipped(warned, name, key, "a topic this link does not carry");
        return Forwarded::UnknownTopic;
    };
    let (header, payload) = match check_sample(bytes, *max_bytes, type_name) {
        Ok(v) => v,
        Err(why) => {
            warn_skipped(warned, name, key, &why);
            return Forwarded::Malformed;
        }
    };
    match publisher.forward(&header, &payload) {
        Ok(true) => Forwarded::Sent {
            topic,
            seq: header.seq,
            publish_wall_ns: header.publish_wall_ns,
        },
        Ok(false) => Forwarded::Duplicate,
        Err(e) => {
            // A payload too large for the bus is the sender's bug, counted like bad bytes.
            warn_skipped(warned, name, key, &e.to_string());
            Forwarded::Malformed
        }
    }
}

/// The header and payload of the sample `bytes` of a topic of message type `type_name` whose
/// payloads are at most `max_bytes` long, or why it is not one: every check the downlink makes
/// before it publishes a sample onto the bus (the wire form with its lengths bounded, then the
/// payload decoded as the topic's type, which bounds every count and string length inside it
/// by the payload's own length).
pub(crate) fn check_sample<'a>(
    bytes: &'a [u8],
    max_bytes: usize,
    type_name: &str,
) -> std::result::Result<(flexrec_bus::SampleHeader, std::borrow::Cow<'a, [u8]>), String> {
    let (header, payload) =
        wire::decode(bytes, max_bytes).map_err(|e| format!("malformed sample ({e})"))?;
    if let Some(Err(e)) = flexrec_schemas::check_cdr(type_name, &payload) {
        return Err(format!("the payload is not a {type_name} ({e})"));
    }
    Ok((header, payload))
}

/// The skipped samples' log lines: the first few each, then one line at most every
/// [`SKIP_LOG_EVERY`] for those skipped since (a peer sending junk fills no log).
#[derive(Debug)]
struct SkipLog {
    lines: u32,
    unlogged: u64,
    last_line: Instant,
}

impl Default for SkipLog {
    fn default() -> Self {
        Self {
            lines: 0,
            unlogged: 0,
            last_line: Instant::now(),
        }
    }
}

impl SkipLog {
    /// Logs the count of the samples skipped since the last line, if any.
    fn flush(&mut self, name: &str) {
        if self.unlogged > 0 {
            tracing::warn!(
                "downlink {name}: {} more samples skipped and counted before it ended",
                self.unlogged
            );
            self.unlogged = 0;
        }
    }
}

/// How often at most a downlink logs the samples it skipped after its first few.
const SKIP_LOG_EVERY: Duration = Duration::from_secs(5);

/// Logs a sample that arrived on `key` and the downlink `name` skipped (and counted) for
/// `why`: the first five each, then a line at most every [`SKIP_LOG_EVERY`] with the count
/// skipped since and the last one's key and reason.
fn warn_skipped(log: &mut SkipLog, name: &str, key: &str, why: &str) {
    if log.lines < 5 {
        log.lines += 1;
        log.last_line = Instant::now();
        tracing::warn!("downlink {name}: {key}: {why}; skipped and counted");
        return;
    }
    log.unlogged += 1;
    if log.last_line.elapsed() >= SKIP_LOG_EVERY {
        tracing::warn!(
            "downlink {name}: {} more samples skipped and counted, the last on {key}: {why}",
            log.unlogged
        );
        log.unlogged = 0;
        log.last_line = Instant::now();
    }
}
