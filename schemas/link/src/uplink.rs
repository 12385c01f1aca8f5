//! The sending host's end: bus topics out onto zenoh.

use crate::{LinkCompression, LinkError, Result, topic_key, wire};
use flexrec_bus::{BusEvent, IoxTransport, QosClass, Receiver, TopicSpec, Transport};
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

/// What an [`Uplink`] sent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UplinkReport {
    /// Samples put on the link.
    pub samples: u64,
    /// Bytes put on the link (wire form: header and payload).
    pub bytes: u64,
    /// The sequence number of the last sample sent, per topic.
    pub last_seq: BTreeMap<String, u64>,
    /// Samples the link refused (zenoh errors), per topic.
    pub failed: BTreeMap<String, u64>,
    /// Samples dropped because the spool was full (the link stalled for longer than the
    /// spool holds), per topic.
    pub spool_dropped: BTreeMap<String, u64>,
    /// The most the spool held, bytes.
    pub spool_peak_bytes: usize,
}

/// The samples between the bus and the link: a queue bounded in bytes.
#[derive(Debug)]
struct Spool {
    state: Mutex<SpoolState>,
    ready: Condvar,
    budget: usize,
}

#[derive(Debug, Default)]
struct SpoolState {
    queue: VecDeque<(usize, u64, Vec<u8>)>,
    bytes: usize,
    peak_bytes: usize,
    closed: bool,
    /// Dropped samples per topic index.
    dropped: BTreeMap<usize, u64>,
}

