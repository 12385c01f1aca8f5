//! Republishing a recording onto the iceoryx2 bus at the recorded timing, like `ros2 bag play`.
//!
//! Each topic becomes a bus topic with the policy and queue depth of its stream class (the
//! catalogue's, or for other topics one inferred from the type and recorded QoS:
//! [`flexrec_schemas::topics::class_of_channel`]), the same table devices and `flexrec record`
//! use, so their services agree whichever process starts first. A latched topic (`/tf_static`,
//! or any channel recorded transient local: [`latched_history_of_channel`]) keeps its newest
//! sample for receivers that subscribe later, while the player runs. Its initial payload reservation
//! is the topic's largest payload in the file (found by a first pass, [`plan`]). A receiver that
//! wants to subscribe builds the same specs with [`plan`].
//!
//! Before it publishes, the player announces on its domain what it plays ([`Announcement`]: the
//! source file, rate, window, topics, the file's metadata and attachments), and waits for its
//! receivers with the bus's hello/acknowledge handshake, so a reliable topic loses nothing.
//! Samples carry the recorded publish time as device time, the recorded log time and the
//! recorded sequence number (as the source sequence; the bus sequence counts this player's
//! samples, across passes).

use crate::{ReplayError, Result};
use flexrec_bus::{
    IoxPublisher, IoxTransport, Publisher, QosClass, SampleTimes, TopicSpec, Transport,
};
use flexrec_schemas::mcap_io::{
    Attachment, FileEvent, McapReader, Qos, RawMessage, ReadFilter, STREAM_STATUS_METADATA, qos_of,
};
use flexrec_schemas::topics::{StreamClass, class_of_channel, latched_history_of_channel};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Default bus domain of `flexrec play`.
pub const DEFAULT_DOMAIN: &str = "flexrec_play";

/// The name of a player's announcement on its domain ([`flexrec_bus::IoxTransport::announce`]).
pub const ANNOUNCEMENT: &str = "play";

/// The metadata record a recording of a replay carries: the source file, rate and window.
pub const REPLAY_METADATA: &str = "flexrec.replay";

/// Options of [`play`].
#[derive(Debug, Clone)]
pub struct PlayOptions {
    rate: f64,
    looped: bool,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
    topics: Option<Vec<String>>,
    spin_ns: u64,
    realtime: bool,
    passes: Option<u64>,
    wait_for_subscribers: Option<usize>,
    hold: bool,
}

impl Default for PlayOptions {
    fn default() -> Self {
        Self {
            rate: 1.0,
            looped: false,
            start_ns: None,
            end_ns: None,
            topics: None,
            spin_ns: 300_000,
            realtime: true,
            passes: None,
            wait_for_subscribers: None,
            hold: false,
        }
    }
}

