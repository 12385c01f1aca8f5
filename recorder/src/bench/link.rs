//! `flexrec bench link`: the Kinect PC's streams through the zenoh hop against the same streams
//! over iceoryx2 on one host, in one run.
//!
//! The bench runs on the recorder's host (a network namespace the binary sets up, with the
//! remote host in another, joined by a veth link that `tc` shapes to the link's speed). Each case
//! records the Kinect PC alone twice: paced to wall-clock time, for the publish-to-written
//! latency a session sees, and as fast as the device can render, for the throughput. The remote
//! cases start the device on the other host through `host`, which runs `flexrec host` there. A
//! last remote case, paced, takes the link down for a few seconds mid-session (`ip link set`
//! on the recorder's end of the veth): what the sending host spooled meanwhile must reach the
//! file, so the writer drops nothing.
//!
//! The hop is plain TCP, chosen explicitly (`--insecure` on both ends): the two namespaces
//! exist only on this machine, and the figures measure zenoh's transport without TLS.

use crate::config::SessionConfig;
use crate::document::SessionDocument;
use crate::launcher::DeviceLauncher;
use crate::remote::RemoteHosts;
use crate::session::{SessionOptions, run_session};
use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_link::LinkConfig;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Options of [`link_bench`].
#[derive(Debug, Clone)]
pub struct LinkBenchOptions {
    lab_s: f64,
    dir: PathBuf,
    listen: String,
    link: String,
    cut: Option<(String, Duration)>,
}

impl LinkBenchOptions {
    /// Recordings in `dir`, the link listening on `listen` (`tcp/ADDR:PORT` on this host, plain
    /// TCP allowed explicitly: [`LinkConfig::insecure`]).
    pub fn new(dir: impl Into<PathBuf>, listen: impl Into<String>) -> Self {
        Self {
            lab_s: 4.0,
            dir: dir.into(),
            listen: listen.into(),
            link: "1 Gbit/s".into(),
            cut: None,
        }
    }
    /// Adds the case with a link cut: `interface` (this host's end of the link) goes down for
    /// `down` two seconds into streaming. Default: no such case.
    pub fn cut(mut self, interface: impl Into<String>, down: Duration) -> Self {
        self.cut = Some((interface.into(), down));
        self
    }
    /// Lab time each session records, s. Default: 4.
    pub fn lab_s(mut self, s: f64) -> Self {
        self.lab_s = s.max(1.0);
        self
    }
    /// How the link is described in the report (its shaping). Default: `1 Gbit/s`.
    pub fn link(mut self, description: impl Into<String>) -> Self {
        self.link = description.into();
        self
    }
}

/// One session of the bench.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkCase {
    /// `one host` or `over the link`.
    pub path: &'static str,
    /// Paced to wall-clock time (else as fast as possible).
    pub paced: bool,
    /// Bytes written per wall second from the first sample until the last was in the file,
    /// MB/s.
    pub throughput_mb_s: Option<f64>,
    /// Publish-to-written latency, median and 99th percentile, ms.
    pub latency_ms: (Option<f64>, Option<f64>),
    /// Samples lost on the bus, by the writer or over the link.
    pub dropped: u64,
    /// How long the link was cut, s (`None`: not cut).
    pub cut_s: Option<f64>,
    /// Samples written.
    pub samples: u64,
}

/// The Kinect PC alone, every camera at its full size, `lab_s` of lab time.
fn kinect_document(lab_s: f64) -> Result<(SessionDocument, Vec<flexrec_sim::World>)> {
    let mut config = SessionConfig::default();
    config.devices.robot_pc = false;
    config.devices.ltc_reader = false;
    config.devices.mvs = false;
    let mut plan = config.plan();
    plan.sequences = Some(1);
    plan.duration_s = Some(lab_s);
    SessionDocument::resolve(
        &plan,
        &config.devices.enabled(),
        config.chunk_policy(),
        flexrec_bus::wall_now_ns(),
    )
}

/// Takes `interface` down for `down`, `after` the first sample was written, then up again.
fn cut_link(interface: &str, after: Duration, down: Duration, streaming: &AtomicBool) {
    while !streaming.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(after);
    let set = |state: &str| match std::process::Command::new("ip")
        .args(["link", "set", interface, state])
        .status()
    {
        Ok(s) if s.success() => {}
        Ok(s) => tracing::warn!("ip link set {interface} {state}: {s}"),
        Err(e) => tracing::warn!("ip link set {interface} {state}: {e}"),
    };
    set("down");
    std::thread::sleep(down);
    set("up");
}

