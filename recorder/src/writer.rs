//! The writer (`flexrec record`): receives every stream of the session from the bus, sleeping
//! until data arrives, and writes one ROS 2-profile MCAP file with per-second drop accounting.

use crate::Result;
use crate::streams::{Stream, StreamClass, class_qos};
use flexrec_bus::{
    BusDomain, BusEvent, IoxTransport, QosClass, Receiver, TopicSpec, TopicStats, Transport,
};
use flexrec_schemas::flexrec_msgs::{LinkCounters, StreamCounters, StreamStatus};
use flexrec_schemas::live::{LIVE_METADATA, LiveTap, TapReport};
use flexrec_schemas::mcap_chunked::{ChunkedOptions, ChunkedReport, ChunkedWriter};
use flexrec_schemas::mcap_io::{
    Attachment, Compression, DEVICE_CONTRACT_METADATA, LINK_METADATA, Qos, STREAM_STATUS_METADATA,
};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::topics;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Options of [`record`].
#[derive(Debug, Clone)]
pub struct RecordOptions {
    out: PathBuf,
    domain: String,
    streams: Vec<RecordTopic>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachments: Vec<Attachment>,
    tf_static: Option<(i64, TFMessage)>,
    writer: ChunkPolicy,
    status_period: Duration,
    flush_period: Duration,
    join_timeout: Duration,
    sources_finished: Option<std::sync::Arc<AtomicBool>>,
    device_failures: Option<DeviceFailures>,
    device_restarts: Option<DeviceFailures>,
    newest_samples: Option<NewestSamples>,
    link_status: Option<LinkStatus>,
    realtime: bool,
    lossless_bus: bool,
    joined: Option<JoinedTopics>,
    report_other_topics: bool,
    live: Option<LiveTapSlot>,
}

/// The topics that have had a publisher so far, each with the bus node name of its first
/// publisher, filled by the writer as publishers join.
pub type JoinedTopics = Arc<Mutex<BTreeMap<String, String>>>;

/// A [`LiveTap`] handed to [`record`] through its (cloneable) options: taken out once, when
/// recording starts.
#[derive(Debug, Clone)]
struct LiveTapSlot(Arc<Mutex<Option<LiveTap>>>);

/// The figures of a session's remote hosts' links, filled by the session while recording.
#[derive(Debug, Clone, Default)]
pub struct LinkStatus {
    /// `link.<host>` entries added to the final `flexrec.stream_status` as they are at the
    /// end (set as each remote host ends).
    pub entries: Arc<Mutex<BTreeMap<String, String>>>,
    /// Each remote host's figures as they grow (its downlink's), put into the `links` of every
    /// `/flexrec/stream_status` message.
    pub live: Arc<Mutex<BTreeMap<String, Arc<Mutex<flexrec_link::LinkFigures>>>>>,
    /// How the link authenticates its peers (`security`, `endpoints`, `invited`), the start of
    /// the `flexrec.link` metadata record.
    pub security: Arc<Mutex<BTreeMap<String, String>>>,
    /// The peers the link admitted and refused, for the rest of that record.
    pub peers: Option<flexrec_link::PeerLog>,
}

impl LinkStatus {
    /// The `links` entries of a status message now: one per remote host, by host name.
    pub fn counters(&self) -> Vec<LinkCounters> {
        let live = self.live.lock().unwrap_or_else(|e| e.into_inner());
        live.iter()
            .map(|(host, figures)| {
                figures
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .counters(host)
            })
            .collect()
    }

    /// The `flexrec.link` metadata record as it is now: [`LinkStatus::security`], then
    /// `admitted` (links of invited peers), `refused` (peers whose certificate name is not
    /// invited), `refused_peers` (`name@address`, comma-separated, or `none`) and
    /// `handshake_refused` (connections refused in the TLS handshake: no certificate of the
    /// CA); empty without a link.
    pub fn link_record(&self) -> BTreeMap<String, String> {
        let mut record = self
            .security
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        if let Some(peers) = &self.peers {
            let refused = peers.refused();
            record.insert("admitted".into(), peers.admitted().to_string());
            record.insert("refused".into(), refused.len().to_string());
            record.insert(
                "refused_peers".into(),
                if refused.is_empty() {
                    "none".into()
                } else {
                    refused
                        .iter()
                        .map(|p| p.to_string())
                        .collect::<Vec<_>>()
                        .join(",")
                },
            );
            record.insert(
                "handshake_refused".into(),
                peers.handshake_refused().to_string(),
            );
        }
        record
    }

    /// The `link.<host>` entries so far.
    pub fn entries(&self) -> BTreeMap<String, String> {
        self.entries
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
}

/// One topic the writer records.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordTopic {
    /// ROS topic.
    pub topic: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: String,
    /// Its class: bus policy and queue depth, whether it may drop, chunk compression.
    pub class: StreamClass,
    /// The QoS written into the file's channel (`offered_qos_profiles`).
    pub qos: Qos,
    /// Never drop a sample of this topic ([`Stream::lossless`]): subscribed to as reliable,
    /// and the writer waits for its file instead of refusing a sample.
    pub lossless: bool,
    /// The external device that publishes it ([`crate::external`]), whose samples the writer
    /// checks before writing them: a payload that does not decode as `type_name`, a sequence
    /// number not above the publisher's last one, or a publisher whose bus node is not this
    /// device is refused, counted and logged. `None` for flexrec's own devices.
    pub checked_device: Option<String>,
}

impl From<&Stream> for RecordTopic {
    fn from(s: &Stream) -> Self {
        Self {
            topic: s.topic.clone(),
            type_name: s.type_name.clone(),
            class: s.class,
            qos: s.mcap_qos(),
            lossless: s.lossless,
            checked_device: None,
        }
    }
}

impl RecordTopic {
    /// Topic `t` of external device `device`.
    pub fn external(device: &str, t: &crate::external::ExternalTopic) -> Self {
        Self {
            topic: t.topic.clone(),
            type_name: t.type_name.clone(),
            class: t.class,
            qos: if t.droppable() {
                Qos::BestEffort
            } else {
                Qos::Reliable
            },
            lossless: t.drop_class == crate::external::DropClass::NeverDrop,
            checked_device: Some(device.to_string()),
        }
    }