impl PlayOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Playback speed as a multiple of the recorded rate. Default: 1.0.
    pub fn rate(mut self, rate: f64) -> Self {
        self.rate = rate;
        self
    }
    /// Start again from the beginning at the end, until stopped (or [`PlayOptions::passes`]
    /// passes). Default: false.
    pub fn looped(mut self, on: bool) -> Self {
        self.looped = on;
        self
    }
    /// When looping, stop after `n` passes over the file. Default: none (until stopped).
    pub fn passes(mut self, n: u64) -> Self {
        self.passes = Some(n.max(1));
        self
    }
    /// Before the first sample, wait until `n` receivers have subscribed (a receiving process
    /// counts once it subscribes to one of the played topics) and have acknowledged the
    /// handshake. Default: none, which waits for the receivers present when playback starts and
    /// for every recorder listening for this player's announcement (`flexrec record
    /// --from-play`).
    pub fn wait_for_subscribers(mut self, n: usize) -> Self {
        self.wait_for_subscribers = Some(n);
        self
    }
    /// After the last message, keep the publishers (and with them the latched topics' newest
    /// samples, such as `/tf_static`, and the announcement) on the bus until `stop` is set, so a
    /// receiver that subscribes after playback still gets them; without it they end with
    /// [`play`]. Default: false.
    pub fn hold(mut self, on: bool) -> Self {
        self.hold = on;
        self
    }
    /// Only messages with log time >= `ns` (session timebase). Default: from the first message.
    pub fn start_ns(mut self, ns: u64) -> Self {
        self.start_ns = Some(ns);
        self
    }
    /// Only messages with log time < `ns`. Default: to the last message.
    pub fn end_ns(mut self, ns: u64) -> Self {
        self.end_ns = Some(ns);
        self
    }
    /// Only these topics. Default: every topic.
    pub fn topics(mut self, topics: Vec<String>) -> Self {
        self.topics = Some(topics);
        self
    }
    /// Busy-wait this long before each send instead of sleeping, for sub-millisecond timing.
    /// Default: 300 µs.
    pub fn spin(mut self, spin: Duration) -> Self {
        self.spin_ns = spin.as_nanos() as u64;
        self
    }

    /// Send from a real-time (`SCHED_FIFO`, lowest real-time priority) thread while playing,
    /// so other work on a busy machine does not delay the sends; the calling thread's policy is
    /// restored at the end, and playback goes on at normal priority (with a warning) where the
    /// OS does not permit it. Default: true.
    pub fn realtime(mut self, on: bool) -> Self {
        self.realtime = on;
        self
    }

    fn filter(&self) -> ReadFilter {
        let mut f = ReadFilter::new();
        if let Some(t) = &self.topics {
            f = f.topics(t.clone());
        }
        if let Some(s) = self.start_ns {
            f = f.start_ns(s);
        }
        if let Some(e) = self.end_ns {
            f = f.end_ns(e);
        }
        f
    }
}

/// One topic of a playback plan.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannedTopic {
    /// The bus specification.
    pub spec: TopicSpec,
    /// ROS 2 type.
    pub type_name: String,
    /// The stream class the bus policy comes from.
    pub class: StreamClass,
    /// The QoS the source file recorded.
    pub qos: Qos,
    /// Messages to play.
    pub messages: u64,
    /// The largest payload, bytes.
    pub max_bytes: usize,
}

/// The bus topics a file plays on, the log-time range it covers, and what else the file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct PlayPlan {
    /// Topics by name.
    pub topics: BTreeMap<String, PlannedTopic>,
    /// First and last log time played, ns.
    pub log_time_range_ns: Option<(u64, u64)>,
    /// The file's metadata records, in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The file's attachments, in file order.
    pub attachments: Vec<Attachment>,
}

/// The bus policy of a stream class: the table devices and `flexrec record` use.
pub fn class_qos(class: StreamClass) -> QosClass {
    QosClass::new(class.droppable(), class.bus_queue_depth())
}

/// The bus topic of a recorded channel: the policy and queue depth of its class.
pub fn bus_qos(topic: &str, type_name: &str, qos: Qos) -> QosClass {
    class_qos(class_of_channel(topic, type_name, qos))
}

