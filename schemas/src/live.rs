//! The live tap: a copy of what a recorder (or player) has already taken in, for a viewer that
//! watches while it records.
//!
//! The recording side holds a [`LiveTap`] and offers it every sample after the sample is in its
//! chunk ([`LiveTap::offer`]); the viewer side holds the [`LiveFeed`] and receives what the tap
//! forwarded. The tap never blocks and never waits: a sample nobody watches is not copied, a
//! stream faster than its rate ([`TapRates`]) is decimated, and when the feed is behind (its
//! queue holds [`TapOptions::queue_samples`] samples or [`TapOptions::queue_bytes`] bytes) the
//! sample is skipped. Each of these is counted per topic ([`TapCounts`]), apart from the
//! recording's own drops: a skipped live sample is still in the file.
//!
//! ```
//! use flexrec_schemas::live::{TapOptions, TapTopic, live_tap};
//! use flexrec_schemas::topics::StreamClass;
//!
//! let topics = vec![TapTopic::new("/robot/wrench", "geometry_msgs/msg/WrenchStamped", StreamClass::Robot, false)];
//! let (mut tap, feed) = live_tap(topics, TapOptions::default());
//! tap.offer(0, 1, 10, 10, b"\x00\x01\x00\x00"); // nobody watches yet: not copied
//! feed.watch(0);
//! tap.offer(0, 2, 20, 20, b"\x00\x01\x00\x00");
//! let sample = feed.try_recv().expect("forwarded");
//! assert_eq!((sample.topic, sample.sequence), (0, 2));
//! assert_eq!(tap.report().topics[0].1.unwatched, 1);
//! ```

use crate::topics::StreamClass;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

/// The metadata record a recording made with a live tap carries: the tap's counters per topic
/// and what the viewer side says about itself (its address, its client bound).
pub const LIVE_METADATA: &str = "flexrec.live";

/// One topic the tap may forward.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TapTopic {
    /// ROS topic.
    pub topic: String,
    /// ROS 2 type, `pkg/msg/Type`.
    pub type_name: String,
    /// Its class (which decides its default rate).
    pub class: StreamClass,
    /// A latched topic (its newest message is the whole state, `/tf_static`): always forwarded,
    /// watched or not, so a viewer can hand it to a client that subscribes later.
    pub latched: bool,
}

impl TapTopic {
    /// A topic of type `type_name` and class `class`.
    pub fn new(topic: &str, type_name: &str, class: StreamClass, latched: bool) -> Self {
        Self {
            topic: topic.to_string(),
            type_name: type_name.to_string(),
            class,
            latched,
        }
    }
}

/// How often the tap forwards a topic's samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TapRate {
    /// Every sample.
    All,
    /// At most this many per second (wall clock): a sample is forwarded when at least
    /// `1 / hz` s have passed since the topic's last forwarded one.
    Hz(f64),
    /// None.
    Off,
}

impl TapRate {
    fn period(self) -> Option<Option<Duration>> {
        match self {
            TapRate::All => Some(None),
            TapRate::Hz(hz) => Some(Some(Duration::from_secs_f64(1.0 / hz))),
            TapRate::Off => None,
        }
    }
}

impl std::fmt::Display for TapRate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TapRate::All => write!(f, "all"),
            TapRate::Hz(hz) => write!(f, "{hz}"),
            TapRate::Off => write!(f, "0"),
        }
    }
}

/// The tap's rate per stream class, and per topic where one is given (a topic's own rate wins).
#[derive(Debug, Clone, PartialEq)]
pub struct TapRates {
    classes: BTreeMap<&'static str, TapRate>,
    topics: BTreeMap<String, TapRate>,
}

/// The name of a class in [`TapRates::set`] (the class's name in the configuration).
pub fn class_name(class: StreamClass) -> &'static str {
    match class {
        StreamClass::Robot => "robot",
        StreamClass::Timecode => "timecode",
        StreamClass::CameraInfo => "camera_info",
        StreamClass::Mesh => "mesh",
        StreamClass::RawImage => "raw_image",
        StreamClass::Depth => "depth",
        StreamClass::Jpeg => "jpeg",
        StreamClass::Meta => "meta",
    }
}

const CLASSES: [StreamClass; 8] = [
    StreamClass::Robot,
    StreamClass::Timecode,
    StreamClass::CameraInfo,
    StreamClass::Mesh,
    StreamClass::RawImage,
    StreamClass::Depth,
    StreamClass::Jpeg,
    StreamClass::Meta,
];