    /// The bus topic the writer subscribes to: the class's policy and queue depth, as every
    /// publisher of the class uses them, and a latched topic's history
    /// ([`topics::latched_history_of_channel`]); `lossless` (or the topic's own
    /// [`RecordTopic::lossless`]) makes it reliable at the same depth.
    pub fn bus_topic(
        &self,
        lossless: bool,
    ) -> std::result::Result<TopicSpec, flexrec_bus::BusError> {
        let qos = class_qos(self.class);
        let qos = if lossless || self.lossless {
            QosClass::Reliable { depth: qos.depth() }
        } else {
            qos
        };
        TopicSpec::new(&self.topic, qos)?
            .latched(topics::latched_history_of_channel(&self.topic, self.qos))
    }
}

/// Devices whose process failed, as `(device, how)`, filled by whoever supervises them.
pub type DeviceFailures = std::sync::Arc<std::sync::Mutex<Vec<(String, String)>>>;

/// The newest sample the writer has received on each topic, kept up to date while it records
/// ([`RecordOptions::newest_samples`]): whoever supervises the devices reads it when one dies,
/// so the device started again resumes after what the file already holds.
#[derive(Debug, Clone, Default)]
pub struct NewestSamples(
    std::sync::Arc<std::sync::Mutex<HashMap<String, crate::launcher::ResumeAfter>>>,
);

impl NewestSamples {
    /// The newest sample received on `topic`, if any.
    pub fn get(&self, topic: &str) -> Option<crate::launcher::ResumeAfter> {
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(topic)
            .copied()
    }

    fn set(&self, topic: &str, newest: crate::launcher::ResumeAfter) {
        let mut map = self.0.lock().unwrap_or_else(|e| e.into_inner());
        match map.get_mut(topic) {
            Some(n) => *n = newest,
            None => {
                map.insert(topic.to_string(), newest);
            }
        }
    }
}

impl RecordOptions {
    /// Record `streams` from bus domain `domain` into `out`.
    pub fn new(out: impl Into<PathBuf>, domain: impl Into<String>, streams: Vec<Stream>) -> Self {
        Self::from_topics(out, domain, streams.iter().map(RecordTopic::from).collect())
    }

    /// Record `topics` (for example those a player announced) from bus domain `domain` into `out`.
    pub fn from_topics(
        out: impl Into<PathBuf>,
        domain: impl Into<String>,
        topics: Vec<RecordTopic>,
    ) -> Self {
        Self {
            out: out.into(),
            domain: domain.into(),
            streams: topics,
            metadata: Vec::new(),
            attachments: Vec::new(),
            tf_static: None,
            writer: ChunkPolicy::default(),
            status_period: Duration::from_secs(1),
            flush_period: Duration::from_millis(500),
            join_timeout: Duration::from_secs(60),
            sources_finished: None,
            device_failures: None,
            device_restarts: None,
            newest_samples: None,
            link_status: None,
            realtime: true,
            lossless_bus: false,
            joined: None,
            report_other_topics: false,
            live: None,
        }
    }
    /// Look for topics of the domain that a process publishes but no stream of the recording
    /// has (a device publishing a topic nobody declared), every status period: each is logged
    /// once and named in the final status (`unknown_topic.<topic>`), never recorded. Default:
    /// off.
    pub fn report_other_topics(mut self, on: bool) -> Self {
        self.report_other_topics = on;
        self
    }
    /// A map the writer fills with every topic that gets a publisher, and the publisher's node
    /// name (the session waits on it for its external devices to join). Default: none.
    pub fn joined(mut self, joined: JoinedTopics) -> Self {
        self.joined = Some(joined);
        self
    }
    /// Adds `topics` to the recorded ones.
    pub fn add_topics(mut self, topics: impl IntoIterator<Item = RecordTopic>) -> Self {
        self.streams.extend(topics);
        self
    }
    /// The topics recorded, in the writer's order (a [`LiveTap`] given to
    /// [`RecordOptions::live_tap`] has these topics in this order).
    pub fn topics(&self) -> &[RecordTopic] {
        &self.streams
    }
    /// The attachments written at the start.
    pub fn attachments(&self) -> &[Attachment] {
        &self.attachments
    }
    /// The static transforms written on `/tf_static`, with their log time, ns.
    pub fn static_transforms(&self) -> Option<&(i64, TFMessage)> {
        self.tf_static.as_ref()
    }
    /// A live tap over [`RecordOptions::topics`]: every sample, once written into its chunk,
    /// is offered to it ([`LiveTap::offer`], which never blocks), and its counters become the
    /// recording's `flexrec.live` metadata record and [`RecordReport::live`]. Default: none.
    pub fn live_tap(mut self, tap: LiveTap) -> Self {
        self.live = Some(LiveTapSlot(Arc::new(Mutex::new(Some(tap)))));
        self
    }
    /// A list the caller fills with the devices whose process failed (the session does, from
    /// their exit status): each becomes a `died.<device>` entry of the final status, also when the
    /// device died before it published anything (so the bus never saw it leave). Default: none.
    pub fn device_failures(mut self, failures: DeviceFailures) -> Self {
        self.device_failures = Some(failures);
        self
    }
    /// A list the caller fills with the devices it restarted after they died, as `(device, how
    /// it had ended)`: each becomes a `restarted.<device>` entry of the final status. Default:
    /// none.
    pub fn device_restarts(mut self, restarts: DeviceFailures) -> Self {
        self.device_restarts = Some(restarts);
        self
    }
    /// A table the writer keeps up to date with the newest sample it received on each topic
    /// (sequence number and publish wall time). Default: none.
    pub fn newest_samples(mut self, newest: NewestSamples) -> Self {
        self.newest_samples = Some(newest);
        self
    }
    /// Entries the caller fills while recording (the figures of each remote host's link), added
    /// to the final `flexrec.stream_status` as they are at the end. Default: none.
    pub fn link_status(mut self, status: Option<LinkStatus>) -> Self {
        self.link_status = status;
        self
    }
    /// Subscribe to every stream as reliable ([`RecordTopic::bus_topic`]) and never drop a
    /// sample when the file thread is behind (wait for it instead); the publishers must use the
    /// lossless topics too. For measuring lossless ingest (`flexrec bench record`); a session
    /// says per stream ([`RecordTopic::lossless`]). Default: off.
    pub fn lossless_bus(mut self, on: bool) -> Self {
        self.lossless_bus = on;
        self
    }
    /// Makes the topics named in `topics` [lossless](RecordTopic::lossless): their one
    /// publisher waits for the writer (a link's downlink, whose sending host spools what
    /// waits). Default: as each topic says.
    pub fn lossless_topics<S: AsRef<str>>(mut self, topics: impl IntoIterator<Item = S>) -> Self {
        let names: Vec<String> = topics.into_iter().map(|t| t.as_ref().to_string()).collect();
        for s in &mut self.streams {
            if names.contains(&s.topic) {
                s.lossless = true;
            }
        }
        self
    }
    /// Receive at real-time priority (`SCHED_FIFO`, the lowest real-time level) so that a busy
    /// machine does not delay the writer's wake-up when samples arrive; without the permission
    /// the writer says so once and runs at normal priority. The writer sleeps between samples,
    /// and compression runs on its own normal-priority thread. Default: on.
    pub fn realtime(mut self, on: bool) -> Self {
        self.realtime = on;
        self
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
    /// Chunk size and compression per stream class. Default: [`ChunkPolicy::default`].
    pub fn chunk_policy(mut self, policy: ChunkPolicy) -> Self {
        self.writer = policy;
        self
    }
    /// How often delivery counters are written and the file flushed. Default: 1 s.
    pub fn status_period(mut self, period: Duration) -> Self {
        self.status_period = period;
        self
    }
    /// How often every open chunk is closed and handed to the file thread: a crash loses at
    /// most this (plus the file thread's backlog). Default: 500 ms.
    pub fn flush_period(mut self, period: Duration) -> Self {
        self.flush_period = period.max(Duration::from_millis(10));
        self
    }
    /// How long to wait for the first publisher before giving up. Default: 60 s.
    pub fn join_timeout(mut self, timeout: Duration) -> Self {
        self.join_timeout = timeout;
        self
    }
    /// A flag the caller sets once every publishing process has exited (the session does, after
    /// waiting for its devices): the writer records until then (a device that died may be
    /// restarted, so no publisher left is not the end), and then finishes as soon as the last
    /// publisher is gone, even if some streams never started. Default: none; the writer
    /// finishes when every stream has had a publisher and none is left.
    pub fn sources_finished(mut self, flag: std::sync::Arc<AtomicBool>) -> Self {
        self.sources_finished = Some(flag);
        self
    }
}

/// How the writer builds chunks: their size, and the compression of each stream class (one open
/// chunk per distinct compression; see `flexrec_schemas::mcap_chunked`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkPolicy {
    depth: Compression,
    raw_image: Compression,
    jpeg: Compression,
    other: Compression,
    zstd_level: u32,
    chunk_size: u64,
}

