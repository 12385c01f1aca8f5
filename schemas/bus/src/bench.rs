//! Throughput benchmark of the bus: payload bytes per second from a publisher process to a receiver.
//!
//! The receiver runs in the calling process; the publisher runs in a second process started from a
//! [`Command`] the caller provides (normally the calling executable itself), which must call
//! [`peer_main_from_env`] first thing in `main` so it turns into the benchmark publisher.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use crate::{
    BusDomain, BusError, BusEvent, IoxTransport, Publisher, QosClass, Receiver, SampleTimes,
    TopicSpec, Transport,
};

/// Environment variable that turns a process into the benchmark publisher: `<domain>:<payload_len>:<samples>`.
pub const PEER_ENV: &str = "FLEXREC_BUS_BENCH_PEER";

const TOPIC: &str = "/bench/payload";
/// How long the publisher waits for the receiver to connect.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(20);
/// How long the receiver waits for the whole run.
const RUN_TIMEOUT: Duration = Duration::from_secs(120);

/// Settings of one benchmark run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BenchOptions {
    payload_len: usize,
    samples: u64,
    depth: usize,
    copy_out: bool,
}

impl BenchOptions {
    /// A run with `payload_len`-byte samples.
    pub fn new(payload_len: usize) -> Self {
        Self {
            payload_len,
            samples: 400,
            depth: 4,
            copy_out: true,
        }
    }

    /// Samples to send. Default: 400.
    pub fn samples(mut self, n: u64) -> Self {
        self.samples = n.max(2);
        self
    }

    /// Receiver queue depth (the topic is reliable: the publisher waits when it is full). Default: 4.
    pub fn depth(mut self, n: usize) -> Self {
        self.depth = n.max(1);
        self
    }

    /// Whether the receiver copies each payload once into its own buffer, as the recorder's writer does;
    /// otherwise it reads only the first and last byte. Default: true.
    pub fn copy_out(mut self, yes: bool) -> Self {
        self.copy_out = yes;
        self
    }
}

/// The result of one benchmark run.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchReport {
    /// Payload bytes per sample.
    pub payload_len: usize,
    /// Samples the publisher sent.
    pub samples: u64,
    /// Samples received.
    pub received: u64,
    /// Samples lost (must be 0: the topic is reliable).
    pub dropped: u64,
    /// Whether each payload was copied out once.
    pub copy_out: bool,
    /// Time from the end of the warm-up (the first tenth of the samples) to the last sample received.
    pub elapsed: Duration,
    /// Payload megabytes (10^6 bytes) per second after the warm-up.
    pub mb_per_s: f64,
    /// Samples per second.
    pub samples_per_s: f64,
}

