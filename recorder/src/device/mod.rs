//! The device stand-ins: one [`Device`] per lab machine (each owns its schedule and what it
//! publishes), run by one generic loop ([`run_device`]) that creates the publishers, waits for
//! the writer, paces the events to wall-clock time, handles a stop, and decodes the sync box's
//! LTC for the machines that read it.

mod camera;
mod machines;

pub use machines::{KinectPc, LtcReader, Mvs, RobotPc};

use crate::document::SessionDocument;
use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use flexrec_base::LinearClock;
use flexrec_bus::{BusDomain, IoxPublisher, IoxTransport, Publisher, SampleTimes, Transport};
use flexrec_schemas::topics::TopicDef;
use flexrec_schemas::{RosMessage, cdr};
use flexrec_sync::ClockMapping;
use flexrec_sync::ltc::TimecodeSample;
use flexrec_sync::sim::LtcSource;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Pause after the writer subscribed and before exiting, so no sample is sent before the writer
/// attached or dropped before it drained.
const LINGER: Duration = Duration::from_millis(250);
/// LTC audio decoded before the session starts, so the clock mapping holds from the first sample.
const LTC_PREROLL_NS: i64 = 2_000_000_000;

/// One lab machine: what it publishes, and when.
pub trait Device {
    /// What happens on the machine at one instant (ordered, so simultaneous events keep a fixed
    /// order).
    type Event: Copy + Ord;

    /// Which machine this is.
    fn kind(&self) -> DeviceKind;

    /// Every event of the session on this machine with its LTC instant, ns (any order).
    fn schedule(&self) -> Result<Vec<(i64, Self::Event)>>;

    /// The host clock of a machine that decodes the sync box's LTC (against LTC), or `None`.
    fn ltc_host_clock(&self) -> Option<LinearClock> {
        None
    }

    /// Publishes what happens at `event`.
    fn handle(&mut self, event: Self::Event, ctx: &mut DeviceContext<'_>) -> Result<()>;

    /// Numbers what `event` would publish without sending it: a device that joins a running
    /// session passes so over the events it missed, and its sequence numbers go on as if it had
    /// run all along. The default runs [`Device::handle`], whose publishing only numbers while
    /// the context skips; devices with costly events (rendering) number their topics directly.
    fn skip(&mut self, event: Self::Event, ctx: &mut DeviceContext<'_>) -> Result<()> {
        self.handle(event, ctx)
    }
}

/// What a device sees while it handles an event: its publishers and the LTC mapping.
#[derive(Debug)]
pub struct DeviceContext<'a> {
    publishers: &'a mut Publishers,
    ltc: Option<&'a LtcSource>,
    decoded: Vec<TimecodeSample>,
    skipping: bool,
}

impl DeviceContext<'_> {
    /// Publishes `msg` on `topic` (one of the device's streams), serialised straight into a
    /// loaned shared-memory sample.
    pub fn publish<M: RosMessage>(
        &mut self,
        topic: &TopicDef<M>,
        times: SampleTimes,
        msg: &M,
    ) -> Result<()> {
        if self.skipping {
            return self.publishers.skip(topic.name());
        }
        self.publishers.publish(topic.name(), times, msg)
    }

    /// Numbers one sample of `topic` without sending it (see [`Device::skip`]).
    pub fn skip<M: RosMessage>(&mut self, topic: &TopicDef<M>) -> Result<()> {
        self.publishers.skip(topic.name())
    }

    /// Whether this event is passed over (the device joined after it was due).
    pub fn is_skipping(&self) -> bool {
        self.skipping
    }

    /// The LTC time of a host clock reading from the online mapping, where the machine reads
    /// LTC and the mapping holds; `host_ns` otherwise.
    pub fn to_ltc_ns(&self, host_ns: i64) -> i64 {
        self.ltc
            .and_then(|s| s.mapping().to_ltc_ns(host_ns))
            .unwrap_or(host_ns)
    }

    /// The timecode frames decoded since the previous event.
    pub fn take_decoded(&mut self) -> Vec<TimecodeSample> {
        std::mem::take(&mut self.decoded)
    }
}

/// Options of one device process.
#[derive(Debug, Clone)]
pub struct DeviceOptions {
    kind: DeviceKind,
    document: SessionDocument,
    domain: String,
    wall_start_unix_ns: Option<i64>,
    realtime: bool,
    connect_timeout: Duration,
    published_log: Option<std::path::PathBuf>,
    parent: Option<u32>,
    join: bool,
    resume_after: std::collections::BTreeMap<String, crate::launcher::ResumeAfter>,
}

