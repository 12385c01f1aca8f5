//! `flexrec bench record`: the capture path measured in one run.
//!
//! (a) Real time: payloads of a recorded session are fed through iceoryx2 at their recorded rate
//! by a separate feeder process while the writer records them: the writer's CPU share, drops and
//! publish-to-written latency. (b) As fast as possible: the same payloads fed without pacing,
//! against the same payloads written by an in-process MCAP writer, as a ratio.

use crate::document::SessionDocument;
use crate::launcher::{DeviceLauncher, RunningDevice};
use crate::plan::SessionPlan;
use crate::session::{SessionOptions, run_session};
use crate::streams::{DeviceKind, Stream};
use crate::writer::{ChunkPolicy, RecordOptions, RecordReport, record};
use crate::{RecorderError, Result};
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_base::cpu::process_cpu_s;
use flexrec_bus::{BusDomain, IoxTransport, Publisher, SampleTimes, Transport};
use flexrec_schemas::mcap_chunked::ChunkedWriter;
use flexrec_schemas::mcap_io::{McapReader, ReadFilter};
use std::path::Path;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Payloads of a recording, in log-time order, matched to the session's streams.
#[derive(Debug, Clone)]
pub struct Payloads {
    /// The streams, in bus order.
    pub streams: Vec<Stream>,
    /// (stream index, ns after the first sample, CDR payload).
    pub samples: Vec<(usize, i64, Vec<u8>)>,
    /// Span of the samples, ns.
    pub duration_ns: i64,
    /// Payload bytes in total.
    pub bytes: u64,
}

/// Reads the payloads of `file` whose topics are among `streams`.
pub fn load_payloads(file: &Path, streams: &[Stream]) -> Result<Payloads> {
    let reader = McapReader::open(file)?;
    let mut samples = Vec::new();
    let mut bytes = 0u64;
    // Each stream keeps its own timing relative to its first sample: Kinect topics carry the
    // Kinect clock, the others LTC.
    let mut first: Vec<Option<u64>> = vec![None; streams.len()];
    let mut duration_ns = 0i64;
    for m in reader.messages(ReadFilter::new())? {
        let m = m?;
        let Some(index) = streams.iter().position(|s| s.topic == m.channel.topic) else {
            continue;
        };
        let f = *first[index].get_or_insert(m.log_time_ns);
        let offset = m.log_time_ns.saturating_sub(f) as i64;
        duration_ns = duration_ns.max(offset);
        bytes += m.data.len() as u64;
        samples.push((index, offset, m.data.to_vec()));
    }
    if samples.is_empty() {
        return Err(RecorderError::Config {
            field: file.display().to_string(),
            reason: "holds no session streams to feed".into(),
        });
    }
    samples.sort_by_key(|s| s.1);
    Ok(Payloads {
        streams: streams.to_vec(),
        duration_ns,
        samples,
        bytes,
    })
}

/// How [`feed`] paces the payloads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FeedMode {
    /// At the recorded timing, repeated for `seconds` of wall time.
    Realtime {
        /// Wall time to feed, s.
        seconds: f64,
    },
    /// As fast as the bus takes them, `loops` times over.
    Fast {
        /// Passes over the payloads.
        loops: u32,
    },
}

