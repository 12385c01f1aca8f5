//! The writer (`flexrec record`): receives every stream of the session from the bus, sleeping
//! until data arrives, and writes one ROS 2-profile MCAP file with per-second drop accounting.

use crate::Result;
use crate::streams::Stream;
use flexrec_bus::{
    BusDomain, BusEvent, IoxTransport, Receiver, SampleHeader, TopicStats, Transport,
};
use flexrec_schemas::flexrec_msgs::{StreamCounters, StreamStatus};
use flexrec_schemas::mcap_io::{
    Attachment, McapWriter, Qos, STREAM_STATUS_METADATA, WriterOptions,
};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Topic of the writer's per-second delivery accounting.
pub const STREAM_STATUS_TOPIC: &str = "/flexrec/stream_status";

/// Options of [`record`].
#[derive(Debug, Clone)]
pub struct RecordOptions {
    out: PathBuf,
    domain: String,
    streams: Vec<Stream>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachments: Vec<Attachment>,
    tf_static: Option<(i64, TFMessage)>,
    writer: WriterOptions,
    status_period: Duration,
    join_timeout: Duration,
    sources_finished: Option<std::sync::Arc<AtomicBool>>,
}

impl RecordOptions {
    /// Record `streams` from bus domain `domain` into `out`.
    pub fn new(out: impl Into<PathBuf>, domain: impl Into<String>, streams: Vec<Stream>) -> Self {
        Self {
            out: out.into(),
            domain: domain.into(),
            streams,
            metadata: Vec::new(),
            attachments: Vec::new(),
            tf_static: None,
            writer: WriterOptions::live_capture(),
            status_period: Duration::from_secs(1),
            join_timeout: Duration::from_secs(60),
            sources_finished: None,
        }
    }
    /// Adds a metadata record written at the start. Default: none.
    pub fn metadata(mut self, name: &str, values: BTreeMap<String, String>) -> Self {
        self.metadata.push((name.to_string(), values));
        self
    }
    /// Adds an attachment written at the start. Default: none.
    pub fn attachment(mut self, attachment: Attachment) -> Self {
        self.attachments.push(attachment);
        self
    }
    /// The static transforms, written once on `/tf_static` at `log_time_ns`. Default: none.
    pub fn tf_static(mut self, log_time_ns: i64, tf: TFMessage) -> Self {
        self.tf_static = Some((log_time_ns, tf));
        self
    }
    /// MCAP writer options. Default: [`WriterOptions::live_capture`] (LZ4, 4 MiB chunks).
    pub fn writer_options(mut self, options: WriterOptions) -> Self {
        self.writer = options;
        self
    }
    /// How often delivery counters are written and the file flushed. Default: 1 s.
    pub fn status_period(mut self, period: Duration) -> Self {
        self.status_period = period;
        self
    }
    /// How long to wait for the first publisher before giving up. Default: 60 s.
    pub fn join_timeout(mut self, timeout: Duration) -> Self {
        self.join_timeout = timeout;
        self
    }
    /// A flag the caller sets once every publishing process has exited (the session does, after
    /// waiting for its devices): the writer then finishes as soon as the last publisher is gone,
    /// even if some streams never started. Default: none; the writer finishes when every stream
    /// has had a publisher and none is left.
    pub fn sources_finished(mut self, flag: std::sync::Arc<AtomicBool>) -> Self {
        self.sources_finished = Some(flag);
        self
    }
}

/// Distribution of publish-to-written latency (device publish call to the sample written into
/// the MCAP chunk), 10 us buckets up to 1 s.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    buckets: Vec<u64>,
    count: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            buckets: vec![0; 100_001],
            count: 0,
        }
    }
}

impl LatencyHistogram {
    /// Adds one latency, ns (negative values, from clock steps, count as zero).
    pub fn add(&mut self, latency_ns: i64) {
        let bucket = (latency_ns.max(0) / 10_000).min(100_000) as usize;
        self.buckets[bucket] += 1;
        self.count += 1;
    }
    /// Samples counted.
    pub fn count(&self) -> u64 {
        self.count
    }
    /// The `q` quantile (0..=1), seconds (upper edge of its bucket); `None` when empty.
    pub fn quantile_s(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let target = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= target {
                return Some((i + 1) as f64 * 10e-6);
            }
        }
        Some(1.0)
    }
}