impl DeviceOptions {
    /// Device `kind` of the session `document`, on bus domain `domain`.
    pub fn new(kind: DeviceKind, document: SessionDocument, domain: impl Into<String>) -> Self {
        Self {
            kind,
            document,
            domain: domain.into(),
            wall_start_unix_ns: None,
            realtime: true,
            connect_timeout: Duration::from_secs(60),
            published_log: None,
            parent: None,
            join: false,
            resume_after: Default::default(),
        }
    }
    /// Also write every published sample to this file, one line each (`topic`, sequence,
    /// publish wall time ns, log time ns; tab-separated, flushed every 100 ms): a record of what
    /// was sent kept apart from the bus and the writer, to check a recording against; a joining
    /// device appends to it. Default: none.
    pub fn published_log(mut self, path: Option<std::path::PathBuf>) -> Self {
        self.published_log = path;
        self
    }
    /// Stop (as on a stop request) once process `pid`, the one that started this device, has
    /// gone: an orphaned device of a killed session ends by itself within 100 ms of its next
    /// event. Default: none (the device runs to the end of its schedule).
    pub fn exit_with_parent(mut self, pid: Option<u32>) -> Self {
        self.parent = pid;
        self
    }
    /// Wall-clock instant (ns since the Unix epoch) that corresponds to the plan's LTC start, so
    /// all devices run in step. Default: when the device starts streaming.
    pub fn wall_start_unix_ns(mut self, ns: i64) -> Self {
        self.wall_start_unix_ns = Some(ns);
        self
    }
    /// Whether to pace the streams to wall-clock time (false: as fast as possible). Default: true.
    pub fn realtime(mut self, realtime: bool) -> Self {
        self.realtime = realtime;
        self
    }
    /// Join a session that is already running (a device restarted after it died): events due
    /// before the device is ready are passed over, numbered but not sent, so its streams resume
    /// with their sequence numbers continuing and the outage is the recorded gap. Only with
    /// wall-clock pacing: [`run_device`] refuses to join as fast as possible. Default: false.
    pub fn join(mut self, join: bool) -> Self {
        self.join = join;
        self
    }
    /// With [`DeviceOptions::join`]: the newest sample of each topic the recording already
    /// holds from this device's predecessor (the session's join record keeps them). The device
    /// numbers on after them and, from the predecessor's lag behind its schedule when it sent
    /// them, resumes where the session is rather than where the wall clock is (on a machine
    /// that runs the session slower than real time the two differ by seconds). Default: none
    /// (resume at the wall clock's now).
    pub fn resume_after(
        mut self,
        resume: std::collections::BTreeMap<String, crate::launcher::ResumeAfter>,
    ) -> Self {
        self.resume_after = resume;
        self
    }
    /// How long to wait for the writer to subscribe before streaming. Default: 60 s.
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }
}

/// What a device did.
#[derive(Debug, Clone, Default)]
pub struct DeviceReport {
    /// Samples published per topic.
    pub published: HashMap<String, u64>,
    /// Largest lag behind wall-clock pacing, seconds.
    pub max_lag_s: f64,
    /// Whether the run was stopped early.
    pub interrupted: bool,
    /// Samples passed over because the device joined after they were due
    /// ([`DeviceOptions::join`]).
    pub skipped: u64,
}

/// The bus publishers of one device, by topic.
#[derive(Debug)]
pub struct Publishers {
    by_topic: HashMap<String, IoxPublisher>,
    published: HashMap<String, u64>,
    skipped: u64,
    log: Option<PublishedLog>,
}

/// The out-of-band record of [`DeviceOptions::published_log`].
#[derive(Debug)]
struct PublishedLog {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    flushed: Instant,
}

impl PublishedLog {
    fn write(&mut self, topic: &str, seq: u64, times: &SampleTimes) -> Result<()> {
        use std::io::Write;
        let io = |source| RecorderError::Io {
            path: self.path.clone(),
            source,
        };
        writeln!(
            self.out,
            "{topic}\t{seq}\t{}\t{}",
            unix_now_ns(),
            times.log_time_ns.unwrap_or(times.device_time_ns)
        )
        .map_err(io)?;
        if self.flushed.elapsed() >= Duration::from_millis(100) {
            self.out.flush().map_err(io)?;
            self.flushed = Instant::now();
        }
        Ok(())
    }
}

impl Publishers {
    fn publisher(&mut self, topic: &str) -> Result<&mut IoxPublisher> {
        self.by_topic
            .get_mut(topic)
            .ok_or_else(|| RecorderError::Device {
                device: "bus".into(),
                reason: format!("no publisher for {topic}: it is not one of this device's streams"),
            })
    }

    fn skip(&mut self, topic: &str) -> Result<()> {
        self.publisher(topic)?.skip_sequence();
        self.skipped += 1;
        Ok(())
    }