/// Measures as-fast-as-possible throughput with a publisher in another process started from `peer`
/// (stdin/stdout are set to null; [`PEER_ENV`] is set).
pub fn throughput(opts: &BenchOptions, mut peer: Command) -> Result<BenchReport, BusError> {
    static RUN: AtomicU32 = AtomicU32::new(0);
    let fail = |reason: String| BusError::Bench {
        payload_len: opts.payload_len,
        reason,
    };
    let domain = BusDomain::new(&format!(
        "bench_{}_{}",
        std::process::id(),
        RUN.fetch_add(1, Ordering::Relaxed)
    ))?;
    let transport = IoxTransport::new(&domain, "bench_receiver")?;
    let spec = topic(opts.payload_len, opts.depth)?;
    let mut receiver = transport.receiver(std::slice::from_ref(&spec))?;

    let mut child = peer
        .env(
            PEER_ENV,
            format!("{}:{}:{}", domain.name(), opts.payload_len, opts.samples),
        )
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| fail(format!("cannot start the publisher process: {e}")))?;

    let mut out = vec![0u8; opts.payload_len];
    let mut received = 0u64;
    // The first tenth of the run touches fresh shared memory (page faults); the clock starts after it.
    let warmup = (opts.samples / 10).max(1);
    let mut first: Option<Instant> = None;
    let mut last = Instant::now();
    let mut checksum = 0u64;
    let mut bad_len = None;
    let started = Instant::now();
    let mut peer_done = None;
    while received < opts.samples {
        receiver.wait(Duration::from_millis(100), |event| {
            if let BusEvent::Sample { payload, .. } = event {
                let now = Instant::now();
                received += 1;
                if received == warmup {
                    first = Some(now);
                }
                last = now;
                if payload.len() != out.len() {
                    bad_len = Some(payload.len());
                } else if opts.copy_out {
                    out.copy_from_slice(payload);
                    checksum = checksum.wrapping_add(u64::from(out[out.len() / 2]));
                } else if let (Some(a), Some(b)) = (payload.first(), payload.last()) {
                    checksum = checksum.wrapping_add(u64::from(*a) + u64::from(*b));
                }
            }
        })?;
        if let Some(len) = bad_len {
            return Err(fail(format!(
                "received a {len}-byte sample, expected {}",
                opts.payload_len
            )));
        }
        if peer_done.is_none() {
            peer_done = child
                .try_wait()
                .map_err(|e| fail(format!("cannot poll the publisher process: {e}")))?;
            if let Some(status) = peer_done
                && !status.success()
            {
                return Err(fail(format!("the publisher process failed: {status}")));
            }
        } else if receiver.wait(Duration::from_millis(200), |_| {})? == 0 {
            break;
        }
        if started.elapsed() > RUN_TIMEOUT {
            let _ = child.kill();
            return Err(fail(format!(
                "timed out after {RUN_TIMEOUT:?} with {received} of {} samples",
                opts.samples
            )));
        }
    }
    let status = child
        .wait()
        .map_err(|e| fail(format!("cannot wait for the publisher process: {e}")))?;
    if !status.success() {
        return Err(fail(format!("the publisher process failed: {status}")));
    }
    std::hint::black_box(checksum);
    let stats = receiver.stats()[0].clone();
    drop(receiver);
    drop(transport);
    let _ = crate::remove_domain_files(&domain);
    let elapsed = first.map(|f| last - f).unwrap_or_default();
    let secs = elapsed.as_secs_f64().max(1e-9);
    // The sample that starts the clock is not counted in the rate.
    let timed = received.saturating_sub(warmup) as f64;
    Ok(BenchReport {
        payload_len: opts.payload_len,
        samples: opts.samples,
        received,
        dropped: stats.dropped() + opts.samples.saturating_sub(stats.published_seen),
        copy_out: opts.copy_out,
        elapsed,
        mb_per_s: timed * opts.payload_len as f64 / secs / 1e6,
        samples_per_s: timed / secs,
    })
}

/// If [`PEER_ENV`] is set, runs the benchmark publisher it describes and returns its outcome; otherwise
/// returns `None` at once.
pub fn peer_main_from_env() -> Option<Result<(), BusError>> {
    let spec = std::env::var(PEER_ENV).ok()?;
    Some(run_peer(&spec))
}

fn run_peer(spec: &str) -> Result<(), BusError> {
    let bad = |reason: String| BusError::Bench {
        payload_len: 0,
        reason: format!("bad {PEER_ENV}={spec:?}: {reason}"),
    };
    let mut parts = spec.split(':');
    let (Some(domain), Some(len), Some(samples), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(bad("expected <domain>:<payload_len>:<samples>".to_owned()));
    };
    let payload_len: usize = len
        .parse()
        .map_err(|e| bad(format!("payload_len {len:?}: {e}")))?;
    let samples: u64 = samples
        .parse()
        .map_err(|e| bad(format!("samples {samples:?}: {e}")))?;
    let domain = BusDomain::new(domain)?;
    let transport = IoxTransport::new(&domain, "bench_publisher")?;
    // The receiver created the topic; its depth is what it asked for, ours only has to be compatible.
    let mut publisher = transport.publisher(&topic(payload_len, 1)?)?;
    let deadline = Instant::now() + CONNECT_TIMEOUT;
    while publisher.receivers() == 0 {
        if Instant::now() > deadline {
            return Err(BusError::Bench {
                payload_len,
                reason: format!("no receiver connected within {CONNECT_TIMEOUT:?}"),
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let frame: Vec<u8> = (0..payload_len).map(|i| (i % 251) as u8).collect();
    for i in 0..samples {
        publisher.publish_bytes(&frame, SampleTimes::device(i as i64))?;
    }
    Ok(())
}

fn topic(payload_len: usize, depth: usize) -> Result<TopicSpec, BusError> {
    Ok(TopicSpec::new(TOPIC, QosClass::Reliable { depth })?.initial_max_len(payload_len))
}
