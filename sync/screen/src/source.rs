//! Time sources of the screen: each turns LTC into `(host_time_ns, ltc_time_ns)` observations
//! for the online clock mapping ([`flexrec_sync::OnlineClockMapper`]), and the screen reads the
//! LTC time of any host instant from the mapping's latest fit.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flexrec_sync::clock::{ClockMapping, LinearClockMapping, LtcTimebase, MapperOptions};
use flexrec_sync::ltc::{AudioBuffer, LtcReader, ReaderOptions, TimecodeSample};
use flexrec_sync::{FrameRate, LtcClock, OnlineClockMapper, Timecode};

use crate::{Result, ScreenError, host_now_ns};

/// Where the screen takes its LTC from.
#[derive(Debug, Clone, PartialEq)]
pub enum TimeSourceSpec {
    /// An LTC recording played against the host clock: its first sample is taken to be heard
    /// at `start_host_ns` (by default the host instant the source starts).
    Wav {
        /// The WAV file.
        path: PathBuf,
        /// Channel holding the LTC (0-based).
        channel: u16,
        /// Host time of the first sample, ns since the Unix epoch; `None`: when it starts.
        start_host_ns: Option<i64>,
    },
    /// An audio input (the sync box's LTC on a sound card), captured by a subprocess
    /// (`arecord` by default) and decoded live.
    Input(crate::input::CaptureSpec),
    /// The LTC reader's `/ltc/timecode` on the bus domain `domain` of this host: each sample's
    /// host time (the reader's clock at the frame's first edge, the host's real-time clock) and
    /// its LTC time.
    Bus {
        /// The bus domain.
        domain: String,
    },
}

impl TimeSourceSpec {
    /// Short name for the status line and messages.
    pub fn describe(&self) -> String {
        match self {
            TimeSourceSpec::Wav { path, .. } => format!(
                "wav {}",
                path.file_name()
                    .unwrap_or(path.as_os_str())
                    .to_string_lossy()
            ),
            TimeSourceSpec::Bus { domain } => format!("bus {domain} /ltc/timecode"),
            TimeSourceSpec::Input(c) => format!("input {} ch {}", c.device, c.channel),
        }
    }
}

/// How far a source has got.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceState {
    /// No LTC decoded yet, or too few frames for a clock fit.
    Waiting,
    /// The mapping is established and the source delivers frames.
    Locked,
    /// The source ended (the recording is over); the last fit extrapolates.
    Ended,
    /// The source failed; the last fit (if any) extrapolates.
    Failed(String),
}

/// What the screen needs of a source at one refresh: the mapping and what to show about it.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceSnapshot {
    /// State of the source.
    pub state: SourceState,
    /// The clock fit, once established.
    pub mapping: Option<LinearClockMapping>,
    /// The latest decoded timecode and the host time of its first edge.
    pub last_frame: Option<(Timecode, i64)>,
    /// Frames decoded so far.
    pub frames: u64,
    /// Unix ns of timecode 00:00:00:00 on the LTC timebase.
    pub midnight_ns: i64,
}

impl SourceSnapshot {
    /// LTC time at host instant `host_time_ns`, ns since timecode 00:00:00:00 (what
    /// [`flexrec_schemas::sync_screen::ShownValue::at`] takes), once the mapping is established.
    pub fn ltc_since_midnight_ns(&self, host_time_ns: i64) -> Option<i64> {
        let m = self.mapping.as_ref()?;
        Some(m.to_ltc_ns(host_time_ns)? - self.midnight_ns)
    }
}

/// A running time source: its thread and the snapshot it keeps up to date.
#[derive(Debug)]
pub struct TimeSource {
    shared: Arc<Mutex<SourceSnapshot>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    name: String,
}

