//! Measurements of the capture path: real recorded payloads fed through the bus into the writer,
//! at the recorded rate or as fast as possible, against the same payloads written in-process.

use crate::streams::Stream;
use crate::writer::ChunkPolicy;
use crate::{RecorderError, Result};
use flexrec_bus::{BusDomain, IoxTransport, Publisher, SampleTimes, Transport};
use flexrec_schemas::mcap_chunked::ChunkedWriter;
use flexrec_schemas::mcap_io::{McapReader, ReadFilter};
use std::path::Path;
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
        samples.push((index, offset, m.data));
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
            s.type_name,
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

/// CPU time this process has used (user + system), s, from `/proc/self/stat` (Linux).
pub fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    // Clock ticks: 100 per second on Linux (USER_HZ).
    Some((utime + stime) / 100.0)
}