    fn publish<M: RosMessage>(&mut self, topic: &str, times: SampleTimes, msg: &M) -> Result<()> {
        let publisher = self.publisher(topic)?;
        let len = cdr::encoded_len(msg)?;
        let seq = publisher.publish_with(len, times, |buf| {
            let mut cursor = std::io::Cursor::new(buf);
            // The length was measured just above, so the encoding fits.
            let _ = cdr::encode_into(msg, &mut cursor);
        })?;
        *self.published.entry(topic.to_string()).or_default() += 1;
        if let Some(log) = self.log.as_mut() {
            log.write(topic, seq, &times)?;
        }
        Ok(())
    }
}

fn unix_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Runs device `opts.kind` of the session until its streams end or `stop` is set.
pub fn run_device(opts: &DeviceOptions, stop: &AtomicBool) -> Result<DeviceReport> {
    let doc = &opts.document;
    if !doc.devices.contains(&opts.kind) {
        return Err(RecorderError::Device {
            device: opts.kind.to_string(),
            reason: format!(
                "not part of this {} session (its devices: {})",
                doc.plan.protocol().as_str(),
                doc.devices
                    .iter()
                    .map(|d| d.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    if opts.join && !opts.realtime {
        return Err(RecorderError::Device {
            device: opts.kind.to_string(),
            reason: "cannot join a session run as fast as possible (--fast): it has no wall-clock \
                     schedule to join at, and the device would send its streams again from the start"
                .into(),
        });
    }
    // A device whose session process is gone stops, wherever it is: building its world,
    // waiting for the writer, or held in a lossless send that the dead writer will never take
    // (each of its topics would otherwise wait out its block timeout).
    let watching = AtomicBool::new(true);
    std::thread::scope(|s| {
        if let Some(parent) = opts.parent {
            let watching = &watching;
            std::thread::Builder::new()
                .name("device-parent-watch".into())
                .spawn_scoped(s, move || {
                    while watching.load(Ordering::Relaxed) {
                        if std::os::unix::process::parent_id() != parent {
                            tracing::warn!(
                                "device {}: the session process that started it is gone; stopping",
                                opts.kind
                            );
                            stop.store(true, Ordering::Relaxed);
                            flexrec_bus::abandon_blocked_sends();
                            return;
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                })
                .map_err(|e| RecorderError::Device {
                    device: opts.kind.to_string(),
                    reason: format!("cannot start the parent watch: {e}"),
                })?;
        }
        let run = || -> Result<DeviceReport> {
            let worlds = doc.worlds()?;
            match opts.kind {
                DeviceKind::RobotPc => run_loop(RobotPc::new(doc, worlds)?, opts, stop),
                DeviceKind::KinectPc => run_loop(KinectPc::new(doc, worlds)?, opts, stop),
                DeviceKind::LtcReader => run_loop(LtcReader::new(doc, &worlds), opts, stop),
                DeviceKind::Mvs => run_loop(Mvs::new(doc, worlds)?, opts, stop),
            }
        };
        let report = run();
        watching.store(false, Ordering::Relaxed);
        report
    })
}

/// The generic device loop: publishers, the writer handshake, pacing, stop handling and LTC.
fn run_loop<D: Device>(
    mut device: D,
    opts: &DeviceOptions,
    stop: &AtomicBool,
) -> Result<DeviceReport> {
    let doc = &opts.document;
    let kind = device.kind();
    let domain = BusDomain::new(&opts.domain)?;
    let transport = IoxTransport::new(&domain, kind.as_str())?;
    let log = match &opts.published_log {
        Some(path) => Some(PublishedLog {
            // A joining device (restarted) adds to what its predecessor logged.
            out: std::io::BufWriter::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .write(true)
                    .append(opts.join)
                    .truncate(!opts.join)
                    .open(path)
                    .map_err(|source| RecorderError::Io {
                        path: path.clone(),
                        source,
                    })?,
            ),
            path: path.clone(),
            flushed: Instant::now(),
        }),
        None => None,
    };
    let mut publishers = Publishers {
        by_topic: HashMap::new(),
        published: HashMap::new(),
        skipped: 0,
        log,
    };
    let orphaned = || {
        opts.parent
            .is_some_and(|p| std::os::unix::process::parent_id() != p)
    };
    for s in doc.streams_of(kind) {
        publishers
            .by_topic
            .insert(s.topic.clone(), transport.publisher(&s.bus_topic()?)?);
    }
    // Wait for the writer before streaming, so nothing is sent into the void.
    let deadline = Instant::now() + opts.connect_timeout;
    while publishers.by_topic.values().any(|p| p.receivers() == 0) {
        if stop.load(Ordering::Relaxed) || orphaned() {
            return Ok(DeviceReport {
                interrupted: true,
                ..Default::default()
            });
        }
        if Instant::now() > deadline {
            return Err(RecorderError::Device {
                device: kind.to_string(),
                reason: format!("no writer subscribed within {:?}", opts.connect_timeout),
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // The writer attaches to a new publisher on its next drain: give it that moment.
    std::thread::sleep(LINGER);

    let session_start = doc.plan.ltc_start_ns();
    let mut events = device.schedule()?;
    events.retain(|(t, _)| *t < doc.end_ltc_ns);
    events.sort();

    let mut ltc = match device.ltc_host_clock() {
        Some(host_clock) => {
            let mut source = LtcSource::new(
                session_start - LTC_PREROLL_NS,
                host_clock,
                &doc.plan.ltc_source_options(),
            )?;
            source.advance_to(session_start);
            Some(source)
        }
        None => None,
    };

    let wall_start = opts.wall_start_unix_ns.unwrap_or_else(unix_now_ns);
    // A joining device starts with the first event due from now on: first past what the file
    // holds of its predecessor, then at the session's now (the wall clock's, less the lag the
    // predecessor had).
    let join_wall_ns = opts.join.then(unix_now_ns);
    let mut resume_pending: Vec<(String, crate::launcher::ResumeAfter)> = if opts.join {
        opts.resume_after
            .iter()
            .filter(|(topic, _)| publishers.by_topic.contains_key(topic.as_str()))
            .map(|(t, r)| (t.clone(), *r))
            .collect()
    } else {
        Vec::new()
    };
    let mut session_lag_ns = 0i64;
    if let Some(now) = join_wall_ns {
        tracing::info!(
            "device {kind}: joining the running session {:.2} s after its start; events due before now are numbered, not sent{}",
            (now - wall_start) as f64 * 1e-9,
            if resume_pending.is_empty() {
                String::new()
            } else {
                format!(
                    " (resuming after the recording's newest sample on {} topics)",
                    resume_pending.len()
                )
            }
        );
    }
    let mut report = DeviceReport::default();
    let mut parent_checked = Instant::now();
    for (t, event) in events {
        if stop.load(Ordering::Relaxed) {
            report.interrupted = true;
            break;
        }
        if parent_checked.elapsed() >= Duration::from_millis(100) {
            parent_checked = Instant::now();
            if orphaned() {
                tracing::warn!(
                    "device {kind}: the session process that started it is gone; stopping"
                );
                report.interrupted = true;
                break;
            }
        }
        let due = wall_start + (t - session_start);
        let skipping = !resume_pending.is_empty()
            || join_wall_ns.is_some_and(|now| due + session_lag_ns < now);
        if opts.realtime && !skipping {
            let now = unix_now_ns();
            if due > now {
                std::thread::sleep(Duration::from_nanos((due - now) as u64));
            } else {
                report.max_lag_s = report.max_lag_s.max((now - due) as f64 * 1e-9);
            }
        }
        let decoded = match ltc.as_mut() {
            Some(source) => source.advance_to(t),
            None => Vec::new(),
        };
        let mut ctx = DeviceContext {
            publishers: &mut publishers,
            ltc: ltc.as_ref(),
            decoded,
            skipping,
        };
        if skipping {
            device.skip(event, &mut ctx)?;
        } else {
            device.handle(event, &mut ctx)?;
        }
        if !resume_pending.is_empty() {
            // Past a topic's newest recorded sample: its predecessor sent that one this late
            // against its schedule.
            resume_pending.retain(|(topic, r)| {
                let next = publishers
                    .by_topic
                    .get(topic.as_str())
                    .map_or(u64::MAX, |p| p.next_sequence());
                if next > r.seq {
                    session_lag_ns = session_lag_ns.max(r.publish_wall_ns - due);
                    false
                } else {
                    true
                }
            });
            if resume_pending.is_empty() && session_lag_ns > 0 {
                tracing::info!(
                    "device {kind}: the session runs {:.2} s behind the wall clock; resuming there",
                    session_lag_ns as f64 * 1e-9
                );
            }
        }
    }
    // Samples live in this process's shared memory until the writer has taken them: stay until
    // it has drained (it wakes on every sample and drains at least every 50 ms).
    if !report.interrupted || !orphaned() {
        std::thread::sleep(LINGER * 4);
    }
    if let Some(log) = publishers.log.as_mut() {
        use std::io::Write;
        log.out.flush().map_err(|source| RecorderError::Io {
            path: log.path.clone(),
            source,
        })?;
    }
    report.published = publishers.published;
    report.skipped = publishers.skipped;
    Ok(report)
}