impl Spool {
    fn new(budget: usize) -> Self {
        Self {
            state: Mutex::new(SpoolState::default()),
            ready: Condvar::new(),
            budget,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, SpoolState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn push(&self, topic: usize, seq: u64, bytes: Vec<u8>) {
        let mut s = self.lock();
        if s.bytes + bytes.len() > self.budget && !s.queue.is_empty() {
            *s.dropped.entry(topic).or_default() += 1;
            return;
        }
        s.bytes += bytes.len();
        s.peak_bytes = s.peak_bytes.max(s.bytes);
        s.queue.push_back((topic, seq, bytes));
        drop(s);
        self.ready.notify_one();
    }

    /// The oldest sample; waits while the spool is empty and open; `None` once it is closed
    /// and empty.
    fn pop(&self) -> Option<(usize, u64, Vec<u8>)> {
        let mut s = self.lock();
        loop {
            if let Some(item) = s.queue.pop_front() {
                s.bytes -= item.2.len();
                return Some(item);
            }
            if s.closed {
                return None;
            }
            s = self
                .ready
                .wait_timeout(s, Duration::from_millis(50))
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
    }

    fn is_empty(&self) -> bool {
        self.lock().queue.is_empty()
    }

    fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }
}

/// Puts every sample of a set of bus topics on zenoh.
#[derive(Debug)]
pub struct Uplink {
    topics: Vec<TopicSpec>,
    publishers: Vec<zenoh::pubsub::Publisher<'static>>,
    keys: Vec<String>,
    compression: Vec<LinkCompression>,
}

impl Uplink {
    /// Declares one zenoh publication per topic under `prefix`, blocking under congestion (the
    /// spool of [`Uplink::run`] holds what waits); best-effort topics at a lower priority.
    pub fn declare(session: &zenoh::Session, prefix: &str, topics: &[TopicSpec]) -> Result<Self> {
        let mut publishers = Vec::with_capacity(topics.len());
        let mut keys = Vec::with_capacity(topics.len());
        for t in topics {
            let key = topic_key(prefix, t.name())?;
            // Every sample waits in the spool rather than being dropped by the link: camera
            // images only go at a lower priority than the reliable streams.
            let priority = match t.qos() {
                QosClass::Reliable { .. } => Priority::Data,
                QosClass::BestEffort { .. } => Priority::DataLow,
            };
            let congestion = CongestionControl::Block;
            let publisher = session
                .declare_publisher(key.clone())
                .congestion_control(congestion)
                .priority(priority)
                .wait()
                .map_err(|e| LinkError::Zenoh {
                    what: "publisher",
                    key: key.clone(),
                    reason: e.to_string(),
                })?;
            publishers.push(publisher);
            keys.push(key);
        }
        Ok(Self {
            topics: topics.to_vec(),
            publishers,
            keys,
            compression: vec![LinkCompression::None; topics.len()],
        })
    }

    /// How each topic's payloads cross the link, by topic name (topics not named stay
    /// uncompressed). Default: none compressed.
    pub fn compression(
        mut self,
        by_topic: &std::collections::HashMap<String, LinkCompression>,
    ) -> Self {
        for (i, t) in self.topics.iter().enumerate() {
            self.compression[i] = by_topic.get(t.name()).copied().unwrap_or_default();
        }
        self
    }

    /// Waits until every topic has a subscriber on the far side, or `timeout` passed (the error
    /// names the topics without one).
    pub fn wait_matched(&self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            let mut unmatched = Vec::new();
            for (p, key) in self.publishers.iter().zip(&self.keys) {
                let matched = p
                    .matching_status()
                    .wait()
                    .map_err(|e| LinkError::Zenoh {
                        what: "matching status",
                        key: key.clone(),
                        reason: e.to_string(),
                    })?
                    .matching();
                if !matched {
                    unmatched.push(key.as_str());
                }
            }
            if unmatched.is_empty() {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout {
                    what: format!("a subscriber for {}", unmatched.join(", ")),
                    waited_s: timeout.as_secs_f64(),
                });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Receives the topics from `transport`'s bus and puts each sample on the link, until `stop`
    /// is set or `finished()` says the publishers are done and everything received was sent.
    ///
    /// Samples wait in a spool of at most `spool_bytes` between the bus and the link, so a
    /// link that stalls (down, or slower than the streams for a while) costs no sample until
    /// the spool is full; a sample that finds it full is dropped and counted in
    /// [`UplinkReport::spool_dropped`], and the far side sees the gap in its sequence numbers.
    pub fn run(
        &self,
        transport: &IoxTransport,
        stop: &AtomicBool,
        finished: &dyn Fn() -> bool,
        spool_bytes: usize,
    ) -> Result<UplinkReport> {
        let mut receiver = transport.receiver(&self.topics)?;
        let spool = Spool::new(spool_bytes);
        std::thread::scope(|scope| -> Result<UplinkReport> {
            let sender = std::thread::Builder::new()
                .name("uplink-send".into())
                .spawn_scoped(scope, || self.send_loop(&spool, stop))
                .map_err(|e| LinkError::Zenoh {
                    what: "thread",
                    key: "uplink-send".into(),
                    reason: e.to_string(),
                })?;
            let outcome = loop {
                let waited = receiver.wait(Duration::from_millis(50), |event| {
                    let BusEvent::Sample {
                        topic,
                        header,
                        payload,
                    } = event
                    else {
                        return;
                    };
                    spool.push(topic, header.seq, self.encode(topic, &header, payload));
                });
                if let Err(e) = waited {
                    break Err(e.into());
                }
                if stop.load(Ordering::Relaxed) || (finished() && spool.is_empty()) {
                    // A last look at the bus: what the devices sent before they ended.
                    let _ = receiver.poll(|event| {
                        if let BusEvent::Sample {
                            topic,
                            header,
                            payload,
                        } = event
                        {
                            spool.push(topic, header.seq, self.encode(topic, &header, payload));
                        }
                    });
                    break Ok(());
                }
            };
            spool.close();
            let mut report = sender.join().map_err(|_| LinkError::Zenoh {
                what: "thread",
                key: "uplink-send".into(),
                reason: "the uplink's sending thread panicked".into(),
            })?;
            let state = spool.state.lock().unwrap_or_else(|e| e.into_inner());
            for (topic, n) in &state.dropped {
                report
                    .spool_dropped
                    .insert(self.topics[*topic].name().to_string(), *n);
            }
            report.spool_peak_bytes = state.peak_bytes;
            outcome.map(|()| report)
        })
    }

    fn encode(&self, topic: usize, header: &flexrec_bus::SampleHeader, payload: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        wire::encode_into(header, payload, self.compression[topic], &mut out);
        out
    }

    /// Sends what the spool holds, in order, until it is closed and empty.
    fn send_loop(&self, spool: &Spool, stop: &AtomicBool) -> UplinkReport {
        let mut report = UplinkReport::default();
        let mut warned = false;
        while let Some((topic, seq, bytes)) = spool.pop() {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let len = bytes.len() as u64;
            let name = self.topics[topic].name();
            match self.publishers[topic].put(bytes).wait() {
                Ok(()) => {
                    report.samples += 1;
                    report.bytes += len;
                    report.last_seq.insert(name.to_string(), seq);
                }
                Err(e) => {
                    *report.failed.entry(name.to_string()).or_default() += 1;
                    if !warned {
                        warned = true;
                        tracing::warn!(
                            "link put on {}: {e} (counted; the uplink goes on)",
                            self.keys[topic]
                        );
                    }
                }
            }
        }
        report
    }
}
