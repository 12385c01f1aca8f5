//! The recording host's end: zenoh samples onto the local bus, headers unchanged.

use crate::{LinkError, LinkTopic, Result, key_topic, topic_key, wire};
use flexrec_bus::{BusDomain, IoxPublisher, IoxTransport, Publisher, Transport};
use flexrec_schemas::builtin_interfaces::Time;
use flexrec_schemas::flexrec_msgs::LinkCounters;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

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
        let subscriber = session
            .declare_subscriber(key.clone())
            .with(zenoh::handlers::FifoChannel::new(4096))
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
                    forward_loop(&name, &prefix, subscriber, publishers, &stop, &figures)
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

fn forward_loop(
    name: &str,
    prefix: &str,
    subscriber: zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    mut publishers: HashMap<String, Forward>,
    stop: &AtomicBool,
    figures: &Mutex<LinkFigures>,
) -> Result<()> {
    let lock = || figures.lock().unwrap_or_else(|e| e.into_inner());
    let mut warned = 0u32;
    // When the loop last began to wait for a sample (this host's monotonic and wall clocks).
    // A silence is the time spent waiting: a forward waits for the writer (the bus topics are
    // reliable) while samples that have arrived queue behind it, and that is no outage.
    let mut waiting_since: Option<(Instant, i64)> = None;
    while !stop.load(Ordering::Relaxed) {
        let sample = match subscriber.recv_timeout(Duration::from_millis(50)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => {
                tracing::debug!("downlink {name}: subscriber closed: {e}");
                break;
            }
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
    warned: &mut u32,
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
    let (header, payload) = match wire::decode(bytes, *max_bytes) {
        Ok(v) => v,
        Err(e) => {
            warn_skipped(warned, name, key, &format!("malformed sample ({e})"));
            return Forwarded::Malformed;
        }
    };
    if let Some(Err(e)) = flexrec_schemas::check_cdr(type_name, &payload) {
        let what = format!("the payload is not a {type_name} ({e})");
        warn_skipped(warned, name, key, &what);
        return Forwarded::Malformed;
    }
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

/// Logs a sample the downlink skipped (and counted) for `why`, for the first few only.
fn warn_skipped(warned: &mut u32, name: &str, key: &str, why: &str) {
    if *warned < 5 {
        *warned += 1;
        tracing::warn!("downlink {name}: {key}: {why}; skipped and counted");
    }
}