/// Reads `path` once to find every topic's spec (stream class, largest payload), the played
/// log-time range, the metadata and the attachments.
pub fn plan(path: &Path, options: &PlayOptions) -> Result<PlayPlan> {
    let reader = McapReader::open(path)?;
    let filter = options.filter();
    let mut sizes: BTreeMap<String, (Qos, String, usize, u64)> = BTreeMap::new();
    let mut range: Option<(u64, u64)> = None;
    let mut metadata = Vec::new();
    let mut attachments = Vec::new();
    for event in reader.events()? {
        let m = match event? {
            FileEvent::Message(m) => m,
            FileEvent::Metadata { name, values } => {
                metadata.push((name, values));
                continue;
            }
            FileEvent::Attachment(a) => {
                attachments.push(a);
                continue;
            }
            _ => continue,
        };
        if !filter.accepts(&m.channel.topic, m.log_time_ns) {
            continue;
        }
        let entry = sizes
            .entry(m.channel.topic.clone())
            .or_insert_with(|| (qos_of(&m.channel), m.channel.type_name().to_string(), 0, 0));
        entry.2 = entry.2.max(m.data.len());
        entry.3 += 1;
        let t = m.log_time_ns;
        range = Some(range.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
    }
    let mut topics = BTreeMap::new();
    for (topic, (qos, type_name, max_len, messages)) in sizes {
        let class = class_of_channel(&topic, &type_name, qos);
        let spec = TopicSpec::new(&topic, class_qos(class))
            .and_then(|spec| spec.latched(latched_history_of_channel(&topic, qos)))
            .map_err(|source| ReplayError::Bus {
                topic: topic.clone(),
                source,
            })?
            .initial_max_len(max_len.max(1));
        topics.insert(
            topic,
            PlannedTopic {
                spec,
                type_name,
                class,
                qos,
                messages,
                max_bytes: max_len,
            },
        );
    }
    Ok(PlayPlan {
        topics,
        log_time_range_ns: range,
        metadata,
        attachments,
    })
}

/// One topic of an [`Announcement`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnnouncedTopic {
    /// ROS topic.
    pub topic: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: String,
    /// Its stream class (bus policy and queue depth).
    pub class: StreamClass,
    /// The QoS the source recorded: `reliable`, `best_effort` or `latched`.
    pub qos: String,
    /// Messages per pass.
    pub messages: u64,
    /// The largest payload, bytes.
    pub max_bytes: usize,
}

/// An attachment of an [`Announcement`] (its bytes follow the announcement's JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AnnouncedAttachment {
    /// File name.
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Session-timebase time it refers to, ns.
    pub log_time_ns: u64,
    /// When it was created, ns since the Unix epoch.
    pub create_time_ns: u64,
    /// Its length, bytes.
    pub len: usize,
}

/// What a player announces on its domain before it publishes, so that a recorder can write a
/// faithful copy: the source, the played window, every topic, the file's metadata and
/// attachments. On the bus: a little-endian `u32` length, the JSON, then the attachments'
/// bytes back to back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Announcement {
    /// The wire format version ([`Announcement::FORMAT`]).
    pub format: u32,
    /// The played file, as given to the player.
    pub source: String,
    /// Playback speed as a multiple of the recorded rate.
    pub rate: f64,
    /// Passes over the file: 1 without looping, none when looping until stopped.
    pub passes: Option<u64>,
    /// The window's start (log time, ns), if one was given.
    pub start_ns: Option<u64>,
    /// The window's end (log time, ns, exclusive), if one was given.
    pub end_ns: Option<u64>,
    /// Only these topics, if a list was given.
    pub topic_filter: Option<Vec<String>>,
    /// First and last log time played, ns.
    pub log_time_range_ns: Option<(u64, u64)>,
    /// The topics played.
    pub topics: Vec<AnnouncedTopic>,
    /// The source's metadata records.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The source's attachments.
    pub attachments: Vec<AnnouncedAttachment>,
}

fn qos_name(qos: Qos) -> &'static str {
    match qos {
        Qos::Reliable => "reliable",
        Qos::BestEffort => "best_effort",
        Qos::Latched => "latched",
    }
}

/// The QoS named by an [`AnnouncedTopic`].
pub fn parse_qos(name: &str) -> Option<Qos> {
    match name {
        "reliable" => Some(Qos::Reliable),
        "best_effort" => Some(Qos::BestEffort),
        "latched" => Some(Qos::Latched),
        _ => None,
    }
}

impl Announcement {
    /// The current wire format.
    pub const FORMAT: u32 = 1;