fn run_case(
    path: &'static str,
    paced: bool,
    opts: &LinkBenchOptions,
    launcher: &dyn DeviceLauncher,
    remote: Option<&RemoteHosts>,
    cut: Option<&(String, Duration)>,
) -> Result<LinkCase> {
    // A cut case records long enough for the outage and what the spool holds after it.
    let lab_s = match cut {
        Some((_, down)) => opts.lab_s.max(down.as_secs_f64() + 6.0),
        None => opts.lab_s,
    };
    let (doc, worlds) = kinect_document(lab_s)?;
    let out = opts.dir.join(format!(
        "link-{}-{}{}.mcap",
        path.replace(' ', "_"),
        if paced { "paced" } else { "fast" },
        if cut.is_some() { "-cut" } else { "" }
    ));
    let stop = AtomicBool::new(false);
    let options = SessionOptions::new(doc, &out)
        .realtime(paced)
        .start_lead(Duration::from_secs(if remote.is_some() { 5 } else { 2 }))
        .linked_devices(remote.iter().flat_map(|r| r.hosts().to_vec()))
        .link_status(remote.map(|r| r.link_status()));
    let streaming = AtomicBool::new(false);
    let report = std::thread::scope(|scope| {
        if let Some((interface, down)) = cut {
            std::thread::Builder::new()
                .name("bench-link-cut".into())
                .spawn_scoped(scope, || {
                    cut_link(interface, Duration::from_secs(2), *down, &streaming)
                })
                .map_err(|e| RecorderError::Device {
                    device: "bench-link-cut".into(),
                    reason: e.to_string(),
                })?;
        }
        let progress = |s: &crate::writer::RecordStats| {
            if s.messages_written > 0 {
                streaming.store(true, Ordering::Relaxed);
            }
        };
        let report = match remote {
            Some(r) => run_session(&options, &worlds, &r.launcher(launcher), &stop, progress),
            None => run_session(&options, &worlds, launcher, &stop, progress),
        };
        // A session that failed before its first sample still lets the cut thread end.
        streaming.store(true, Ordering::Relaxed);
        report
    })?;
    let _ = std::fs::remove_file(&out);
    if let Some((d, s)) = report.failed_devices.first() {
        return Err(RecorderError::Device {
            device: d.to_string(),
            reason: format!("failed in the {path} case: {s}"),
        });
    }
    let stats = &report.record.stats;
    let ms = |q| stats.latency.quantile_s(q).map(|s| s * 1e3);
    Ok(LinkCase {
        path,
        paced,
        throughput_mb_s: (stats.ingest_s > 0.0)
            .then(|| stats.bytes_written as f64 / stats.ingest_s / 1e6),
        latency_ms: (ms(0.5), ms(0.99)),
        dropped: report.dropped(),
        cut_s: cut.map(|(_, d)| d.as_secs_f64()),
        samples: stats.messages_written,
    })
}

/// Runs the bench (see the module documentation): the one-host cases through `launcher`, then
/// the remote ones, `host(endpoint)` starting `flexrec host kinect-pc --connect endpoint` on the
/// other host before each and `wait_host()` reaping it after.
pub fn link_bench(
    opts: &LinkBenchOptions,
    launcher: &dyn DeviceLauncher,
    host: &mut dyn FnMut(&str) -> Result<()>,
    wait_host: &mut dyn FnMut() -> Result<()>,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    std::fs::create_dir_all(&opts.dir).map_err(|source| RecorderError::Io {
        path: opts.dir.clone(),
        source,
    })?;
    let mut cases = Vec::new();
    for paced in [true, false] {
        progress(&format!(
            "one host, {}",
            if paced {
                "paced"
            } else {
                "as fast as possible"
            }
        ));
        cases.push(run_case("one host", paced, opts, launcher, None, None)?);
    }
    // Plain TCP between the bench's own namespaces, by choice ([`LinkConfig::insecure`]).
    let link = LinkConfig::new().insecure(true).listen(&opts.listen);
    let mut remote_cases = vec![(true, None), (false, None)];
    if let Some(cut) = &opts.cut {
        remote_cases.push((true, Some(cut)));
    }
    for (paced, cut) in remote_cases {
        progress(&format!(
            "over the link, {}{}",
            if paced {
                "paced"
            } else {
                "as fast as possible"
            },
            match cut {
                Some((_, d)) => format!(", the link cut for {:.0} s", d.as_secs_f64()),
                None => String::new(),
            }
        ));
        let remote = RemoteHosts::open(&link, vec![DeviceKind::KinectPc])?;
        host(&opts.listen)?;
        remote.wait_for_hosts(Duration::from_secs(60), &AtomicBool::new(false), |_, _| {})?;
        let case = run_case("over the link", paced, opts, launcher, Some(&remote), cut);
        wait_host()?;
        cases.push(case?);
    }
    Ok(link_report(&cases, &opts.link, opts.lab_s))
}