impl Default for TapRates {
    /// What a viewer takes over a local connection without falling behind: images at a few Hz
    /// (raw colour 2, depth 2, JPEG 5; a raw D405 frame is 1.2 MB), their camera info with them,
    /// robot plots at 60 Hz (the robot publishes at 120), meshes at 10 Hz, everything else whole.
    fn default() -> Self {
        let mut classes = BTreeMap::new();
        for class in CLASSES {
            let rate = match class {
                StreamClass::RawImage | StreamClass::Depth | StreamClass::CameraInfo => {
                    TapRate::Hz(2.0)
                }
                StreamClass::Jpeg => TapRate::Hz(5.0),
                StreamClass::Robot => TapRate::Hz(60.0),
                StreamClass::Mesh => TapRate::Hz(10.0),
                StreamClass::Timecode | StreamClass::Meta => TapRate::All,
            };
            classes.insert(class_name(class), rate);
        }
        Self {
            classes,
            topics: BTreeMap::new(),
        }
    }
}

impl TapRates {
    /// The rate of `topic` of class `class`.
    pub fn rate(&self, topic: &str, class: StreamClass) -> TapRate {
        self.topics
            .get(topic)
            .or_else(|| self.classes.get(class_name(class)))
            .copied()
            .unwrap_or(TapRate::All)
    }

    /// Sets one rate from `KEY=RATE`: KEY a class name (`raw_image`, `depth`, `jpeg`,
    /// `camera_info`, `robot`, `mesh`, `timecode`, `meta`) or a topic (starting with `/`); RATE
    /// samples per second, `all` or `0` (none).
    pub fn set(&mut self, spec: &str) -> crate::Result<()> {
        let bad = |reason: String| crate::Error::OptionValue {
            option: "--live-rate",
            value: spec.to_string(),
            reason,
        };
        let (key, value) = spec
            .split_once('=')
            .ok_or_else(|| bad("expected KEY=RATE (e.g. depth=5 or /robot/wrench=all)".into()))?;
        let (key, value) = (key.trim(), value.trim());
        let rate = match value {
            "all" => TapRate::All,
            v => match v.parse::<f64>() {
                Ok(0.0) => TapRate::Off,
                Ok(hz) if hz.is_finite() && hz > 0.0 => TapRate::Hz(hz),
                _ => {
                    return Err(bad(format!(
                        "rate {v:?} is not a positive number of samples per second, `all` or 0"
                    )));
                }
            },
        };
        if key.starts_with('/') {
            self.topics.insert(key.to_string(), rate);
        } else if let Some(class) = CLASSES.iter().find(|c| class_name(**c) == key) {
            self.classes.insert(class_name(*class), rate);
        } else {
            let names: Vec<&str> = CLASSES.iter().map(|c| class_name(*c)).collect();
            return Err(bad(format!(
                "{key:?} is neither a topic (starting with /) nor a class ({})",
                names.join(", ")
            )));
        }
        Ok(())
    }

    /// The rates as `class=RATE` and `/topic=RATE`, comma-separated.
    pub fn describe(&self) -> String {
        self.classes
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .chain(self.topics.iter().map(|(k, v)| format!("{k}={v}")))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Options of [`live_tap`].
#[derive(Debug, Clone, PartialEq)]
pub struct TapOptions {
    /// Rates per class and topic. Default: [`TapRates::default`].
    pub rates: TapRates,
    /// Samples the queue to the feed holds at most. Default: 64.
    pub queue_samples: usize,
    /// Payload bytes the queue to the feed holds at most. Default: 64 MiB.
    pub queue_bytes: usize,
}

impl Default for TapOptions {
    fn default() -> Self {
        Self {
            rates: TapRates::default(),
            queue_samples: 64,
            queue_bytes: 64 << 20,
        }
    }
}

/// A sample the tap forwarded.
#[derive(Debug)]
pub struct LiveSample {
    /// Index of its topic in the tap's topics ([`LiveFeed::topics`]).
    pub topic: usize,
    /// The message sequence, as written into the file.
    pub sequence: u32,
    /// `log_time`, ns (the session timebase).
    pub log_time_ns: u64,
    /// `publish_time`, ns (the device clock).
    pub publish_time_ns: u64,
    /// The CDR payload, as written into the file.
    pub payload: Vec<u8>,
}

/// What the tap did with one topic's samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TapCounts {
    /// Samples offered (every sample the recorder took in).
    pub offered: u64,
    /// Samples handed to the feed.
    pub forwarded: u64,
    /// Skipped: no client watched the topic.
    pub unwatched: u64,
    /// Skipped: within the topic's rate ([`TapRates`]).
    pub decimated: u64,
    /// Skipped: the feed's queue was full (the viewer side was behind), or the feed had ended.
    pub viewer_behind: u64,
}

impl TapCounts {
    /// Samples not forwarded, for whatever reason.
    pub fn skipped(&self) -> u64 {
        self.unwatched + self.decimated + self.viewer_behind
    }
}

/// The tap's counters: per topic, and what the viewer side noted ([`LiveTap::note`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TapReport {
    /// Per topic, in the tap's order.
    pub topics: Vec<(String, TapCounts)>,
    /// Entries the viewer side set (address, client bound, clients served).
    pub notes: BTreeMap<String, String>,
}