    /// The announcement of playing `plan` of `path` with `options`.
    pub fn new(path: &Path, plan: &PlayPlan, options: &PlayOptions) -> Self {
        Self {
            format: Self::FORMAT,
            source: path.display().to_string(),
            rate: options.rate,
            passes: if options.looped {
                options.passes
            } else {
                Some(1)
            },
            start_ns: options.start_ns,
            end_ns: options.end_ns,
            topic_filter: options.topics.clone(),
            log_time_range_ns: plan.log_time_range_ns,
            topics: plan
                .topics
                .iter()
                .map(|(topic, p)| AnnouncedTopic {
                    topic: topic.clone(),
                    type_name: p.type_name.clone(),
                    class: p.class,
                    qos: qos_name(p.qos).to_string(),
                    messages: p.messages,
                    max_bytes: p.max_bytes,
                })
                .collect(),
            metadata: plan.metadata.clone(),
            attachments: plan
                .attachments
                .iter()
                .map(|a| AnnouncedAttachment {
                    name: a.name.clone(),
                    media_type: a.media_type.clone(),
                    log_time_ns: a.log_time_ns,
                    create_time_ns: a.create_time_ns,
                    len: a.data.len(),
                })
                .collect(),
        }
    }

    /// The bytes on the bus: the JSON's length, the JSON, the attachments' bytes.
    pub fn to_bytes(&self, attachments: &[Attachment]) -> Vec<u8> {
        let json = serde_json::to_vec(self).unwrap_or_default();
        let mut out = Vec::with_capacity(
            4 + json.len() + attachments.iter().map(|a| a.data.len()).sum::<usize>(),
        );
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        for a in attachments {
            out.extend_from_slice(&a.data);
        }
        out
    }

    /// Decodes [`Announcement::to_bytes`]: the announcement and the attachments with their bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<(Self, Vec<Attachment>)> {
        let bad = |reason: String| ReplayError::Announcement { reason };
        let len = bytes
            .get(..4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            .ok_or_else(|| {
                bad(format!(
                    "{} bytes, shorter than its length field",
                    bytes.len()
                ))
            })?;
        let json = bytes.get(4..4 + len).ok_or_else(|| {
            bad(format!(
                "says {len} bytes of JSON, carries {}",
                bytes.len() - 4
            ))
        })?;
        let announcement: Announcement = serde_json::from_slice(json)
            .map_err(|e| bad(format!("not a play announcement: {e}")))?;
        if announcement.format != Self::FORMAT {
            return Err(bad(format!(
                "format {} (this flexrec reads format {}): play and record must be the same flexrec build",
                announcement.format,
                Self::FORMAT
            )));
        }
        let mut rest = &bytes[4 + len..];
        let mut attachments = Vec::with_capacity(announcement.attachments.len());
        for a in &announcement.attachments {
            if rest.len() < a.len {
                return Err(bad(format!(
                    "attachment {} says {} bytes, {} left",
                    a.name,
                    a.len,
                    rest.len()
                )));
            }
            let (data, tail) = rest.split_at(a.len);
            rest = tail;
            attachments.push(Attachment {
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                log_time_ns: a.log_time_ns,
                create_time_ns: a.create_time_ns,
                data: data.to_vec(),
            });
        }
        Ok((announcement, attachments))
    }

    /// The source's metadata a copy carries: every record but the source's own delivery counters
    /// (`flexrec.stream_status`, which the recorder writes anew) and replay record.
    pub fn copied_metadata(&self) -> impl Iterator<Item = &(String, BTreeMap<String, String>)> {
        self.metadata
            .iter()
            .filter(|(name, _)| name != STREAM_STATUS_METADATA && name != REPLAY_METADATA)
    }