/// The case of `path` and pacing without a cut.
fn find<'a>(cases: &'a [LinkCase], path: &str, paced: bool) -> Option<&'a LinkCase> {
    cases
        .iter()
        .find(|c| c.path == path && c.paced == paced && c.cut_s.is_none())
}

/// The report of [`link_bench`]: each case, then the link's ratios to one host.
pub fn link_report(cases: &[LinkCase], link: &str, lab_s: f64) -> Report {
    let mut report = Report::new("bench link");
    let sec = report.section(format!(
        "the Kinect PC's streams (two Kinects at full size, {lab_s:.0} s of lab time per session): on the recorder's host over iceoryx2, and from another network namespace through the zenoh hop (plain TCP, --insecure) over a veth link shaped to {link}"
    ));
    sec.text(format!(
        "{:<14} {:<8} {:>10} {:>12} {:>12} {:>9} {:>8}",
        "path", "pacing", "MB/s", "p50 ms", "p99 ms", "samples", "dropped"
    ));
    let opt = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
    for c in cases {
        sec.text(format!(
            "{:<14} {:<8} {:>10} {:>12} {:>12} {:>9} {:>8}",
            c.path,
            match (c.paced, c.cut_s) {
                (_, Some(s)) => format!("cut {s:.0} s"),
                (true, None) => "paced".into(),
                (false, None) => "fast".into(),
            },
            opt(c.throughput_mb_s, 1),
            opt(c.latency_ms.0, 2),
            opt(c.latency_ms.1, 2),
            c.samples,
            c.dropped
        ));
    }
    sec.text(
        "latency: from the device's bus publish (its host's wall clock) until the writer has the record in its chunk; over the link it includes the hop",
    );
    let ratio = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| a / b.max(1e-9));
    let (local_fast, remote_fast) = (
        find(cases, "one host", false),
        find(cases, "over the link", false),
    );
    let (local_paced, remote_paced) = (
        find(cases, "one host", true),
        find(cases, "over the link", true),
    );
    let thr = ratio(
        remote_fast.and_then(|c| c.throughput_mb_s),
        local_fast.and_then(|c| c.throughput_mb_s),
    );
    sec.figure(
        Figure::maybe(
            "throughput over the link / on one host (as fast as possible)",
            thr,
            "x",
            "a case recorded nothing",
        )
        .target(Target::AtLeast(0.8)),
    );
    let paced_thr = ratio(
        remote_paced.and_then(|c| c.throughput_mb_s),
        local_paced.and_then(|c| c.throughput_mb_s),
    );
    sec.figure(
        Figure::maybe(
            "throughput over the link / on one host (paced: the streams' own rate)",
            paced_thr,
            "x",
            "a case recorded nothing",
        )
        .target(Target::AtLeast(0.98)),
    );
    for (name, q) in [("median", 0), ("99th percentile", 1)] {
        let pick = |c: Option<&LinkCase>| {
            c.and_then(|c| {
                if q == 0 {
                    c.latency_ms.0
                } else {
                    c.latency_ms.1
                }
            })
        };
        sec.figure(Figure::maybe(
            format!("publish-to-written latency over the link / on one host, {name} (paced)"),
            ratio(pick(remote_paced), pick(local_paced)),
            "x",
            "a case recorded nothing",
        ));
    }
    let dropped = remote_paced.map(|c| c.dropped as f64);
    sec.figure(
        Figure::maybe(
            "samples dropped over the link (paced)",
            dropped,
            "",
            "the case did not run",
        )
        .target(Target::AtMost(0.0)),
    );
    if let Some(c) = cases.iter().find(|c| c.cut_s.is_some()) {
        sec.figure(
            Figure::new(
                format!(
                    "samples dropped with the link cut for {:.0} s mid-session (paced; the sending host spools, the writer takes the backlog)",
                    c.cut_s.unwrap_or_default()
                ),
                c.dropped as f64,
                "",
            )
            .target(Target::AtMost(0.0)),
        );
    }
    report
}

/// A fresh directory for the bench's recordings under `base`.
pub fn scratch_dir(base: &Path) -> PathBuf {
    base.join(format!("flexrec-bench-link-{}", std::process::id()))
}