impl TapReport {
    /// The sum over every topic.
    pub fn total(&self) -> TapCounts {
        self.topics
            .iter()
            .fold(TapCounts::default(), |mut sum, (_, c)| {
                sum.offered += c.offered;
                sum.forwarded += c.forwarded;
                sum.unwatched += c.unwatched;
                sum.decimated += c.decimated;
                sum.viewer_behind += c.viewer_behind;
                sum
            })
    }

    /// The [`LIVE_METADATA`] record: the notes, then per topic `offered=.. forwarded=..
    /// unwatched=.. decimated=.. viewer_behind=..`.
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let mut record = self.notes.clone();
        for (topic, c) in &self.topics {
            record.insert(
                topic.clone(),
                format!(
                    "offered={} forwarded={} unwatched={} decimated={} viewer_behind={}",
                    c.offered, c.forwarded, c.unwatched, c.decimated, c.viewer_behind
                ),
            );
        }
        record
    }
}

#[derive(Debug)]
struct Shared {
    topics: Vec<TapTopic>,
    watchers: Vec<AtomicU32>,
    queued_bytes: AtomicUsize,
    notes: std::sync::Mutex<BTreeMap<String, String>>,
    feed_gone: AtomicBool,
}

/// The recording side of the tap (see the [module](self)).
#[derive(Debug)]
pub struct LiveTap {
    shared: Arc<Shared>,
    tx: SyncSender<LiveSample>,
    recycled: Receiver<Vec<u8>>,
    period: Vec<Option<Option<Duration>>>,
    next_due: Vec<Option<Instant>>,
    counts: Vec<TapCounts>,
    queue_bytes: usize,
}

/// The viewer side of the tap.
#[derive(Debug)]
pub struct LiveFeed {
    shared: Arc<Shared>,
    rx: Receiver<LiveSample>,
    recycle: SyncSender<Vec<u8>>,
}

/// Payload buffers the feed hands back for the tap to fill again (the largest samples are
/// megabytes; a few buffers in circulation spare the recorder an allocation per image).
const RECYCLED_BUFFERS: usize = 8;

/// A tap over `topics` and the feed it forwards to.
pub fn live_tap(topics: Vec<TapTopic>, options: TapOptions) -> (LiveTap, LiveFeed) {
    let (tx, rx) = mpsc::sync_channel(options.queue_samples.max(1));
    let (recycle, recycled) = mpsc::sync_channel(RECYCLED_BUFFERS);
    let period = topics
        .iter()
        .map(|t| {
            if t.latched {
                Some(None)
            } else {
                options.rates.rate(&t.topic, t.class).period()
            }
        })
        .collect();
    let n = topics.len();
    let shared = Arc::new(Shared {
        watchers: (0..n).map(|_| AtomicU32::new(0)).collect(),
        topics,
        queued_bytes: AtomicUsize::new(0),
        notes: std::sync::Mutex::new(BTreeMap::new()),
        feed_gone: AtomicBool::new(false),
    });
    shared
        .notes
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert("rates".into(), options.rates.describe());
    (
        LiveTap {
            shared: shared.clone(),
            tx,
            recycled,
            period,
            next_due: vec![None; n],
            counts: vec![TapCounts::default(); n],
            queue_bytes: options.queue_bytes,
        },
        LiveFeed {
            shared,
            rx,
            recycle,
        },
    )
}