impl Default for ChunkPolicy {
    fn default() -> Self {
        Self {
            depth: Compression::Lz4,
            // A simulated (or real) sensor's raw colour is noise at the pixel level: LZ4 made
            // the D405's frames 2% smaller for 0.1 CPU-s per camera and lab second.
            raw_image: Compression::None,
            jpeg: Compression::None,
            other: Compression::Lz4,
            zstd_level: 1,
            chunk_size: 4 << 20,
        }
    }
}

impl ChunkPolicy {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Every class at once (the setters below refine it).
    pub fn all(self, c: Compression) -> Self {
        self.depth(c).raw_image(c).jpeg(c).other(c)
    }
    /// Depth images (16UC1). Default: LZ4.
    pub fn depth(mut self, c: Compression) -> Self {
        self.depth = c;
        self
    }
    /// Raw colour images (rgb8). Default: none (LZ4 makes a sensor's noisy raw colour 2% smaller).
    pub fn raw_image(mut self, c: Compression) -> Self {
        self.raw_image = c;
        self
    }
    /// JPEG images: already compressed. Default: none (stored as delivered).
    pub fn jpeg(mut self, c: Compression) -> Self {
        self.jpeg = c;
        self
    }
    /// Everything else: robot state, timecode, camera info, meshes, `/tf_static`, the stream
    /// status. Default: LZ4.
    pub fn other(mut self, c: Compression) -> Self {
        self.other = c;
        self
    }
    /// Level of the zstd classes (1 to 22). Default: 1.
    pub fn zstd_level(mut self, level: u32) -> Self {
        self.zstd_level = level;
        self
    }
    /// Uncompressed bytes after which a chunk is closed. Default: 4 MiB.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes;
        self
    }
    /// The compression of a stream class.
    pub fn for_class(&self, class: StreamClass) -> Compression {
        match class {
            StreamClass::Depth => self.depth,
            StreamClass::RawImage => self.raw_image,
            StreamClass::Jpeg => self.jpeg,
            StreamClass::Robot
            | StreamClass::Timecode
            | StreamClass::CameraInfo
            | StreamClass::Mesh
            | StreamClass::Meta => self.other,
        }
    }
    /// The zstd level.
    pub fn level(&self) -> u32 {
        self.zstd_level
    }
    /// The chunk size, bytes.
    pub fn size(&self) -> u64 {
        self.chunk_size
    }
    /// The options of the chunked writer.
    pub fn writer_options(&self) -> ChunkedOptions {
        ChunkedOptions::new()
            .chunk_size(self.chunk_size)
            .zstd_level(self.zstd_level)
    }
}

/// The environment variable that makes the writer's file thread a slow disk: it writes at most
/// this many bytes per second (a test hook, see [`ChunkedOptions::max_write_rate`]).
pub const SLOW_DISK_ENV: &str = "FLEXREC_SLOW_DISK_BYTES_PER_S";