    /// The `flexrec.replay` record of a recording of this playback.
    pub fn replay_metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let opt = |v: Option<u64>| v.map_or_else(|| "none".to_string(), |v| v.to_string());
        m.insert("source".into(), self.source.clone());
        m.insert("rate".into(), self.rate.to_string());
        m.insert(
            "passes".into(),
            self.passes
                .map_or_else(|| "until stopped".to_string(), |p| p.to_string()),
        );
        m.insert("window_start_ns".into(), opt(self.start_ns));
        m.insert("window_end_ns".into(), opt(self.end_ns));
        if let Some((first, last)) = self.log_time_range_ns {
            m.insert("first_log_time_ns".into(), first.to_string());
            m.insert("last_log_time_ns".into(), last.to_string());
        }
        m.insert(
            "topics".into(),
            self.topic_filter
                .as_ref()
                .map_or_else(|| "all".to_string(), |t| t.join(",")),
        );
        m.insert(
            "messages_per_pass".into(),
            self.topics
                .iter()
                .map(|t| t.messages)
                .sum::<u64>()
                .to_string(),
        );
        m
    }
}

/// What [`play`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlaySummary {
    /// Samples published.
    pub published: u64,
    /// Passes over the file.
    pub passes: u64,
    /// Send-time error against the recorded timing (actual - scheduled), µs, sorted.
    pub timing_error_us: Vec<f64>,
    /// Why reading stopped early (damaged input), if it did.
    pub stopped: Option<String>,
    /// What the live tap forwarded and skipped ([`play_with_tap`]).
    pub live: Option<flexrec_schemas::live::TapReport>,
}