/// Live counters of a recording, for progress display.
#[derive(Debug, Clone, Default)]
pub struct RecordStats {
    /// Per stream: topic, received, dropped (gaps + missed at start), alive publishers.
    pub streams: Vec<StreamCounters>,
    /// Bytes of payload written.
    pub bytes_written: u64,
    /// Messages written.
    pub messages_written: u64,
    /// Wall time since the first sample, seconds.
    pub elapsed_s: f64,
    /// Newest log time written, ns.
    pub last_log_time_ns: Option<i64>,
    /// Publish-to-written latency (until the sample is in the MCAP chunk, compressed).
    pub latency: LatencyHistogram,
    /// Publish-to-received latency (until the writer holds the sample, out of shared memory).
    pub transport_latency: LatencyHistogram,
}

/// How a recording ended.
#[derive(Debug, Clone)]
pub struct RecordReport {
    /// Final counters.
    pub stats: RecordStats,
    /// Devices whose process died, with the topic where it was noticed.
    pub died: Vec<(String, String)>,
    /// Whether the recording was interrupted (stop flag or signal).
    pub interrupted: bool,
}

fn wall_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// What the receive thread hands to the writing thread.
enum Job {
    /// A sample, copied out of shared memory once.
    Sample {
        topic: usize,
        header: SampleHeader,
        payload: Vec<u8>,
        received_wall_ns: i64,
    },
    /// A publisher of `topic` joined.
    Joined(usize),
    /// A publisher of `topic` left cleanly.
    Left(usize),
    /// A publisher of `topic` died; the device's node name.
    Died(usize, String),
    /// The receiver's counters, with the writer-side drops per topic.
    Stats(Vec<TopicStats>),
}

/// Samples in flight between the receive thread and the writing thread.
const QUEUE_SAMPLES: usize = 64;

/// The receive thread: drains the bus into the bounded job queue. Never-drop streams wait for
/// room (pushing back on their publishers through the bus); droppable streams are counted as
/// writer drops when the queue is full.
fn receive_loop(
    mut receiver: impl Receiver,
    droppable: Vec<bool>,
    jobs: std::sync::mpsc::SyncSender<Job>,
    free: std::sync::mpsc::Receiver<Vec<u8>>,
    writer_dropped: &[std::sync::atomic::AtomicU64],
    stop: &AtomicBool,
    done: &AtomicBool,
) -> Result<()> {
    let mut last_stats = Instant::now();
    while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
        let mut closed = false;
        receiver.wait(Duration::from_millis(50), |event| {
            let job = match event {
                BusEvent::Sample {
                    topic,
                    header,
                    payload,
                } => {
                    let mut buf = free.try_recv().unwrap_or_default();
                    buf.clear();
                    buf.extend_from_slice(payload);
                    Job::Sample {
                        topic,
                        header,
                        payload: buf,
                        received_wall_ns: wall_now_ns(),
                    }
                }
                BusEvent::PublisherJoined { topic, .. } => Job::Joined(topic),
                BusEvent::PublisherLeft { topic, .. } => Job::Left(topic),
                BusEvent::PublisherDied { topic, peer } => Job::Died(topic, peer.node_name),
                BusEvent::Tick => return,
            };
            let sent = match job {
                Job::Sample { topic, .. } if droppable[topic] => match jobs.try_send(job) {
                    Ok(()) => Ok(()),
                    Err(std::sync::mpsc::TrySendError::Full(_)) => {
                        writer_dropped[topic].fetch_add(1, Ordering::Relaxed);
                        Ok(())
                    }
                    Err(std::sync::mpsc::TrySendError::Disconnected(_)) => Err(()),
                },
                job => jobs.send(job).map_err(|_| ()),
            };
            closed |= sent.is_err();
        })?;
        if closed {
            return Ok(());
        }
        if last_stats.elapsed() >= Duration::from_millis(200) {
            last_stats = Instant::now();
            if jobs.send(Job::Stats(receiver.stats().to_vec())).is_err() {
                return Ok(());
            }
        }
    }
    // Final drain and counters.
    let mut tail = Vec::new();
    receiver.poll(|event| {
        if let BusEvent::Sample {
            topic,
            header,
            payload,
        } = event
        {
            tail.push(Job::Sample {
                topic,
                header,
                payload: payload.to_vec(),
                received_wall_ns: wall_now_ns(),
            });
        }
    })?;
    for job in tail {
        let _ = jobs.send(job);
    }
    let _ = jobs.send(Job::Stats(receiver.stats().to_vec()));
    Ok(())
}