fn slow_disk_rate() -> Option<u64> {
    let rate = std::env::var(SLOW_DISK_ENV).ok()?.trim().parse().ok()?;
    tracing::warn!("{SLOW_DISK_ENV}: the file is written at most {rate} bytes/s (a slow disk)");
    Some(rate)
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
    /// Latest wall-clock instant a device published a sample that was written, ns since the
    /// Unix epoch.
    pub last_publish_unix_ns: Option<i64>,
    /// Publish-to-written latency: from the device's publish call until the sample's record is
    /// in its open chunk's buffer (copied out of shared memory, in its final byte layout).
    pub latency: LatencyHistogram,
    /// Publish-to-received latency: until the writer's receive callback holds the sample.
    pub transport_latency: LatencyHistogram,
    /// Publish-to-written latency of the samples of flexrec's own devices alone.
    pub builtin_latency: LatencyHistogram,
    /// Per topic of an external device: publish-to-written latency and payload bytes written.
    pub external: Vec<ExternalTopicStats>,
    /// Close-to-file latency of each chunk: from closing it until the file thread has
    /// compressed it and handed it to the OS (filled at the end).
    pub chunk_latency: LatencyHistogram,
    /// Wall time from the first sample until every sample was in the file, had each chunk been
    /// closed right after the last sample: the ingest time of an as-fast-as-possible run (filled
    /// at the end), s.
    pub ingest_s: f64,
}

/// What the writer measured of one external device's topic.
#[derive(Debug, Clone, Default)]
pub struct ExternalTopicStats {
    /// The topic.
    pub topic: String,
    /// The device.
    pub device: String,
    /// Publish-to-written latency.
    pub latency: LatencyHistogram,
    /// Payload bytes written.
    pub bytes: u64,
    /// Messages written.
    pub messages: u64,
    /// Wall-clock instants (ns since the Unix epoch) the first and the last sample written were
    /// published.
    pub first_publish_ns: Option<i64>,
    /// See `first_publish_ns`.
    pub last_publish_ns: Option<i64>,
}

impl ExternalTopicStats {
    /// Messages per second between the first and the last sample's publish instants.
    pub fn rate_hz(&self) -> Option<f64> {
        let span = (self.last_publish_ns? - self.first_publish_ns?) as f64 * 1e-9;
        (span > 0.0 && self.messages > 1).then(|| (self.messages - 1) as f64 / span)
    }
    /// Payload megabytes (1e6) per second over the same span.
    pub fn mb_per_s(&self) -> Option<f64> {
        let rate = self.rate_hz()?;
        Some(self.bytes as f64 / self.messages as f64 * rate / 1e6)
    }
}

/// A stream's outage: its publisher went away (a device died) and a later one carried on with
/// its numbering (the device restarted), so the samples between are known to be missing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outage {
    /// The topic.
    pub topic: String,
    /// Samples missing between the last one before and the first one after.
    pub lost: u64,
    /// Log time of the last sample before the outage, ns.
    pub from_log_ns: i64,
    /// Log time of the first sample after it, ns.
    pub to_log_ns: i64,
}

impl Outage {
    /// Log time between the samples either side, s.
    pub fn duration_s(&self) -> f64 {
        self.to_log_ns.saturating_sub(self.from_log_ns) as f64 * 1e-9
    }
}

/// How a recording ended.
#[derive(Debug, Clone)]
pub struct RecordReport {
    /// Final counters.
    pub stats: RecordStats,
    /// Devices whose process died, with the topic where it was noticed.
    pub died: Vec<(String, String)>,
    /// Streams that stopped and resumed, in the order they resumed.
    pub outages: Vec<Outage>,
    /// Whether the recording was interrupted (stop flag or signal).
    pub interrupted: bool,
    /// Topics of external devices with refused samples.
    pub rejected: Vec<(String, Rejected)>,
    /// What the live tap forwarded and skipped, when it had one ([`RecordOptions::live_tap`]).
    pub live: Option<TapReport>,
}

fn wall_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Ingest time of a run: from `first` until the file thread would have written the last sample
/// (at `last`) had its chunk been closed then. Chunks closed by then end when they were written;
/// chunks closed later (by a flush or the finish, after an idle wait) are counted at their
/// compression time, back to back.
pub fn ingest_seconds(first: Instant, last: Instant, report: &ChunkedReport) -> f64 {
    let mut end = last;
    let mut after = Duration::ZERO;
    for c in &report.chunks {
        if c.closed_at <= last {
            end = end.max(c.written_at);
        } else {
            after += c.written_at.saturating_duration_since(c.started_at);
        }
    }
    (end + after).saturating_duration_since(first).as_secs_f64()
}

/// Per-topic writer-side drops (best-effort samples refused while the file thread was behind).
struct Ingest {
    channels: Vec<u16>,
    droppable: Vec<bool>,
    writer_dropped: Vec<u64>,
    joined: Vec<bool>,
    alive_publishers: Vec<usize>,
    died: Vec<(String, String)>,
    first_sample: Option<Instant>,
    last_sample: Option<Instant>,
    /// Per topic: sequence number and log time of the newest sample.
    newest: Vec<Option<(u64, i64)>>,
    /// Per topic: a publisher died or a new one joined since the newest sample.
    publisher_changed: Vec<bool>,
    /// [`RecordOptions::newest_samples`], shared.
    shared_newest: Option<NewestSamples>,
    outages: Vec<Outage>,
    /// Per topic: samples of an external device refused.
    rejected: Vec<Rejected>,
    /// Per topic: connected publishers whose node is not the topic's declared device.
    foreign_publishers: Vec<usize>,
    /// Publishers of an external device's topic whose node is not that device: node, topic.
    unknown_devices: Vec<(String, String)>,
    joined_topics: Option<JoinedTopics>,
    /// Per topic: its index in [`RecordStats::external`], for an external device's topic.
    external_index: Vec<Option<usize>>,
    /// The live tap, offered every sample once it is in its chunk.
    live: Option<LiveTap>,
}