impl PlaySummary {
    /// The `q` quantile (0..=1) of the absolute timing error, µs.
    pub fn timing_error_quantile_us(&self, q: f64) -> Option<f64> {
        if self.timing_error_us.is_empty() {
            return None;
        }
        let mut abs: Vec<f64> = self.timing_error_us.iter().map(|e| e.abs()).collect();
        abs.sort_by(|a, b| a.total_cmp(b));
        let i = ((abs.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        Some(abs[i])
    }
}

/// Plays `path` onto the bus domain `domain` as node `node_name`, until the end (or, looped,
/// until `stop` is set). `on_sample` sees every published sample's topic and log time.
pub fn play(
    path: &Path,
    domain: &str,
    options: &PlayOptions,
    stop: &AtomicBool,
    on_sample: &mut dyn FnMut(&str, u64),
) -> Result<PlaySummary> {
    play_with_tap(path, domain, options, stop, on_sample, &mut |_| Ok(None))
}

/// [`play`] with a live tap: `make_tap` is given the plan once it is read and may return a tap
/// over the plan's topics in their order ([`PlayPlan::topics`]); each published sample is then
/// offered to it ([`flexrec_schemas::live::LiveTap::offer`], which never blocks). An error of
/// `make_tap` (its reason) ends the playback before anything is published.
pub fn play_with_tap(
    path: &Path,
    domain: &str,
    options: &PlayOptions,
    stop: &AtomicBool,
    on_sample: &mut dyn FnMut(&str, u64),
    make_tap: &mut dyn FnMut(
        &PlayPlan,
    )
        -> std::result::Result<Option<flexrec_schemas::live::LiveTap>, String>,
) -> Result<PlaySummary> {
    if !(options.rate.is_finite() && options.rate > 0.0) {
        return Err(ReplayError::Option {
            option: "--rate",
            value: options.rate.to_string(),
            reason: "must be a positive number".into(),
        });
    }
    let bus_domain = flexrec_bus::BusDomain::new(domain).map_err(|source| ReplayError::Bus {
        topic: domain.to_string(),
        source,
    })?;
    let plan = plan(path, options)?;
    let mut tap = make_tap(&plan).map_err(|reason| ReplayError::Option {
        option: "--live",
        value: path.display().to_string(),
        reason,
    })?;
    let mut summary = play_plan(
        path,
        domain,
        &bus_domain,
        plan,
        options,
        stop,
        on_sample,
        &mut tap,
    )?;
    summary.live = tap.map(|t| t.report());
    Ok(summary)
}

#[allow(clippy::too_many_arguments)]
fn play_plan(
    path: &Path,
    domain: &str,
    bus_domain: &flexrec_bus::BusDomain,
    plan: PlayPlan,
    options: &PlayOptions,
    stop: &AtomicBool,
    on_sample: &mut dyn FnMut(&str, u64),
    tap: &mut Option<flexrec_schemas::live::LiveTap>,
) -> Result<PlaySummary> {
    let tap_index: BTreeMap<&str, usize> = plan
        .topics
        .keys()
        .enumerate()
        .map(|(i, t)| (t.as_str(), i))
        .collect();
    let transport =
        IoxTransport::new(bus_domain, "flexrec_play").map_err(|source| ReplayError::Bus {
            topic: domain.to_string(),
            source,
        })?;
    let mut publishers = BTreeMap::new();
    for (topic, planned) in &plan.topics {
        let publisher = transport
            .publisher(&planned.spec)
            .map_err(|source| ReplayError::Bus {
                topic: topic.clone(),
                source,
            })?;
        publishers.insert(topic.clone(), publisher);
    }
    // Announced once every publisher exists: a recorder that subscribes on the announcement
    // finds them all, and the handshake below attaches it to them at once.
    let announcement = Announcement::new(path, &plan, options);
    let announcer = transport
        .announce(ANNOUNCEMENT, &announcement.to_bytes(&plan.attachments))
        .map_err(|source| ReplayError::Bus {
            topic: domain.to_string(),
            source,
        })?;
    wait_for_receivers(&publishers, &announcer, options, stop, domain)?;
    let mut summary = PlaySummary::default();
    let _realtime = options
        .realtime
        .then(|| flexrec_bus::realtime::RealtimeGuard::enter("play"));
    let Some((first_ns, _)) = plan.log_time_range_ns else {
        return Ok(summary);
    };
    let path_buf: PathBuf = path.to_path_buf();
    loop {
        summary.passes += 1;
        let reader = McapReader::open(&path_buf)?;
        let mut order = LogTimeOrder::new(&plan);
        // A named reader thread decompresses and puts the messages in log-time order ahead of
        // the sends (reading far ahead for sparse topics included), so neither delays a send.
        let (tx, rx) = std::sync::mpsc::sync_channel::<flexrec_schemas::Result<RawMessage>>(
            READ_AHEAD_MESSAGES,
        );
        let queued = Arc::new(AtomicUsize::new(0));
        let reader_done = Arc::new(AtomicBool::new(false));
        let filter = options.filter();
        let reader_thread = {
            let (queued, reader_done) = (queued.clone(), reader_done.clone());
            std::thread::Builder::new()
                .name("play-reader".into())
                .spawn(move || -> flexrec_schemas::Result<()> {
                    // Threads inherit the real-time policy: decompression runs at normal priority.
                    flexrec_bus::realtime::leave_realtime();
                    let _done = SetOnDrop(reader_done);
                    let mut messages = reader.messages(filter)?;
                    let mut failed = None;
                    loop {
                        while !order.ready() {
                            match messages.next() {
                                Some(Ok(m)) => order.push(m),
                                Some(Err(e)) => {
                                    failed = Some(e);
                                    order.close();
                                }
                                None => order.close(),
                            }
                        }
                        let Some(m) = order.pop() else { break };
                        if tx.send(Ok(m)).is_err() {
                            return Ok(());
                        }
                        queued.fetch_add(1, Ordering::Relaxed);
                    }
                    if let Some(e) = failed {
                        let _ = tx.send(Err(e));
                        queued.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(())
                })
                .map_err(|e| ReplayError::Option {
                    option: "play",
                    value: path_buf.display().to_string(),
                    reason: format!("cannot start the reader thread: {e}"),
                })?
        };
        // The clock starts once the read-ahead is full (or the file is read).
        while queued.load(Ordering::Relaxed) < READ_AHEAD_MESSAGES
            && !reader_done.load(Ordering::Relaxed)
            && !stop.load(Ordering::Relaxed)
        {
            std::thread::sleep(Duration::from_millis(1));
        }
        let start = Instant::now();
        for item in rx.iter() {
            queued.fetch_sub(1, Ordering::Relaxed);
            if stop.load(Ordering::Relaxed) {
                return Ok(finish(summary));
            }
            let m = match item {
                Ok(m) => m,
                Err(e) => {
                    summary.stopped = Some(e.to_string());
                    break;
                }
            };
            let offset_ns = (m.log_time_ns.saturating_sub(first_ns) as f64 / options.rate) as u64;
            let due = start + Duration::from_nanos(offset_ns);
            wait_until(due, options.spin_ns, stop);
            let Some(publisher) = publishers.get_mut(&m.channel.topic) else {
                continue;
            };
            let times = SampleTimes::device(m.publish_time_ns as i64)
                .with_log_time(m.log_time_ns as i64)
                .with_source_seq(m.sequence);
            let sent_at = Instant::now();
            publisher
                .publish_bytes(&m.data, times)
                .map_err(|source| ReplayError::Bus {
                    topic: m.channel.topic.clone(),
                    source,
                })?;
            let error_us = if sent_at >= due {
                (sent_at - due).as_secs_f64() * 1e6
            } else {
                -((due - sent_at).as_secs_f64() * 1e6)
            };
            summary.timing_error_us.push(error_us);
            summary.published += 1;
            if let Some(tap) = tap
                && let Some(i) = tap_index.get(m.channel.topic.as_str())
            {
                tap.offer(*i, m.sequence, m.log_time_ns, m.publish_time_ns, &m.data);
            }
            on_sample(&m.channel.topic, m.log_time_ns);
        }
        drop(rx);
        match reader_thread.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => summary.stopped = Some(e.to_string()),
            Err(_) => summary.stopped = Some("the reader thread panicked".into()),
        }
        if summary.stopped.is_some() {
            return Ok(finish(summary));
        }
        if !options.looped
            || stop.load(Ordering::Relaxed)
            || options.passes.is_some_and(|p| summary.passes >= p)
        {
            break;
        }
        // A recorder that started listening during the pass gets the announcement now.
        announcer.refresh().map_err(|source| ReplayError::Bus {
            topic: domain.to_string(),
            source,
        })?;
    }
    if options.hold && !stop.load(Ordering::Relaxed) {
        let latched: Vec<&str> = plan
            .topics
            .iter()
            .filter(|(_, p)| p.spec.history() > 0)
            .map(|(t, _)| t.as_str())
            .collect();
        tracing::info!(
            "played {} samples; holding the latched topics ({}) on bus domain {domain} for              receivers that start later, until stopped",
            summary.published,
            if latched.is_empty() {
                "none".to_string()
            } else {
                latched.join(", ")
            }
        );
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    Ok(finish(summary))
}

/// Waits until the receivers playback is for have subscribed and attached (see
/// [`PlayOptions::wait_for_subscribers`]), saying what it waits for every two seconds.
fn wait_for_receivers(
    publishers: &BTreeMap<String, IoxPublisher>,
    announcer: &flexrec_bus::IoxAnnouncer,
    options: &PlayOptions,
    stop: &AtomicBool,
    domain: &str,
) -> Result<()> {
    let bus_err = |source| ReplayError::Bus {
        topic: domain.to_string(),
        source,
    };
    let list: Vec<&IoxPublisher> = publishers.values().collect();
    announcer.refresh().map_err(bus_err)?;
    let wanted = match options.wait_for_subscribers {
        Some(n) => n,
        None => flexrec_bus::receiver_nodes(&list).max(announcer.listeners()),
    };
    if wanted == 0 || list.is_empty() {
        return Ok(());
    }
    let started = Instant::now();
    let mut said: Option<Instant> = None;
    let mut failed_rounds = 0;
    while !stop.load(Ordering::Relaxed) {
        announcer.refresh().map_err(bus_err)?;
        let connected = flexrec_bus::receiver_nodes(&list);
        if connected >= wanted {
            let acks = flexrec_bus::handshake(&list, connected, Duration::from_secs(1))
                .map_err(bus_err)?;
            if acks >= connected as u64 {
                tracing::info!(
                    "{connected} receiver(s) on bus domain {domain} attached after {:.1} s; playing",
                    started.elapsed().as_secs_f64()
                );
                return Ok(());
            }
            failed_rounds += 1;
            if failed_rounds >= 3 {
                tracing::warn!(
                    "{connected} receiver(s) on bus domain {domain} subscribed but only {acks}                      acknowledged the handshake (a receiver that is not a flexrec bus receiver?);                      playing anyway: the others may miss the first samples"
                );
                return Ok(());
            }
            continue;
        }
        if said.is_none_or(|t| t.elapsed() >= Duration::from_secs(2)) {
            said = Some(Instant::now());
            tracing::info!(
                "waiting for {wanted} subscriber(s) on bus domain {domain}: {connected} connected \
                 (e.g. `flexrec record --from-play --domain {domain} -o OUT.mcap`)"
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// Puts file-order messages into log-time order. Each topic is in log-time order by itself, but
/// topics interleave out of order in the file (unaligned Kinect clocks are seconds ahead), so the
/// earliest buffered message is released only once every topic with messages still to come has
/// been read past it.
struct LogTimeOrder {
    heap: std::collections::BinaryHeap<std::cmp::Reverse<(u64, u64)>>,
    buffered: std::collections::HashMap<u64, RawMessage>,
    remaining: BTreeMap<String, u64>,
    last_read_ns: BTreeMap<String, u64>,
    counter: u64,
    closed: bool,
}

impl LogTimeOrder {
    fn new(plan: &PlayPlan) -> Self {
        Self {
            heap: Default::default(),
            buffered: Default::default(),
            remaining: plan
                .topics
                .iter()
                .map(|(t, p)| (t.clone(), p.messages))
                .collect(),
            last_read_ns: BTreeMap::new(),
            counter: 0,
            closed: false,
        }
    }

    fn push(&mut self, m: RawMessage) {
        if let Some(n) = self.remaining.get_mut(&m.channel.topic) {
            *n = n.saturating_sub(1);
        }
        self.last_read_ns
            .insert(m.channel.topic.clone(), m.log_time_ns);
        self.heap
            .push(std::cmp::Reverse((m.log_time_ns, self.counter)));
        self.buffered.insert(self.counter, m);
        self.counter += 1;
    }

    fn close(&mut self) {
        self.closed = true;
    }

    fn ready(&self) -> bool {
        if self.closed {
            return true;
        }
        let Some(std::cmp::Reverse((t, _))) = self.heap.peek() else {
            return false;
        };
        self.remaining.iter().all(|(topic, left)| {
            *left == 0 || self.last_read_ns.get(topic).is_some_and(|last| last >= t)
        })
    }

    fn pop(&mut self) -> Option<RawMessage> {
        let std::cmp::Reverse((_, id)) = self.heap.pop()?;
        self.buffered.remove(&id)
    }
}

/// Messages the reader thread keeps ready, in log-time order, ahead of the sends.
const READ_AHEAD_MESSAGES: usize = 256;

/// Sets the flag when dropped (the reader thread ended, however it ended).
struct SetOnDrop(Arc<AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

fn finish(mut summary: PlaySummary) -> PlaySummary {
    summary.timing_error_us.sort_by(|a, b| a.total_cmp(b));
    summary
}

fn wait_until(due: Instant, spin_ns: u64, stop: &AtomicBool) {
    loop {
        let now = Instant::now();
        if now >= due || stop.load(Ordering::Relaxed) {
            return;
        }
        let left = due - now;
        if left.as_nanos() as u64 > spin_ns {
            std::thread::sleep(
                (left - Duration::from_nanos(spin_ns)).min(Duration::from_millis(50)),
            );
        } else {
            std::hint::spin_loop();
        }
    }
}