impl LiveTap {
    /// Offers the sample of topic `topic` (its index in the tap's topics): forwarded when it is
    /// watched, due by its rate and the feed has room; else counted as skipped. Never blocks.
    /// An index out of range is ignored.
    pub fn offer(
        &mut self,
        topic: usize,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        payload: &[u8],
    ) {
        let Some(counts) = self.counts.get_mut(topic) else {
            return;
        };
        counts.offered += 1;
        let latched = self.shared.topics[topic].latched;
        if !latched && self.shared.watchers[topic].load(Ordering::Relaxed) == 0 {
            counts.unwatched += 1;
            return;
        }
        let Some(period) = self.period[topic] else {
            counts.decimated += 1;
            return;
        };
        let now = period.map(|_| Instant::now());
        if let (Some(now), Some(due)) = (now, self.next_due[topic])
            && now < due
        {
            counts.decimated += 1;
            return;
        }
        let queued = self.shared.queued_bytes.load(Ordering::Relaxed);
        if self.shared.feed_gone.load(Ordering::Relaxed)
            || queued.saturating_add(payload.len()) > self.queue_bytes
        {
            counts.viewer_behind += 1;
            return;
        }
        let mut buffer = self.recycled.try_recv().unwrap_or_default();
        buffer.clear();
        buffer.extend_from_slice(payload);
        self.shared
            .queued_bytes
            .fetch_add(payload.len(), Ordering::Relaxed);
        let sample = LiveSample {
            topic,
            sequence,
            log_time_ns,
            publish_time_ns,
            payload: buffer,
        };
        match self.tx.try_send(sample) {
            Ok(()) => {
                counts.forwarded += 1;
                if let (Some(now), Some(period)) = (now, period) {
                    self.next_due[topic] = Some(now + period);
                }
            }
            Err(TrySendError::Full(s) | TrySendError::Disconnected(s)) => {
                self.shared
                    .queued_bytes
                    .fetch_sub(s.payload.len(), Ordering::Relaxed);
                counts.viewer_behind += 1;
            }
        }
    }

    /// The counters so far, with the feed's notes.
    pub fn report(&self) -> TapReport {
        TapReport {
            topics: self
                .shared
                .topics
                .iter()
                .zip(&self.counts)
                .map(|(t, c)| (t.topic.clone(), *c))
                .collect(),
            notes: self
                .shared
                .notes
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone(),
        }
    }

    /// The tap's topics.
    pub fn topics(&self) -> &[TapTopic] {
        &self.shared.topics
    }
}

impl LiveFeed {
    /// The tap's topics, in its order ([`LiveSample::topic`] indexes them).
    pub fn topics(&self) -> &[TapTopic] {
        &self.shared.topics
    }

    /// The next forwarded sample, waiting at most `timeout`; `None` on a timeout. Err when the
    /// tap is gone (the recording ended) and every sample was received.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<LiveSample>, TapClosed> {
        match self.rx.recv_timeout(timeout) {
            Ok(s) => Ok(Some(self.taken(s))),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(TapClosed),
        }
    }

    /// The next forwarded sample if one is queued.
    pub fn try_recv(&self) -> Option<LiveSample> {
        match self.rx.try_recv() {
            Ok(s) => Some(self.taken(s)),
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => None,
        }
    }

    fn taken(&self, s: LiveSample) -> LiveSample {
        self.shared
            .queued_bytes
            .fetch_sub(s.payload.len(), Ordering::Relaxed);
        s
    }

    /// Hands a sample's payload buffer back to the tap, to be filled again (dropped when the
    /// tap holds enough).
    pub fn recycle(&self, payload: Vec<u8>) {
        let _ = self.recycle.try_send(payload);
    }

    /// One more client watches topic `topic` (ignored out of range).
    pub fn watch(&self, topic: usize) {
        self.control().watch(topic);
    }

    /// One client fewer watches topic `topic`.
    pub fn unwatch(&self, topic: usize) {
        self.control().unwatch(topic);
    }

    /// Sets an entry of the tap's report (and so of the recording's [`LIVE_METADATA`] record).
    pub fn note(&self, key: &str, value: impl Into<String>) {
        self.control().note(key, value);
    }

    /// A handle that can watch, unwatch and note from another thread than the one receiving.
    pub fn control(&self) -> FeedControl {
        FeedControl {
            shared: self.shared.clone(),
        }
    }
}

impl Drop for LiveFeed {
    fn drop(&mut self) {
        self.shared.feed_gone.store(true, Ordering::Relaxed);
    }
}

/// [`LiveFeed::watch`], [`LiveFeed::unwatch`] and [`LiveFeed::note`] from any thread.
#[derive(Debug, Clone)]
pub struct FeedControl {
    shared: Arc<Shared>,
}