/// Samples of an external device's topic the writer refused, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejected {
    /// The payload does not decode as the topic's declared type.
    pub malformed: u64,
    /// The sequence number is not above the publisher's last one.
    pub out_of_order: u64,
    /// Sent while a publisher of another node than the declared device was on the topic.
    pub unknown_device: u64,
}

impl Rejected {
    fn total(&self) -> u64 {
        self.malformed + self.out_of_order + self.unknown_device
    }
}

/// Why an external device's sample is refused, or `None` when it is written.
fn refusal(
    topic: &RecordTopic,
    ingest: &Ingest,
    index: usize,
    header: &flexrec_bus::SampleHeader,
    payload: &[u8],
) -> Option<(&'static str, String)> {
    topic.checked_device.as_ref()?;
    if ingest.foreign_publishers[index] > 0 {
        return Some((
            "unknown_device",
            "a publisher of another bus node than the declared device is on the topic".into(),
        ));
    }
    if !ingest.publisher_changed[index]
        && let Some((last, _)) = ingest.newest[index]
        && header.seq <= last
    {
        return Some((
            "out_of_order",
            format!("sequence {} is not above the last one, {last}", header.seq),
        ));
    }
    match flexrec_schemas::msgs::check_cdr(&topic.type_name, payload) {
        Some(Ok(())) => None,
        Some(Err(e)) => Some(("malformed", e.to_string())),
        None => Some((
            "malformed",
            format!("{} is not a type of flexrec's message set", topic.type_name),
        )),
    }
}

fn counters_from(
    stats: &[TopicStats],
    writer_dropped: &[u64],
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
            writer_dropped: *w,
            queue_depth: s.queue_high_water as u32,
            alive: *alive,
        })
        .collect()
}

/// The MCAP message fields the writer makes of a bus sample's header (whatever its values: a
/// header is written by another process).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageFields {
    /// The message sequence: a replayed sample keeps the sequence number it had in its
    /// recording; else the bus sequence (its low 32 bits; the gap accounting uses all 64).
    pub sequence: u32,
    /// `log_time`: the session-timebase time, else the device time; negative times are 0.
    pub log_time_ns: u64,
    /// `publish_time`: the device time; negative times are 0.
    pub publish_time_ns: u64,
    /// The header's session-timebase time (else device time) as sent, ns.
    pub header_log_time_ns: i64,
    /// The publisher's wall clock at the send, ns.
    pub publish_wall_ns: i64,
}

impl MessageFields {
    /// The fields of `header`.
    pub fn of(header: &flexrec_bus::SampleHeader) -> Self {
        let log_ns = header.log_time_ns().unwrap_or(header.device_time_ns);
        Self {
            sequence: header.source_seq().unwrap_or(header.seq as u32),
            log_time_ns: log_ns.max(0) as u64,
            publish_time_ns: header.device_time_ns.max(0) as u64,
            header_log_time_ns: log_ns,
            publish_wall_ns: header.publish_wall_ns,
        }
    }

    /// Latency from the publisher's send to `now_wall_ns`, ns (saturating: a header's clock
    /// may be anything).
    pub fn latency_ns(&self, now_wall_ns: i64) -> i64 {
        now_wall_ns.saturating_sub(self.publish_wall_ns)
    }
}