impl TimeSource {
    /// Starts `spec`; errors (a missing or unreadable file, no LTC in it) name the input.
    pub fn start(spec: &TimeSourceSpec) -> Result<Self> {
        let timebase = LtcTimebase::new(chrono::Utc::now().date_naive());
        let shared = Arc::new(Mutex::new(SourceSnapshot {
            state: SourceState::Waiting,
            mapping: None,
            last_frame: None,
            frames: 0,
            midnight_ns: timebase.midnight_ns(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let name = spec.describe();
        let thread = match spec {
            TimeSourceSpec::Wav {
                path,
                channel,
                start_host_ns,
            } => {
                let wav = WavPlayer::open(path, *channel, timebase)?;
                let start_ns = start_host_ns.unwrap_or_else(host_now_ns);
                let (shared, stop) = (shared.clone(), stop.clone());
                std::thread::Builder::new()
                    .name("screen-ltc-wav".into())
                    .spawn(move || wav.play(start_ns, &shared, &stop))
                    .map_err(|source| ScreenError::Thread {
                        name: "screen-ltc-wav",
                        source,
                    })?
            }
            TimeSourceSpec::Input(capture) => {
                crate::input::start(capture, timebase, shared.clone(), stop.clone())?
            }
            TimeSourceSpec::Bus { domain } => {
                let bus = BusListener::open(domain)?;
                let (shared, stop) = (shared.clone(), stop.clone());
                std::thread::Builder::new()
                    .name("screen-ltc-bus".into())
                    .spawn(move || bus.listen(&shared, &stop))
                    .map_err(|source| ScreenError::Thread {
                        name: "screen-ltc-bus",
                        source,
                    })?
            }
        };
        Ok(TimeSource {
            shared,
            stop,
            thread: Some(thread),
            name,
        })
    }

    /// The source's current state and mapping.
    pub fn snapshot(&self) -> SourceSnapshot {
        lock(&self.shared).clone()
    }

    /// What the source is, for the status line.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for TimeSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

pub(crate) fn lock(m: &Mutex<SourceSnapshot>) -> std::sync::MutexGuard<'_, SourceSnapshot> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The clock of one source: the LTC reader (decoder plus buffer stamps) and the mapper.
pub(crate) fn new_clock(sample_rate: u32, timebase: LtcTimebase, name: &str) -> Result<LtcClock> {
    let ltc_err = |source| ScreenError::Ltc {
        source_name: name.to_string(),
        source,
    };
    let reader = LtcReader::new(ReaderOptions::new(sample_rate, timebase).frame_id("screen"))
        .map_err(ltc_err)?;
    let mapper = OnlineClockMapper::new(MapperOptions::new()).map_err(ltc_err)?;
    Ok(LtcClock::new(reader, mapper))
}

/// Publishes what a clock decoded into the shared snapshot.
pub(crate) fn publish(shared: &Mutex<SourceSnapshot>, clock: &LtcClock, frames: &[TimecodeSample]) {
    let mut s = lock(shared);
    s.frames += frames.len() as u64;
    if let Some(f) = frames.last()
        && let Ok(tc) = Timecode::new(f.hours, f.minutes, f.seconds, f.frames, f.frame_rate)
    {
        s.last_frame = Some((tc, f.host_time_ns));
    }
    s.mapping = clock.mapper().snapshot();
    if s.mapping.is_some() && s.state == SourceState::Waiting {
        s.state = SourceState::Locked;
    }
}

/// An LTC recording played against the host clock, in sound-card-sized buffers each handed to
/// the reader when its last sample would have been heard.
struct WavPlayer {
    path: PathBuf,
    sample_rate: u32,
    samples: Vec<f32>,
    clock: LtcClock,
}

/// Buffer length of the played recording, s (a sound card's period).
const WAV_BUFFER_S: f64 = 0.01;

impl WavPlayer {
    fn open(path: &std::path::Path, channel: u16, timebase: LtcTimebase) -> Result<Self> {
        let name = path.display().to_string();
        let wav =
            flexrec_sync::ltc::wav::read_wav(path, channel).map_err(|source| ScreenError::Ltc {
                source_name: name.clone(),
                source,
            })?;
        // Check up front that the recording holds LTC, so a wrong file fails at start.
        let opts = flexrec_sync::ltc::DecoderOptions::new(wav.sample_rate);
        let probe_len = wav.samples.len().min(wav.sample_rate as usize * 2);
        let decoded =
            flexrec_sync::ltc::decode_all(opts, &wav.samples[..probe_len]).map_err(|e| {
                ScreenError::NoLtc {
                    path: path.to_path_buf(),
                    reason: e.to_string(),
                }
            })?;
        if decoded.iter().all(|f| f.timecode.is_none()) {
            return Err(ScreenError::NoLtc {
                path: path.to_path_buf(),
                reason: format!(
                    "no valid timecode in its first {:.1} s",
                    probe_len as f64 / f64::from(wav.sample_rate)
                ),
            });
        }
        Ok(WavPlayer {
            path: path.to_path_buf(),
            sample_rate: wav.sample_rate,
            clock: new_clock(wav.sample_rate, timebase, &name)?,
            samples: wav.samples,
        })
    }

    fn play(mut self, start_ns: i64, shared: &Mutex<SourceSnapshot>, stop: &AtomicBool) {
        let sr = f64::from(self.sample_rate);
        let chunk = ((sr * WAV_BUFFER_S).round() as usize).max(1);
        let host_of = |sample: usize| start_ns + (sample as f64 / sr * 1e9).round() as i64;
        let mut pos = 0;
        while pos < self.samples.len() && !stop.load(Ordering::Relaxed) {
            let end = (pos + chunk).min(self.samples.len());
            let due = host_of(end);
            let wait = due - host_now_ns();
            if wait > 0 {
                // In steps, so that a stop is seen while waiting for a late start.
                std::thread::sleep(Duration::from_nanos(wait.min(50_000_000) as u64));
                continue;
            }
            let frames = self
                .clock
                .push(host_of(pos), AudioBuffer::F32(&self.samples[pos..end]));
            publish(shared, &self.clock, &frames);
            pos = end;
        }
        let mut s = lock(shared);
        if s.mapping.is_none() {
            s.state = SourceState::Failed(format!(
                "{}: ended before the clock mapping was established ({} frames)",
                self.path.display(),
                s.frames
            ));
        } else {
            s.state = SourceState::Ended;
        }
    }
}

/// The LTC reader's timecode samples from the bus, fed to the clock mapping.
struct BusListener {
    domain: String,
    receiver: flexrec_bus::IoxReceiver,
    /// Kept for the receiver's lifetime (the node).
    _transport: flexrec_bus::IoxTransport,
    mapper: OnlineClockMapper,
}

impl BusListener {
    fn open(domain: &str) -> Result<Self> {
        use flexrec_bus::Transport as _;
        use flexrec_schemas::topics::LTC_TIMECODE;
        let bus_err = |e: flexrec_bus::BusError| ScreenError::Bus {
            domain: domain.to_string(),
            source: e,
        };
        let class = LTC_TIMECODE.class();
        let spec = flexrec_bus::TopicSpec::new(
            LTC_TIMECODE.name(),
            flexrec_bus::QosClass::new(class.droppable(), class.bus_queue_depth()),
        )
        .map_err(bus_err)?;
        let d = flexrec_bus::BusDomain::new(domain).map_err(bus_err)?;
        let transport = flexrec_bus::IoxTransport::new(&d, "sync_screen").map_err(bus_err)?;
        let receiver = transport.receiver(&[spec]).map_err(bus_err)?;
        let mapper =
            OnlineClockMapper::new(MapperOptions::new()).map_err(|source| ScreenError::Ltc {
                source_name: format!("bus {domain}"),
                source,
            })?;
        Ok(BusListener {
            domain: domain.to_string(),
            receiver,
            _transport: transport,
            mapper,
        })
    }

    fn listen(mut self, shared: &Mutex<SourceSnapshot>, stop: &AtomicBool) {
        use flexrec_bus::{BusEvent, Receiver as _};
        let ns_per_day = flexrec_sync::timecode::NS_PER_DAY;
        while !stop.load(Ordering::Relaxed) {
            let mut seen = Vec::new();
            let mut left = None;
            let r =
                self.receiver
                    .wait(Duration::from_millis(100), |event| match event {
                        BusEvent::Sample {
                            header, payload, ..
                        } => match flexrec_schemas::cdr::decode::<
                            flexrec_schemas::flexrec_msgs::Timecode,
                        >(payload)
                        {
                            Ok(msg) => seen.push((header.log_time_ns(), msg)),
                            Err(e) => tracing::warn!("/ltc/timecode sample not decodable: {e}"),
                        },
                        BusEvent::PublisherLeft { peer, .. }
                        | BusEvent::PublisherDied { peer, .. } => left = Some(peer.node_name),
                        _ => {}
                    });
            if let Err(e) = r {
                lock(shared).state = SourceState::Failed(format!("bus {}: {e}", self.domain));
                return;
            }
            let mut s = lock(shared);
            for (log_time_ns, msg) in seen {
                let tc = FrameRate::ALL
                    .into_iter()
                    .find(|r| (r.label_fps() - msg.rate).abs() < 0.01)
                    .and_then(|rate| {
                        Timecode::new(msg.hours, msg.minutes, msg.seconds, msg.frames, rate).ok()
                    });
                let Some(ltc_ns) =
                    log_time_ns.or_else(|| tc.map(|tc| s.midnight_ns + tc.to_ns_since_midnight()))
                else {
                    continue;
                };
                if s.frames == 0 {
                    // Timecode 00:00:00:00 of the day the LTC says, whatever the session date.
                    s.midnight_ns = ltc_ns - ltc_ns.rem_euclid(ns_per_day);
                }
                self.mapper.observe(msg.host_time_ns, ltc_ns);
                s.frames += 1;
                if let Some(tc) = tc {
                    s.last_frame = Some((tc, msg.host_time_ns));
                }
            }
            s.mapping = self.mapper.snapshot();
            if let Some(node) = left {
                s.state = SourceState::Failed(format!("the LTC reader {node:?} left the bus"));
            } else if s.mapping.is_some() && !matches!(s.state, SourceState::Failed(_)) {
                s.state = SourceState::Locked;
            }
        }
    }
}