impl FeedControl {
    /// See [`LiveFeed::watch`].
    pub fn watch(&self, topic: usize) {
        if let Some(w) = self.shared.watchers.get(topic) {
            w.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// See [`LiveFeed::unwatch`].
    pub fn unwatch(&self, topic: usize) {
        if let Some(w) = self.shared.watchers.get(topic) {
            let _ = w.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| n.checked_sub(1));
        }
    }

    /// See [`LiveFeed::note`].
    pub fn note(&self, key: &str, value: impl Into<String>) {
        self.shared
            .notes
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(key.to_string(), value.into());
    }
}

/// The tap has ended and every sample it forwarded was received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TapClosed;

#[cfg(test)]
mod tests {
    use super::*;

    fn topics() -> Vec<TapTopic> {
        vec![
            TapTopic::new(
                "/cam/depth",
                "sensor_msgs/msg/Image",
                StreamClass::Depth,
                false,
            ),
            TapTopic::new(
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                StreamClass::Meta,
                true,
            ),
            TapTopic::new(
                "/ltc/timecode",
                "flexrec_msgs/msg/Timecode",
                StreamClass::Timecode,
                false,
            ),
        ]
    }

    #[test]
    fn unwatched_topics_are_not_copied_and_latched_ones_always_are() {
        let (mut tap, feed) = live_tap(topics(), TapOptions::default());
        tap.offer(0, 1, 1, 1, &[0; 16]);
        tap.offer(1, 1, 1, 1, &[1; 16]);
        tap.offer(2, 1, 1, 1, &[2; 16]);
        let s = feed.try_recv().expect("the latched topic is forwarded");
        assert_eq!(s.topic, 1);
        assert!(feed.try_recv().is_none());
        let r = tap.report();
        assert_eq!(r.topics[0].1.unwatched, 1);
        assert_eq!(r.topics[2].1.unwatched, 1);
        assert_eq!(r.topics[1].1.forwarded, 1);
    }

    #[test]
    fn a_rate_decimates_on_the_wall_clock() {
        let mut options = TapOptions::default();
        options.rates.set("depth=1").expect("valid");
        let (mut tap, feed) = live_tap(topics(), options);
        feed.watch(0);
        for i in 0..100 {
            tap.offer(0, i, i as u64, i as u64, &[0; 8]);
        }
        // 100 offers within far less than a second: the first goes, the rest wait.
        let c = tap.report().topics[0].1;
        assert_eq!((c.offered, c.forwarded, c.decimated), (100, 1, 99));
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut i = 100;
        while tap.report().topics[0].1.forwarded < 2 {
            assert!(
                Instant::now() < deadline,
                "no second sample forwarded within 5 s"
            );
            tap.offer(0, i, 0, 0, &[0; 8]);
            i += 1;
            std::thread::yield_now();
        }
        drop(feed);
    }

    #[test]
    fn a_full_feed_skips_instead_of_blocking_and_frees_its_bytes() {
        let options = TapOptions {
            queue_samples: 4,
            queue_bytes: 1000,
            ..TapOptions::default()
        };
        let (mut tap, feed) = live_tap(topics(), options);
        feed.watch(2);
        for i in 0..10 {
            tap.offer(2, i, 0, 0, &[0; 100]);
        }
        let c = tap.report().topics[2].1;
        assert_eq!((c.forwarded, c.viewer_behind), (4, 6));
        // The byte bound: 10 queued of 300 bytes would exceed 1000.
        while let Some(s) = feed.try_recv() {
            feed.recycle(s.payload);
        }
        for i in 0..5 {
            tap.offer(2, i, 0, 0, &[0; 300]);
        }
        let c = tap.report().topics[2].1;
        assert_eq!((c.forwarded, c.viewer_behind), (7, 8));
        drop(feed);
        tap.offer(2, 99, 0, 0, &[0; 1]);
        assert_eq!(tap.report().topics[2].1.viewer_behind, 9);
    }

    #[test]
    fn rates_parse_and_refuse_clearly() {
        let mut r = TapRates::default();
        r.set("/robot/wrench=all").expect("topic");
        r.set("jpeg=0").expect("off");
        assert_eq!(r.rate("/robot/wrench", StreamClass::Robot), TapRate::All);
        assert_eq!(
            r.rate("/robot/ee_pose", StreamClass::Robot),
            TapRate::Hz(60.0)
        );
        assert_eq!(r.rate("/k/rgb", StreamClass::Jpeg), TapRate::Off);
        let e = r.set("images=5").expect_err("no such class").to_string();
        assert!(e.contains("images") && e.contains("raw_image"), "{e}");
        let e = r.set("depth=-1").expect_err("negative").to_string();
        assert!(e.contains("-1"), "{e}");
        assert!(r.set("depth").is_err());
    }
}