/// Handles one bus event: a sample goes straight from shared memory into its open chunk.
fn on_event(
    event: BusEvent<'_>,
    mcap: &mut ChunkedWriter,
    ingest: &mut Ingest,
    stats: &mut RecordStats,
    streams: &[RecordTopic],
) -> flexrec_schemas::Result<()> {
    match event {
        BusEvent::Sample {
            topic,
            header,
            payload,
        } => {
            let received_wall_ns = wall_now_ns();
            if let Some((reason, detail)) =
                refusal(&streams[topic], ingest, topic, &header, payload)
            {
                let r = &mut ingest.rejected[topic];
                let count = match reason {
                    "unknown_device" => &mut r.unknown_device,
                    "out_of_order" => &mut r.out_of_order,
                    _ => &mut r.malformed,
                };
                *count += 1;
                let n = *count;
                // The first few of each reason, then one in a thousand: a device sending
                // garbage at 1 kHz must not flood the log.
                if n <= 5 || n.is_multiple_of(1000) {
                    tracing::warn!(
                        device = streams[topic].checked_device.as_deref().unwrap_or(""),
                        topic = %streams[topic].topic,
                        seq = header.seq,
                        refused = n,
                        "sample refused ({reason}): {detail}"
                    );
                }
                return Ok(());
            }
            let log_ns = header.log_time_ns().unwrap_or(header.device_time_ns);
            if std::mem::take(&mut ingest.publisher_changed[topic])
                && let Some((seq, from)) = ingest.newest[topic]
                && header.seq > seq
            {
                let outage = Outage {
                    topic: streams[topic].topic.clone(),
                    lost: header.seq - seq - 1,
                    from_log_ns: from,
                    to_log_ns: log_ns,
                };
                tracing::warn!(
                    "{}: streaming again after an outage of {:.2} s of log time ({} samples missing)",
                    outage.topic,
                    outage.duration_s(),
                    outage.lost
                );
                ingest.outages.push(outage);
            }
            ingest.newest[topic] = Some((header.seq, log_ns));
            if let Some(shared) = &ingest.shared_newest {
                shared.set(
                    &streams[topic].topic,
                    crate::launcher::ResumeAfter {
                        seq: header.seq,
                        publish_wall_ns: header.publish_wall_ns,
                    },
                );
            }
            // The file thread is behind by every chunk it may queue: a best-effort sample is
            // dropped (and counted) rather than making the never-drop streams wait behind it.
            if ingest.droppable[topic] && mcap.backlog_full() {
                ingest.writer_dropped[topic] += 1;
                return Ok(());
            }
            let record = MessageFields::of(&header);
            mcap.write_raw(
                ingest.channels[topic],
                record.sequence,
                record.log_time_ns,
                record.publish_time_ns,
                payload,
            )?;
            let now = Instant::now();
            stats.last_publish_unix_ns = Some(
                stats
                    .last_publish_unix_ns
                    .map_or(header.publish_wall_ns, |t| t.max(header.publish_wall_ns)),
            );
            let latency_ns = record.latency_ns(wall_now_ns());
            stats.latency.add(latency_ns);
            match ingest.external_index[topic] {
                Some(k) => {
                    let e = &mut stats.external[k];
                    e.latency.add(latency_ns);
                    e.bytes += payload.len() as u64;
                    e.messages += 1;
                    e.first_publish_ns.get_or_insert(header.publish_wall_ns);
                    e.last_publish_ns = Some(header.publish_wall_ns);
                }
                None => stats.builtin_latency.add(latency_ns),
            }
            stats
                .transport_latency
                .add(record.latency_ns(received_wall_ns));
            ingest.first_sample.get_or_insert(now);
            ingest.last_sample = Some(now);
            stats.bytes_written += payload.len() as u64;
            stats.messages_written += 1;
            if let Some(tap) = &mut ingest.live {
                tap.offer(
                    topic,
                    record.sequence,
                    record.log_time_ns,
                    record.publish_time_ns,
                    payload,
                );
            }
            let log_ns = record.header_log_time_ns;
            stats.last_log_time_ns = Some(stats.last_log_time_ns.map_or(log_ns, |l| l.max(log_ns)));
        }
        BusEvent::PublisherJoined { topic, peer } => {
            ingest.joined[topic] = true;
            ingest.alive_publishers[topic] += 1;
            ingest.publisher_changed[topic] = true;
            if let Some(device) = &streams[topic].checked_device
                && peer.node_name != *device
            {
                ingest.foreign_publishers[topic] += 1;
                tracing::error!(
                    device = %device,
                    topic = %streams[topic].topic,
                    node = %peer.node_name,
                    "a publisher of bus node {:?} (pid {:?}) joined a topic of device {device}: the topic's samples are refused while it is connected",
                    peer.node_name,
                    peer.pid
                );
                let entry = (peer.node_name.clone(), streams[topic].topic.clone());
                if !ingest.unknown_devices.contains(&entry) {
                    ingest.unknown_devices.push(entry);
                }
            } else if let Some(joined) = &ingest.joined_topics
                && let Ok(mut j) = joined.lock()
            {
                j.entry(streams[topic].topic.clone())
                    .or_insert(peer.node_name.clone());
            }
        }
        BusEvent::PublisherLeft { topic, peer } => {
            ingest.alive_publishers[topic] = ingest.alive_publishers[topic].saturating_sub(1);
            forget_foreign(ingest, &streams[topic], topic, &peer.node_name);
        }
        BusEvent::PublisherDied { topic, peer } => {
            ingest.alive_publishers[topic] = ingest.alive_publishers[topic].saturating_sub(1);
            forget_foreign(ingest, &streams[topic], topic, &peer.node_name);
            ingest.publisher_changed[topic] = true;
            let device = if peer.node_name.is_empty() {
                "unknown device".to_string()
            } else {
                peer.node_name
            };
            if !ingest.died.iter().any(|(d, _)| *d == device) {
                tracing::error!(
                    "device {device} died (noticed on {}): its streams stop here",
                    streams[topic].topic
                );
                ingest.died.push((device, streams[topic].topic.clone()));
            }
        }
        BusEvent::Tick => {}
    }
    Ok(())
}

/// Adds the domain's topics that live nodes opened but the recording has no stream of to
/// `seen`, logging each the first time.
fn note_other_topics(
    transport: &IoxTransport,
    specs: &[TopicSpec],
    seen: &mut BTreeMap<String, std::collections::BTreeSet<String>>,
) {
    let others = match transport.other_topics(specs) {
        Ok(o) => o,
        Err(e) => {
            tracing::debug!("{e}");
            return;
        }
    };
    for other in others.into_iter().filter(|o| !o.nodes.is_empty()) {
        let nodes = seen.entry(other.topic.clone()).or_default();
        for node in other.nodes {
            if nodes.insert(node.clone()) {
                tracing::error!(
                    topic = %other.topic,
                    node = %node,
                    "bus node {node} opened topic {} that no device of the session declares: it is not recorded",
                    other.topic
                );
            }
        }
    }
}

/// A publisher of node `node` left topic `index`: one foreign publisher fewer if it was one.
fn forget_foreign(ingest: &mut Ingest, topic: &RecordTopic, index: usize, node: &str) {
    if topic.checked_device.as_deref().is_some_and(|d| d != node) {
        ingest.foreign_publishers[index] = ingest.foreign_publishers[index].saturating_sub(1);
    }
}

/// The `flexrec.device_contract` metadata record every recording of the writer carries: the
/// version of the device contract (`docs/device-contract.md`,
/// [`flexrec_bus::DEVICE_CONTRACT_VERSION`]) its samples arrived by, the bus sample header it
/// read (iceoryx2 type name and size) and the session document format devices are handed.
pub fn device_contract_record() -> BTreeMap<String, String> {
    let mut record = BTreeMap::new();
    record.insert(
        "version".to_string(),
        flexrec_bus::DEVICE_CONTRACT_VERSION.to_string(),
    );
    record.insert(
        "sample_header".to_string(),
        format!(
            "{} ({} bytes)",
            flexrec_bus::sample_header_type_name(),
            std::mem::size_of::<flexrec_bus::SampleHeader>()
        ),
    );
    record.insert(
        "session_document".to_string(),
        crate::document::DOCUMENT_FORMAT.to_string(),
    );
    record
}

