//! The writer (`flexrec record`): receives every stream of the session from the bus, sleeping
//! until data arrives, and writes one ROS 2-profile MCAP file with per-second drop accounting.

use crate::Result;
use crate::streams::Stream;
use flexrec_bus::{BusDomain, BusEvent, IoxTransport, Receiver, Transport};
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
            writer: WriterOptions::new(),
            status_period: Duration::from_secs(1),
            join_timeout: Duration::from_secs(60),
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
    /// MCAP writer options. Default: [`WriterOptions::default`] (zstd level 1, 4 MiB chunks).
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

fn counters(receiver: &impl Receiver, alive: &[bool]) -> Vec<StreamCounters> {
    receiver
        .stats()
        .iter()
        .zip(alive)
        .map(|(s, alive)| StreamCounters {
            topic: s.topic.clone(),
            published: s.published_seen,
            received: s.received,
            sequence_gaps: s.gaps,
            transport_dropped: s.dropped(),
            writer_dropped: 0,
            queue_depth: s.queue_high_water as u32,
            alive: *alive,
        })
        .collect()
}

/// Records until every publisher has left (or died), or `stop` is set. `progress` is called
/// about every status period.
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
    let mut receiver = transport.receiver(&specs)?;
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
    let mut joined = vec![false; n];
    let mut alive_publishers = vec![0usize; n];
    let mut died: Vec<(String, String)> = Vec::new();
    let mut stats = RecordStats::default();
    let mut first_sample: Option<Instant> = None;
    let mut next_status = Instant::now() + opts.status_period;
    let started = Instant::now();
    let mut write_error: Option<crate::RecorderError> = None;
    let mut interrupted = false;
    loop {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let mut bytes = 0u64;
        let mut messages = 0u64;
        let mut last_log = stats.last_log_time_ns;
        receiver.wait(Duration::from_millis(100), |event| match event {
            BusEvent::Sample {
                topic,
                header,
                payload,
            } => {
                if write_error.is_some() {
                    return;
                }
                let log_ns = header.log_time_ns().unwrap_or(header.device_time_ns);
                let result = mcap.write_raw(
                    channels[topic],
                    header.seq as u32,
                    log_ns.max(0) as u64,
                    header.device_time_ns.max(0) as u64,
                    payload,
                );
                match result {
                    Ok(()) => {
                        bytes += payload.len() as u64;
                        messages += 1;
                        last_log = Some(last_log.map_or(log_ns, |l: i64| l.max(log_ns)));
                    }
                    Err(e) => write_error = Some(e.into()),
                }
            }
            BusEvent::PublisherJoined { topic, .. } => {
                joined[topic] = true;
                alive_publishers[topic] += 1;
            }
            BusEvent::PublisherLeft { topic, .. } => {
                alive_publishers[topic] = alive_publishers[topic].saturating_sub(1);
            }
            BusEvent::PublisherDied { topic, peer } => {
                alive_publishers[topic] = alive_publishers[topic].saturating_sub(1);
                let device = if peer.node_name.is_empty() {
                    "unknown device".to_string()
                } else {
                    peer.node_name.clone()
                };
                if !died.iter().any(|(d, _)| *d == device) {
                    tracing::error!(
                        "device {device} died (noticed on {}): its streams stop here",
                        opts.streams[topic].topic
                    );
                    died.push((device, opts.streams[topic].topic.clone()));
                }
            }
            BusEvent::Tick => {}
        })?;
        if let Some(e) = write_error.take() {
            return Err(e);
        }
        if messages > 0 && first_sample.is_none() {
            first_sample = Some(Instant::now());
        }
        stats.bytes_written += bytes;
        stats.messages_written += messages;
        stats.last_log_time_ns = last_log;
        let now = Instant::now();
        if now >= next_status {
            next_status = now + opts.status_period;
            let alive: Vec<bool> = alive_publishers.iter().map(|a| *a > 0).collect();
            stats.streams = counters(&receiver, &alive);
            stats.elapsed_s = first_sample
                .map(|f| f.elapsed().as_secs_f64())
                .unwrap_or(0.0);
            if let Some(t) = stats.last_log_time_ns {
                let msg = StreamStatus {
                    header: Header::new(t, "flexrec"),
                    streams: stats.streams.clone(),
                };
                mcap.write(&status_topic, t as u64, t as u64, &msg)?;
            }
            // Close the chunk: a crash from here on loses at most one status period.
            mcap.flush()?;
            progress(&stats);
        }
        let any_joined = joined.iter().any(|j| *j);
        if any_joined && alive_publishers.iter().all(|a| *a == 0) {
            break;
        }
        if !any_joined && started.elapsed() > opts.join_timeout {
            tracing::warn!("no device joined within {:?}", opts.join_timeout);
            break;
        }
    }
    // Drain what is still queued.
    let mut tail_error = None;
    receiver.poll(|event| {
        if let BusEvent::Sample {
            topic,
            header,
            payload,
        } = event
        {
            let log_ns = header.log_time_ns().unwrap_or(header.device_time_ns);
            if let Err(e) = mcap.write_raw(
                channels[topic],
                header.seq as u32,
                log_ns.max(0) as u64,
                header.device_time_ns.max(0) as u64,
                payload,
            ) {
                tail_error = Some(e);
            }
            stats.messages_written += 1;
            stats.bytes_written += payload.len() as u64;
            stats.last_log_time_ns = Some(stats.last_log_time_ns.map_or(log_ns, |l| l.max(log_ns)));
        }
    })?;
    if let Some(e) = tail_error {
        return Err(e.into());
    }
    let alive: Vec<bool> = alive_publishers.iter().map(|a| *a > 0).collect();
    stats.streams = counters(&receiver, &alive);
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
                s.published,
                s.received,
                s.sequence_gaps,
                s.transport_dropped,
                s.writer_dropped,
                s.alive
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
}
