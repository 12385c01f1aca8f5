//! `flexrec bench speed`: whether a simulated session records in real time on this machine.
//! Records the default rig and `recorder/configs/small.toml` (the rig shrunk to laptop size), one
//! after the other, as `flexrec session` does (device processes paced to wall-clock time), and
//! reports each one's real-time factor and drops against their targets: at least 1.0x, none.

use crate::config::SessionConfig;
use crate::document::SessionDocument;
use crate::launcher::DeviceLauncher;
use crate::session::{SessionOptions, SessionReport, run_session};
use crate::{RecorderError, Result};
use flexrec_base::bench::{Figure, Report, Target};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

/// `recorder/configs/small.toml`, built in so the bench runs from anywhere.
pub const SMALL_CONFIG: &str = include_str!("../../configs/small.toml");

/// Name of the default rig's case.
pub const DEFAULT_RIG: &str = "default rig";

/// Options of [`speed_bench`].
#[derive(Debug, Clone)]
pub struct SpeedOptions {
    sequences: u32,
    dir: Option<PathBuf>,
}

impl Default for SpeedOptions {
    fn default() -> Self {
        Self::new()
    }
}

impl SpeedOptions {
    /// One sequence per session, files in a temporary directory.
    pub fn new() -> Self {
        Self {
            sequences: 1,
            dir: None,
        }
    }
    /// Sequences per session. Default 1 (a poke of the default object, about 6 s of lab time).
    pub fn sequences(mut self, n: u32) -> Self {
        self.sequences = n.max(1);
        self
    }
    /// Directory for the recordings, each removed once measured. Default: a fresh directory
    /// under the system temporary directory, removed afterwards.
    pub fn dir(mut self, dir: Option<PathBuf>) -> Self {
        self.dir = dir;
        self
    }
}

/// What one session of the bench did.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedCase {
    /// Which configuration.
    pub name: String,
    /// Lab time recorded, s.
    pub lab_s: f64,
    /// Wall time from the start of streaming until the last sample recorded was published, s.
    pub wall_s: Option<f64>,
    /// Lab seconds per wall second.
    pub realtime_factor: Option<f64>,
    /// Samples lost on the bus or by the writer.
    pub dropped: u64,
    /// Bytes written.
    pub bytes: u64,
    /// CPU seconds the session took (this process and its device processes, from resolving
    /// the plan to the end, startup and the closing summary included) per lab second: the cores
    /// it needs, whatever else the machine runs. `None` where `/proc` is not readable.
    pub cpu_per_lab_s: Option<f64>,
    /// Devices that failed.
    pub failed: Vec<String>,
}

/// CPU seconds of this process and of its children that have ended (user and system).
fn process_tree_cpu_s() -> Option<f64> {
    Some(flexrec_base::cpu::process_cpu_s()? + flexrec_base::cpu::children_cpu_s()?)
}

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Records one session of `config` into `dir` and measures it; `recorded` sees the file, which
/// is removed after.
fn run_case(
    name: &str,
    config: &SessionConfig,
    sequences: u32,
    dir: &std::path::Path,
    launcher: &dyn DeviceLauncher,
    recorded: &mut dyn FnMut(&str, &std::path::Path),
) -> Result<SpeedCase> {
    let cpu_before = process_tree_cpu_s();
    let mut plan = config.plan();
    plan.sequences = Some(sequences);
    let (doc, worlds) = SessionDocument::resolve(
        &plan,
        &config.devices.enabled(),
        config.chunk_policy(),
        now_ns(),
    )?;
    let out = dir.join(format!("speed-{}.mcap", name.replace(['/', ' ', '.'], "_")));
    crate::session::check_disk_space(&doc, &out)?;
    let stop = AtomicBool::new(false);
    let options = SessionOptions::new(doc, &out);
    let report: SessionReport = run_session(&options, &worlds, launcher, &stop, |_| {})?;
    // Before `recorded`, whose replays run as children of this process too.
    let cpu_s = process_tree_cpu_s().zip(cpu_before).map(|(a, b)| a - b);
    recorded(name, &out);
    let _ = std::fs::remove_file(&out);
    Ok(SpeedCase {
        name: name.to_string(),
        lab_s: report.lab_s,
        wall_s: report.streaming_wall_s(),
        realtime_factor: report.realtime_factor(),
        dropped: report.dropped(),
        bytes: report.record.stats.bytes_written,
        cpu_per_lab_s: cpu_s
            .filter(|_| report.lab_s > 0.0)
            .map(|c| c / report.lab_s),
        failed: report
            .failed_devices
            .iter()
            .map(|(d, s)| format!("{d}: {s}"))
            .collect(),
    })
}

/// Runs `flexrec bench speed` (see the module documentation); `progress` is told each case's
/// name before it starts, `recorded` gets each case's name and recording before the file is
/// removed (the replay rows are measured on the default rig's).
pub fn speed_bench(
    opts: &SpeedOptions,
    launcher: &dyn DeviceLauncher,
    progress: &mut dyn FnMut(&str),
    recorded: &mut dyn FnMut(&str, &std::path::Path),
) -> Result<Report> {
    let dir = match &opts.dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("flexrec-bench-speed-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).map_err(|source| RecorderError::Io {
        path: dir.clone(),
        source,
    })?;
    let small = SessionConfig::parse(SMALL_CONFIG).map_err(|message| RecorderError::Config {
        field: "recorder/configs/small.toml".into(),
        reason: message,
    })?;
    let cases = [
        (DEFAULT_RIG, SessionConfig::default()),
        ("configs/small.toml", small),
    ];
    let mut results = Vec::new();
    let mut failure = None;
    for (name, config) in &cases {
        progress(name);
        match run_case(name, config, opts.sequences, &dir, launcher, recorded) {
            Ok(c) => results.push(c),
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
    }
    if opts.dir.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(speed_report(&results, opts.sequences))
}

/// The report of [`speed_bench`].
pub fn speed_report(cases: &[SpeedCase], sequences: u32) -> Report {
    let mut report = Report::new("bench speed");
    let sec = report.section(format!(
        "simulated sessions paced to wall-clock time, {sequences} sequence(s) each, as `flexrec session` records them"
    ));
    sec.text(format!(
        "{:<20} {:>8} {:>8} {:>10} {:>8} {:>9} {:>14}",
        "session", "lab s", "wall s", "x real", "dropped", "MB", "CPU-s / lab-s"
    ));
    for c in cases {
        sec.text(format!(
            "{:<20} {:>8.1} {:>8} {:>10} {:>8} {:>9.0} {:>14}",
            c.name,
            c.lab_s,
            c.wall_s.map_or("-".into(), |w| format!("{w:.1}")),
            c.realtime_factor.map_or("-".into(), |f| format!("{f:.2}")),
            c.dropped,
            c.bytes as f64 / 1e6,
            c.cpu_per_lab_s.map_or("-".into(), |f| format!("{f:.2}")),
        ));
        for f in &c.failed {
            sec.text(format!("  device failed: {f}"));
        }
    }
    sec.text(format!(
        "CPU-s / lab-s: the cores a session keeps busy (startup and closing summary included); \
         real time needs fewer than this machine's {} and the rest of its load",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    ));
    for c in cases {
        sec.figure(
            Figure::maybe(
                format!("{}: session real-time factor", c.name),
                c.realtime_factor,
                "x real time",
                "no sample was recorded",
            )
            .target(Target::AtLeast(1.0)),
        )
        .figure(
            Figure::new(format!("{}: samples dropped", c.name), c.dropped as f64, "")
                .target(Target::AtMost(0.0)),
        );
    }
    report
}