/// Publishes `payloads` onto bus domain `domain` (the body of the feeder process).
pub fn feed(payloads: &Payloads, domain: &str, mode: FeedMode, stop: &AtomicBool) -> Result<u64> {
    let domain = BusDomain::new(domain)?;
    let transport = IoxTransport::new(&domain, "bench-feeder")?;
    let mut publishers = Vec::with_capacity(payloads.streams.len());
    for s in &payloads.streams {
        // As fast as possible means as fast as the writer takes them: every stream reliable.
        let spec = match mode {
            FeedMode::Fast { .. } => s.bus_topic_lossless()?,
            FeedMode::Realtime { .. } => s.bus_topic()?,
        };
        publishers.push(transport.publisher(&spec)?);
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while publishers.iter().any(|p| p.receivers() == 0) {
        if Instant::now() > deadline {
            return Err(RecorderError::Device {
                device: "bench-feeder".into(),
                reason: "no writer subscribed within 30 s".into(),
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Let the writer attach before streaming, and drain before the feeder exits (below).
    std::thread::sleep(Duration::from_millis(250));
    let start = Instant::now();
    let mut sent = 0u64;
    let period_ns = payloads.duration_ns.max(1) + 1_000_000_000 / 30;
    let mut pass = 0u32;
    loop {
        match mode {
            FeedMode::Fast { loops } if pass >= loops => break,
            FeedMode::Realtime { seconds } if start.elapsed().as_secs_f64() >= seconds => break,
            _ => {}
        }
        for (index, offset_ns, data) in &payloads.samples {
            if stop.load(Ordering::Relaxed) {
                return Ok(sent);
            }
            let t_ns = i64::from(pass) * period_ns + offset_ns;
            if let FeedMode::Realtime { seconds } = mode {
                if t_ns as f64 * 1e-9 >= seconds {
                    break;
                }
                let due = Duration::from_nanos(t_ns as u64);
                let now = start.elapsed();
                if due > now {
                    std::thread::sleep(due - now);
                }
            }
            let times = SampleTimes::device(t_ns).with_log_time(1_000_000_000_000_000_000 + t_ns);
            publishers[*index].publish_bytes(data, times)?;
            sent += 1;
        }
        pass += 1;
    }
    std::thread::sleep(Duration::from_secs(1));
    Ok(sent)
}

/// What the in-process reference writer achieved.
#[derive(Debug, Clone, Copy)]
pub struct IngestReport {
    /// Payload bytes written.
    pub bytes: u64,
    /// Wall time, s.
    pub seconds: f64,
}

impl IngestReport {
    /// Payload MB (1e6 bytes) per second.
    pub fn mb_per_s(&self) -> f64 {
        self.bytes as f64 / self.seconds.max(1e-9) / 1e6
    }
}

/// Writes `payloads` `loops` times straight into the capture writer at `out` (no bus): the
/// reference. The same writer, chunk policy, messages and times as the bus path; the clock runs
/// from the first message to the finished file.
pub fn ingest_in_process(
    payloads: &Payloads,
    loops: u32,
    out: &Path,
    policy: ChunkPolicy,
) -> Result<IngestReport> {
    let mut writer = ChunkedWriter::create(out, policy.writer_options())?;
    let mut channels = Vec::new();
    for s in &payloads.streams {
        channels.push(writer.add_topic_by_name(
            &s.topic,
            &s.type_name,
            s.mcap_qos(),
            policy.for_class(s.class),
        )?);
    }
    let start = Instant::now();
    let mut bytes = 0;
    let period_ns = payloads.duration_ns.max(1) + 1_000_000_000 / 30;
    let mut sequences = vec![0u32; channels.len()];
    for pass in 0..loops {
        for (index, offset_ns, data) in &payloads.samples {
            let t = (1_000_000_000_000_000_000 + i64::from(pass) * period_ns + offset_ns) as u64;
            writer.write_raw(channels[*index], sequences[*index], t, t, data)?;
            sequences[*index] += 1;
            bytes += data.len() as u64;
        }
    }
    writer.finish()?;
    Ok(IngestReport {
        bytes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Options of [`record_bench`].
#[derive(Debug, Clone)]
pub struct RecordBenchOptions {
    seconds: f64,
    loops: u32,
    source: Option<PathBuf>,
    dir: Option<PathBuf>,
}

impl Default for RecordBenchOptions {
    fn default() -> Self {
        Self {
            seconds: 10.0,
            loops: 3,
            source: None,
            dir: None,
        }
    }
}

impl RecordBenchOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Seconds of real-time feeding for (a). Default: 10.
    pub fn seconds(mut self, s: f64) -> Self {
        self.seconds = s;
        self
    }
    /// Passes over the payloads for (b). Default: 3.
    pub fn loops(mut self, n: u32) -> Self {
        self.loops = n.max(1);
        self
    }
    /// A recorded session to take the payloads from. Default: record a 2 s session first.
    pub fn source(mut self, path: Option<PathBuf>) -> Self {
        self.source = path;
        self
    }
    /// Directory for the bench's files (kept). Default: a temporary directory, removed after.
    pub fn dir(mut self, dir: Option<PathBuf>) -> Self {
        self.dir = dir;
        self
    }
}

/// Starts the feeder process of [`record_bench`]: it loads the payloads of `source` and calls
/// [`feed`] on bus domain `domain` in `mode`.
pub trait FeederLauncher {
    /// Starts the feeder.
    fn start_feeder(
        &self,
        domain: &str,
        source: &std::path::Path,
        mode: FeedMode,
    ) -> Result<Box<dyn RunningDevice>>;
}

/// The document of the bench's sessions: the sponge, one sequence, the default rig.
pub fn bench_document(
    duration_s: Option<f64>,
    seed: u64,
) -> Result<(SessionDocument, Vec<flexrec_sim::World>)> {
    let mut plan = SessionPlan::new("sponge", flexrec_sim::Protocol::Poke);
    plan.sequences = Some(1);
    plan.seed = Some(seed);
    plan.duration_s = duration_s;
    plan.ltc_start_ns = Some(1_773_480_600_000_000_000);
    // The streams' own classes (camera streams best effort), as real devices publish them:
    // the bench measures what the writer takes, not how long devices wait for it.
    SessionDocument::resolve(&plan, &DeviceKind::ALL, ChunkPolicy::default(), 0)
        .map(|(doc, worlds)| (doc.lossless(false), worlds))
}

/// Records a short simulated session into `path` as fast as the devices run (for benches that
/// need a real recording).
pub fn record_source_session(
    path: &std::path::Path,
    duration_s: f64,
    seed: u64,
    launcher: &dyn DeviceLauncher,
) -> Result<()> {
    let (doc, worlds) = bench_document(Some(duration_s), seed)?;
    let options = SessionOptions::new(doc, path).realtime(false);
    let stop = AtomicBool::new(false);
    let report = run_session(&options, &worlds, launcher, &stop, |_| {})?;
    if let Some((device, status)) = report.failed_devices.first() {
        return Err(RecorderError::Device {
            device: device.to_string(),
            reason: format!("failed while recording the bench source: {status}"),
        });
    }
    Ok(())
}

/// Runs `flexrec bench record` (see the module documentation).
pub fn record_bench(
    opts: &RecordBenchOptions,
    launcher: &dyn DeviceLauncher,
    feeder: &dyn FeederLauncher,
) -> Result<Report> {
    let tmp = match &opts.dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("flexrec-bench-record-{}", std::process::id())),
    };
    std::fs::create_dir_all(&tmp).map_err(|source| RecorderError::Io {
        path: tmp.clone(),
        source,
    })?;
    let result = record_bench_in(opts, &tmp, launcher, feeder);
    if opts.dir.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn record_bench_in(
    opts: &RecordBenchOptions,
    tmp: &std::path::Path,
    launcher: &dyn DeviceLauncher,
    feeder: &dyn FeederLauncher,
) -> Result<Report> {
    let streams = bench_document(None, 0)?.0.streams;
    let source = match &opts.source {
        Some(s) => s.clone(),
        None => {
            let path = tmp.join("source.mcap");
            tracing::info!("recording a 2 s source session for real payloads ...");
            record_source_session(&path, 2.0, 0, launcher)?;
            path
        }
    };
    let payloads = load_payloads(&source, &streams)?;
    let mut report = Report::new("bench record");
    let recorded_s = payloads.duration_ns as f64 * 1e-9;
    report.section("payloads").text(format!(
        "{} samples, {:.1} MB over {:.2} s of session time ({:.1} MB/s recorded rate), {} streams, from {}",
        payloads.samples.len(),
        payloads.bytes as f64 / 1e6,
        recorded_s,
        payloads.bytes as f64 / 1e6 / recorded_s.max(1e-9),
        streams.len(),
        source.display()
    ));

    let run_pass = |mode: FeedMode, out: PathBuf| -> Result<(RecordReport, Option<f64>, f64)> {
        let fast = matches!(mode, FeedMode::Fast { .. });
        let domain = format!(
            "flexrec_bench_{}_{}",
            std::process::id(),
            if fast { "fast" } else { "rt" }
        );
        let options = RecordOptions::new(&out, &domain, streams.clone()).lossless_bus(fast);
        let stop = AtomicBool::new(false);
        let cpu0 = process_cpu_s();
        let wall0 = Instant::now();
        let mut child = None;
        let report = std::thread::scope(|s| -> Result<_> {
            let writer = std::thread::Builder::new()
                .name("writer".into())
                .spawn_scoped(s, || record(options, &stop, |_| {}))
                .map_err(|e| RecorderError::Device {
                    device: "writer".into(),
                    reason: e.to_string(),
                })?;
            std::thread::sleep(Duration::from_millis(300));
            child = Some(feeder.start_feeder(&domain, &source, mode)?);
            writer.join().map_err(|_| RecorderError::Device {
                device: "writer".into(),
                reason: "writer thread panicked".into(),
            })?
        })?;
        let wall = wall0.elapsed().as_secs_f64();
        let cpu = process_cpu_s().zip(cpu0).map(|(a, b)| a - b);
        if let Some(mut c) = child {
            let exit = c.wait()?;
            if !exit.success {
                return Err(RecorderError::Device {
                    device: "bench-feeder".into(),
                    reason: format!("failed: {}", exit.status),
                });
            }
        }
        if let Ok(d) = flexrec_bus::BusDomain::new(&domain) {
            let _ = flexrec_bus::remove_domain_files(&d);
        }
        Ok((report, cpu, wall))
    };

    // (a) real time
    let (rt, cpu, wall) = run_pass(
        FeedMode::Realtime {
            seconds: opts.seconds,
        },
        tmp.join("realtime.mcap"),
    )?;
    let dropped: u64 = rt
        .stats
        .streams
        .iter()
        .map(|s| s.transport_dropped + s.writer_dropped)
        .sum();
    let ms = |q: Option<f64>| q.map(|s| s * 1e3);
    let sec = report.section(format!(
        "(a) real time, {:.1} s at the recorded rate ({:.1} MB/s)",
        opts.seconds,
        rt.stats.bytes_written as f64 / 1e6 / wall
    ));
    sec.figure(
        Figure::maybe(
            "writer CPU",
            cpu.map(|c| 100.0 * c / wall),
            "% of one core",
            "no /proc CPU time on this system",
        )
        .target(Target::AtMost(50.0)),
    )
    .figure(Figure::new("drops", dropped as f64, "").target(Target::AtMost(0.0)))
    .figure(
        Figure::maybe(
            "publish-to-written p99",
            ms(rt.stats.latency.quantile_s(0.99)),
            "ms",
            "no samples",
        )
        .target(Target::AtMost(2.0))
        .note(format!(
            "p50 {:.3} ms, {} samples",
            ms(rt.stats.latency.quantile_s(0.5)).unwrap_or(f64::NAN),
            rt.stats.latency.count()
        )),
    )
    .text("written = the sample's MCAP record is in its open chunk's buffer, copied out of shared memory")
    .figure(
        Figure::maybe(
            "publish-to-received p99 (the bus alone)",
            ms(rt.stats.transport_latency.quantile_s(0.99)),
            "ms",
            "no samples",
        )
        .note(format!(
            "p50 {:.3} ms",
            ms(rt.stats.transport_latency.quantile_s(0.5)).unwrap_or(f64::NAN)
        )),
    )
    .figure(
        Figure::maybe(
            "chunk close-to-file p99",
            ms(rt.stats.chunk_latency.quantile_s(0.99)),
            "ms",
            "no chunks",
        )
        .note(format!(
            "p50 {:.3} ms over {} chunks: compressed by mcap-chunks, handed to the OS; chunks close at 4 MiB or every second",
            ms(rt.stats.chunk_latency.quantile_s(0.5)).unwrap_or(f64::NAN),
            rt.stats.chunk_latency.count()
        )),
    );

    // (b) as fast as possible, against the in-process writer
    let (fast, _, _) = run_pass(FeedMode::Fast { loops: opts.loops }, tmp.join("fast.mcap"))?;
    // First sample to last sample in the file (see `ingest_seconds`): not the feeder's linger.
    let bus_s = fast.stats.ingest_s.max(1e-9);
    let bus_mbps = fast.stats.bytes_written as f64 / bus_s / 1e6;
    let reference = ingest_in_process(
        &payloads,
        opts.loops,
        &tmp.join("inprocess.mcap"),
        ChunkPolicy::default(),
    )?;
    let dropped_fast: u64 = fast
        .stats
        .streams
        .iter()
        .map(|s| s.transport_dropped + s.writer_dropped)
        .sum();
    report
        .section(format!(
            "(b) as fast as possible, {} passes ({:.1} MB)",
            opts.loops,
            reference.bytes as f64 / 1e6
        ))
        .figure(
            Figure::new("through iceoryx2 into the writer", bus_mbps, "MB/s")
                .note(format!("{dropped_fast} dropped; every stream reliable here")),
        )
        .figure(Figure::new(
            "in-process MCAP writer",
            reference.mb_per_s(),
            "MB/s",
        ))
        .figure(
            Figure::new("ratio bus / in-process", bus_mbps / reference.mb_per_s(), "")
                .target(Target::AtLeast(0.9)),
        )
        .text("both: the same capture writer, chunk policy (per-class compression, 4 MiB chunks), messages and times;")
        .text("the ratio is what the bus costs: the feeder process copying into shared memory and the writer's receive path");
    Ok(report)
}