fn counters_from(
    stats: &[TopicStats],
    writer_dropped: &[std::sync::atomic::AtomicU64],
    alive: &[bool],
) -> Vec<StreamCounters> {
    stats
        .iter()
        .zip(writer_dropped)
        .zip(alive)
        .map(|((s, w), alive)| StreamCounters {
            topic: s.topic.clone(),
            published: s.published_seen,
            received: s.received,
            sequence_gaps: s.gaps,
            transport_dropped: s.dropped(),
            writer_dropped: w.load(Ordering::Relaxed),
            queue_depth: s.queue_high_water as u32,
            alive: *alive,
        })
        .collect()
}

/// Records until every publisher has left (or died), or `stop` is set. `progress` is called
/// about every status period. Two threads: `bus-rx` drains the bus, the calling thread writes.
pub fn record(
    opts: RecordOptions,
    stop: &AtomicBool,
    mut progress: impl FnMut(&RecordStats),
) -> Result<RecordReport> {
    let domain = BusDomain::new(&opts.domain)?;
    let transport = IoxTransport::new(&domain, "writer")?;
    let specs = opts
        .streams
        .iter()
        .map(Stream::bus_topic)
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let receiver = transport.receiver(&specs)?;
    let mut mcap = McapWriter::create(&opts.out, opts.writer.clone())?;
    let mut channels = Vec::with_capacity(opts.streams.len());
    for s in &opts.streams {
        channels.push(mcap.add_topic_by_name(&s.topic, s.type_name, s.mcap_qos())?);
    }
    let status_topic = mcap.add_topic::<StreamStatus>(STREAM_STATUS_TOPIC, Qos::Reliable)?;
    for (name, values) in &opts.metadata {
        mcap.add_metadata(name, values)?;
    }
    for a in &opts.attachments {
        mcap.attach(a)?;
    }
    if let Some((t, tf)) = &opts.tf_static {
        let topic = mcap.add_topic::<TFMessage>("/tf_static", Qos::Latched)?;
        mcap.write(&topic, *t as u64, *t as u64, tf)?;
    }

    let n = opts.streams.len();
    let droppable: Vec<bool> = opts.streams.iter().map(Stream::droppable).collect();
    let writer_dropped: Vec<std::sync::atomic::AtomicU64> = (0..n)
        .map(|_| std::sync::atomic::AtomicU64::new(0))
        .collect();
    let (job_tx, job_rx) = std::sync::mpsc::sync_channel::<Job>(QUEUE_SAMPLES);
    let (free_tx, free_rx) = std::sync::mpsc::sync_channel::<Vec<u8>>(QUEUE_SAMPLES);
    let done = AtomicBool::new(false);

    std::thread::scope(|scope| -> Result<RecordReport> {
        let rx_thread = std::thread::Builder::new()
            .name("bus-rx".into())
            .spawn_scoped(scope, || {
                receive_loop(
                    receiver,
                    droppable,
                    job_tx,
                    free_rx,
                    &writer_dropped,
                    stop,
                    &done,
                )
            })
            .map_err(|e| crate::RecorderError::Device {
                device: "writer".into(),
                reason: format!("starting bus-rx: {e}"),
            })?;

        let mut joined = vec![false; n];
        let mut alive_publishers = vec![0usize; n];
        let mut died: Vec<(String, String)> = Vec::new();
        let mut stats = RecordStats::default();
        let mut bus_stats: Vec<TopicStats> = Vec::new();
        let mut first_sample: Option<Instant> = None;
        let mut sources_finished_at: Option<Instant> = None;
        let mut next_status = Instant::now() + opts.status_period;
        let started = Instant::now();
        let mut result: Result<()> = Ok(());
        loop {
            match job_rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Job::Sample {
                    topic,
                    header,
                    payload,
                    received_wall_ns,
                }) => {
                    let log_ns = header.log_time_ns().unwrap_or(header.device_time_ns);
                    if let Err(e) = mcap.write_raw(
                        channels[topic],
                        header.seq as u32,
                        log_ns.max(0) as u64,
                        header.device_time_ns.max(0) as u64,
                        &payload,
                    ) {
                        result = Err(e.into());
                        break;
                    }
                    stats.latency.add(wall_now_ns() - header.publish_wall_ns);
                    stats
                        .transport_latency
                        .add(received_wall_ns - header.publish_wall_ns);
                    first_sample.get_or_insert_with(Instant::now);
                    stats.bytes_written += payload.len() as u64;
                    stats.messages_written += 1;
                    stats.last_log_time_ns =
                        Some(stats.last_log_time_ns.map_or(log_ns, |l| l.max(log_ns)));
                    let _ = free_tx.try_send(payload);
                }
                Ok(Job::Joined(topic)) => {
                    joined[topic] = true;
                    alive_publishers[topic] += 1;
                }
                Ok(Job::Left(topic)) => {
                    alive_publishers[topic] = alive_publishers[topic].saturating_sub(1)
                }
                Ok(Job::Died(topic, node)) => {
                    alive_publishers[topic] = alive_publishers[topic].saturating_sub(1);
                    let device = if node.is_empty() {
                        "unknown device".to_string()
                    } else {
                        node
                    };
                    if !died.iter().any(|(d, _)| *d == device) {
                        tracing::error!(
                            "device {device} died (noticed on {}): its streams stop here",
                            opts.streams[topic].topic
                        );
                        died.push((device, opts.streams[topic].topic.clone()));
                    }
                }
                Ok(Job::Stats(s)) => bus_stats = s,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
            let now = Instant::now();
            if now >= next_status {
                next_status = now + opts.status_period;
                let alive: Vec<bool> = alive_publishers.iter().map(|a| *a > 0).collect();
                stats.streams = counters_from(&bus_stats, &writer_dropped, &alive);
                stats.elapsed_s = first_sample
                    .map(|f| f.elapsed().as_secs_f64())
                    .unwrap_or(0.0);
                if let Some(t) = stats.last_log_time_ns {
                    let msg = StreamStatus {
                        header: Header::new(t, "flexrec"),
                        streams: stats.streams.clone(),
                    };
                    if let Err(e) = mcap.write(&status_topic, t as u64, t as u64, &msg) {
                        result = Err(e.into());
                        break;
                    }
                }
                // Close the chunk: a crash from here on loses at most one status period.
                if let Err(e) = mcap.flush() {
                    result = Err(e.into());
                    break;
                }
                progress(&stats);
            }
            let any_joined = joined.iter().any(|j| *j);
            let none_alive = alive_publishers.iter().all(|a| *a == 0);
            // Finished: every stream had its publisher and all are gone; or the caller says the
            // publishing processes have exited (then their last samples are drained, and a dead
            // publisher the liveness check has not reported yet is given two seconds).
            if joined.iter().all(|j| *j) && none_alive {
                done.store(true, Ordering::Relaxed);
            }
            if let Some(flag) = &opts.sources_finished
                && flag.load(Ordering::Relaxed)
            {
                let since = *sources_finished_at.get_or_insert_with(Instant::now);
                if none_alive || since.elapsed() > Duration::from_secs(2) {
                    done.store(true, Ordering::Relaxed);
                }
            }
            if !any_joined && started.elapsed() > opts.join_timeout {
                tracing::warn!("no device joined within {:?}", opts.join_timeout);
                done.store(true, Ordering::Relaxed);
            }
        }
        done.store(true, Ordering::Relaxed);
        drop(job_rx);
        let rx_result = rx_thread.join().map_err(|_| crate::RecorderError::Device {
            device: "writer".into(),
            reason: "bus-rx panicked".into(),
        })?;
        result?;
        rx_result?;
        let interrupted = stop.load(Ordering::Relaxed);
        let alive: Vec<bool> = alive_publishers.iter().map(|a| *a > 0).collect();
        stats.streams = counters_from(&bus_stats, &writer_dropped, &alive);
        stats.elapsed_s = first_sample
            .map(|f| f.elapsed().as_secs_f64())
            .unwrap_or(0.0);
        let t = stats.last_log_time_ns.unwrap_or(0);
        mcap.write(
            &status_topic,
            t as u64,
            t as u64,
            &StreamStatus {
                header: Header::new(t, "flexrec"),
                streams: stats.streams.clone(),
            },
        )?;
        let mut final_status = BTreeMap::new();
        for s in &stats.streams {
            final_status.insert(
                s.topic.clone(),
                format!(
                    "published={} received={} gaps={} transport_dropped={} writer_dropped={} alive={}",
                    s.published, s.received, s.sequence_gaps, s.transport_dropped, s.writer_dropped, s.alive
                ),
            );
        }
        for (device, topic) in &died {
            final_status.insert(format!("died.{device}"), format!("noticed on {topic}"));
        }
        final_status.insert("interrupted".into(), interrupted.to_string());
        mcap.add_metadata(STREAM_STATUS_METADATA, &final_status)?;
        mcap.finish()?;
        progress(&stats);
        Ok(RecordReport {
            stats,
            died,
            interrupted,
        })
    })
}