/// Records until every publisher has left (or died), or `stop` is set. `progress` is called
/// about every status period. The calling thread receives from the bus and copies each sample
/// into its chunk; the chunked writer's `mcap-chunks` thread compresses and writes the chunks.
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
        .map(|s| s.bus_topic(opts.lossless_bus))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let mut receiver = transport.receiver(&specs)?;
    let links_now = || {
        opts.link_status
            .as_ref()
            .map(LinkStatus::counters)
            .unwrap_or_default()
    };
    let policy = opts.writer;
    let mut mcap = ChunkedWriter::create(
        &opts.out,
        policy.writer_options().max_write_rate(slow_disk_rate()),
    )?;
    // After the file thread exists: threads inherit the policy, and compression stays normal.
    let _realtime = opts
        .realtime
        .then(|| flexrec_bus::realtime::RealtimeGuard::enter("writer"));
    let mut channels = Vec::with_capacity(opts.streams.len());
    for s in &opts.streams {
        channels.push(mcap.add_topic_by_name(
            &s.topic,
            &s.type_name,
            s.qos,
            policy.for_class(s.class),
        )?);
    }
    let status_topic =
        mcap.add_topic::<StreamStatus>(topics::STREAM_STATUS.name(), Qos::Reliable, policy.other)?;
    // The contract is this writer's own record: one copied from a played file names the
    // contract that file was recorded under, not the one its samples arrived by here.
    for (name, values) in &opts.metadata {
        if name != DEVICE_CONTRACT_METADATA {
            mcap.add_metadata(name, values)?;
        }
    }
    mcap.add_metadata(DEVICE_CONTRACT_METADATA, &device_contract_record())?;
    for a in &opts.attachments {
        mcap.attach(a)?;
    }
    if let Some((t, tf)) = &opts.tf_static {
        let topic = mcap.add_topic::<TFMessage>(
            topics::TF_STATIC.name(),
            topics::TF_STATIC.qos(),
            policy.other,
        )?;
        mcap.write(topic, *t as u64, *t as u64, tf)?;
    }

    let n = opts.streams.len();
    let mut ingest = Ingest {
        channels,
        droppable: opts
            .streams
            .iter()
            .map(|s| s.class.droppable() && !opts.lossless_bus && !s.lossless)
            .collect(),
        writer_dropped: vec![0; n],
        joined: vec![false; n],
        alive_publishers: vec![0; n],
        died: Vec::new(),
        first_sample: None,
        last_sample: None,
        newest: vec![None; n],
        publisher_changed: vec![false; n],
        shared_newest: opts.newest_samples.clone(),
        outages: Vec::new(),
        rejected: vec![Rejected::default(); n],
        foreign_publishers: vec![0; n],
        unknown_devices: Vec::new(),
        joined_topics: opts.joined.clone(),
        external_index: Vec::with_capacity(n),
        live: opts
            .live
            .as_ref()
            .and_then(|slot| slot.0.lock().unwrap_or_else(|e| e.into_inner()).take()),
    };
    let mut stats = RecordStats::default();
    for s in &opts.streams {
        ingest
            .external_index
            .push(s.checked_device.as_ref().map(|device| {
                stats.external.push(ExternalTopicStats {
                    topic: s.topic.clone(),
                    device: device.clone(),
                    ..Default::default()
                });
                stats.external.len() - 1
            }));
    }
    let mut other_topics: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    let mut sources_finished_at: Option<Instant> = None;
    let mut next_status = Instant::now() + opts.status_period;
    let mut next_flush = Instant::now() + opts.flush_period;
    let started = Instant::now();
    let mut failed: Option<flexrec_schemas::Error> = None;
    let streams = &opts.streams;
    while !stop.load(Ordering::Relaxed) {
        receiver.wait(Duration::from_millis(50), |event| {
            if failed.is_none()
                && let Err(e) = on_event(event, &mut mcap, &mut ingest, &mut stats, streams)
            {
                failed = Some(e);
            }
        })?;
        if let Some(e) = failed.take() {
            return Err(e.into());
        }
        let now = Instant::now();
        if now >= next_status {
            next_status = now + opts.status_period;
            if opts.report_other_topics {
                note_other_topics(&transport, &specs, &mut other_topics);
            }
            let alive: Vec<bool> = ingest.alive_publishers.iter().map(|a| *a > 0).collect();
            stats.streams = counters_from(receiver.stats(), &ingest.writer_dropped, &alive);
            stats.elapsed_s = ingest
                .first_sample
                .map(|f| f.elapsed().as_secs_f64())
                .unwrap_or(0.0);
            if let Some(t) = stats.last_log_time_ns {
                let msg = StreamStatus {
                    header: Header::new(t, "flexrec"),
                    streams: stats.streams.clone(),
                    links: links_now(),
                };
                mcap.write(status_topic, t as u64, t as u64, &msg)?;
            }
            progress(&stats);
        }
        if now >= next_flush {
            next_flush = now + opts.flush_period;
            // Close the chunks: a crash from here on loses at most one flush period (plus the
            // file thread's backlog).
            mcap.flush()?;
        }
        if mcap.disk_full().is_some() {
            // The caller reports it, once, with what was kept.
            tracing::debug!("{}: disk full, finalizing", opts.out.display());
            break;
        }
        let none_alive = ingest.alive_publishers.iter().all(|a| *a == 0);
        // Finished: every stream had its publisher and all are gone; or the caller says the
        // publishing processes have exited (then their last samples are drained, and a dead
        // publisher the liveness check has not reported yet is given two seconds).
        if ingest.joined.iter().all(|j| *j) && none_alive && opts.sources_finished.is_none() {
            break;
        }
        if let Some(flag) = &opts.sources_finished
            && flag.load(Ordering::Relaxed)
        {
            // A device that joined on its own (`flexrec device --join`) is no process of the
            // caller: it is waited for while it streams.
            let since = *sources_finished_at.get_or_insert_with(Instant::now);
            let idle = ingest
                .last_sample
                .is_none_or(|t| t.elapsed() > Duration::from_secs(1));
            if none_alive || (since.elapsed() > Duration::from_secs(2) && idle) {
                break;
            }
        }
        if !ingest.joined.iter().any(|j| *j) && started.elapsed() > opts.join_timeout {
            tracing::warn!("no device joined within {:?}", opts.join_timeout);
            break;
        }
    }
    // Final drain. On a full disk its samples go into chunks that the file thread counts as
    // lost, so every sample received is either in the file or in `disk_full_lost.<topic>`.
    receiver.poll(|event| {
        if failed.is_none()
            && let Err(e) = on_event(event, &mut mcap, &mut ingest, &mut stats, streams)
        {
            failed = Some(e);
        }
    })?;
    if let Some(e) = failed.take() {
        return Err(e.into());
    }
    let interrupted = stop.load(Ordering::Relaxed);
    let alive: Vec<bool> = ingest.alive_publishers.iter().map(|a| *a > 0).collect();
    stats.streams = counters_from(receiver.stats(), &ingest.writer_dropped, &alive);
    stats.elapsed_s = ingest
        .first_sample
        .map(|f| f.elapsed().as_secs_f64())
        .unwrap_or(0.0);
    // Stamped on the data's timebase (its newest log time, else the static transforms' time);
    // with neither there is no timebase to stamp it on, and the counters go only into the
    // `flexrec.stream_status` metadata below. Not on a full disk: there is no room for it.
    if let Some(t) = stats
        .last_log_time_ns
        .or(opts.tf_static.as_ref().map(|(t, _)| *t))
        .filter(|_| mcap.disk_full().is_none())
    {
        mcap.write(
            status_topic,
            t as u64,
            t as u64,
            &StreamStatus {
                header: Header::new(t, "flexrec"),
                streams: stats.streams.clone(),
                links: links_now(),
            },
        )?;
    }
    // Every closed chunk through the file thread: a full disk has counted what it lost.
    mcap.settle(Duration::from_secs(30))?;
    let disk_full = mcap.disk_full();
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
    if let Some(full) = &disk_full {
        for (s, channel) in stats.streams.iter().zip(&ingest.channels) {
            let lost = full.lost_messages.get(channel).copied().unwrap_or(0);
            if lost > 0 {
                final_status.insert(format!("disk_full_lost.{}", s.topic), lost.to_string());
            }
        }
        final_status.insert(
            "disk_full".into(),
            format!(
                "{}; data section cut back to {} bytes ({} messages kept, {} not written)",
                full.reason,
                full.kept_bytes,
                full.kept_messages,
                full.lost_total()
            ),
        );
    }
    for (device, topic) in &ingest.died {
        final_status.insert(format!("died.{device}"), format!("noticed on {topic}"));
    }
    for (s, r) in opts.streams.iter().zip(&ingest.rejected) {
        if r.total() > 0 {
            final_status.insert(
                format!("rejected.{}", s.topic),
                format!(
                    "malformed={} out_of_order={} unknown_device={}",
                    r.malformed, r.out_of_order, r.unknown_device
                ),
            );
        }
    }
    if opts.report_other_topics {
        note_other_topics(&transport, &specs, &mut other_topics);
    }
    for (topic, nodes) in &other_topics {
        final_status.insert(
            format!("unknown_topic.{topic}"),
            nodes.iter().cloned().collect::<Vec<_>>().join(","),
        );
    }
    for (node, topic) in &ingest.unknown_devices {
        final_status
            .entry(format!("unknown_device.{node}"))
            .and_modify(|v| {
                v.push(',');
                v.push_str(topic)
            })
            .or_insert_with(|| topic.clone());
    }
    if let Some(failures) = &opts.device_failures {
        let failures = failures.lock().map(|f| f.clone()).unwrap_or_default();
        for (device, how) in failures {
            final_status
                .entry(format!("died.{device}"))
                .or_insert_with(|| format!("process {how}"));
        }
    }
    if let Some(restarts) = &opts.device_restarts {
        let restarts = restarts.lock().map(|f| f.clone()).unwrap_or_default();
        let mut by_device: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for (device, how) in restarts {
            by_device.entry(device).or_default().push(how);
        }
        for (device, hows) in by_device {
            final_status.insert(
                format!("restarted.{device}"),
                format!("{} time(s): {}", hows.len(), hows.join("; ")),
            );
        }
    }
    let mut outages: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    for o in &ingest.outages {
        outages.entry(&o.topic).or_default().push(format!(
            "lost={} duration_s={:.3} from_log_ns={} to_log_ns={}",
            o.lost,
            o.duration_s(),
            o.from_log_ns,
            o.to_log_ns
        ));
    }
    for (topic, list) in outages {
        final_status.insert(format!("outage.{topic}"), list.join("; "));
    }
    if let Some(links) = &opts.link_status {
        final_status.extend(links.entries());
        let record = links.link_record();
        if !record.is_empty() {
            mcap.add_metadata(LINK_METADATA, &record)?;
        }
    }
    final_status.insert("interrupted".into(), interrupted.to_string());
    mcap.add_metadata(STREAM_STATUS_METADATA, &final_status)?;
    let live = ingest.live.take().map(|tap| tap.report());
    if let Some(live) = &live {
        mcap.add_metadata(LIVE_METADATA, &live.metadata())?;
    }
    let report = mcap.finish()?;
    for c in &report.chunks {
        stats.chunk_latency.add(
            c.written_at
                .saturating_duration_since(c.closed_at)
                .as_nanos() as i64,
        );
    }
    if let (Some(first), Some(last)) = (ingest.first_sample, ingest.last_sample) {
        stats.ingest_s = ingest_seconds(first, last, &report);
    }
    progress(&stats);
    if let Some(full) = report.disk_full {
        return Err(crate::RecorderError::DiskFull {
            path: opts.out.clone(),
            kept_messages: full.kept_messages,
            kept_mb: full.kept_bytes as f64 / 1e6,
            recorded_s: full
                .kept_log_times
                .map_or(0.0, |(a, b)| b.saturating_sub(a) as f64 * 1e-9),
            lost_messages: full.lost_total(),
        });
    }
    Ok(RecordReport {
        stats,
        died: ingest.died,
        outages: ingest.outages,
        interrupted,
        rejected: opts
            .streams
            .iter()
            .zip(ingest.rejected)
            .filter(|(_, r)| r.total() > 0)
            .map(|(s, r)| (s.topic.clone(), r))
            .collect(),
        live,
    })
}
