//! `flexrec bench replay`: replay-to-`.rrd` speed as a multiple of real time with each
//! compression mode, the CPU per thread role, the one-core run and the scaling, and `play`'s
//! timing error against the recorded timing.

use crate::inspect::{InspectOptions, RerunTarget};
use crate::play::{self, PlayOptions};
use crate::rrd_sink::RrdCompression;
use crate::{Replay, ReplayError, ReplaySummary, Result, thread_cpu};
use flexrec_base::bench::{Figure, Report, Target, quantile};
use flexrec_base::cpu::process_cpu_s;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Target: replay to .rrd at least this many times faster than real time.
const REPLAY_TARGET_X: f64 = 5.0;
/// Target: 99th percentile of the play timing error, µs.
const PLAY_P99_TARGET_US: f64 = 1000.0;

/// Options of [`replay_bench`].
#[derive(Debug, Clone)]
pub struct ReplayBenchOptions {
    play_seconds: f64,
    work_dir: Option<PathBuf>,
}

impl Default for ReplayBenchOptions {
    fn default() -> Self {
        Self {
            play_seconds: 3.0,
            work_dir: None,
        }
    }
}

impl ReplayBenchOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Seconds of the file to play in the timing benchmark (from its start). Default: 3.
    pub fn play_seconds(mut self, s: f64) -> Self {
        self.play_seconds = s;
        self
    }
    /// Directory for the `.rrd` files. Default: a temporary directory, removed after.
    pub fn work_dir(mut self, dir: Option<PathBuf>) -> Self {
        self.work_dir = dir;
        self
    }
}

/// The replay every run of the bench makes: the default inspection plus the stiffness plugin.
fn replay_once(input: &Path, rrd: &Path, mode: RrdCompression) -> Result<ReplaySummary> {
    let stream = RerunTarget::Rrd {
        path: rrd.to_path_buf(),
        compression: mode,
        encode_threads: None,
    }
    .open("flexrec")?;
    Replay::new(input)
        .rerun(stream, InspectOptions::new())
        .plugin(crate::builtin_plugin("stiffness")?)
        .run(&mut |_| {})
}

/// Runs `flexrec bench replay` on the recording `input`.
pub fn replay_bench(input: &Path, opts: &ReplayBenchOptions) -> Result<Report> {
    let (work, remove) = match &opts.work_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("flexrec-bench-replay-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&work).map_err(|e| ReplayError::Io {
        path: work.clone(),
        source: e,
    })?;
    let result = bench(input, opts, &work);
    if remove {
        let _ = std::fs::remove_dir_all(&work);
    }
    result
}

fn bench(input: &Path, opts: &ReplayBenchOptions, work: &Path) -> Result<Report> {
    let io = |e: std::io::Error| ReplayError::Io {
        path: input.to_path_buf(),
        source: e,
    };
    let bytes = std::fs::metadata(input).map_err(io)?.len();
    // Every run reads the input from the page cache: read it once before the first.
    {
        use std::io::Read as _;
        let mut f = std::fs::File::open(input).map_err(io)?;
        let mut buf = vec![0u8; 8 << 20];
        while f.read(&mut buf).map_err(io)? > 0 {}
    }
    let rrd = work.join("bench.rrd");
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut report = Report::new("bench replay");
    let (mut session_s_default, mut default_wall_s) = (0.0, f64::NAN);
    for (mode, label) in [
        (RrdCompression::Auto, "--rrd-compression auto (default)"),
        (
            RrdCompression::Lz4,
            "--rrd-compression lz4 (every message, as the SDK's file sink)",
        ),
        (RrdCompression::Off, "--rrd-compression off"),
    ] {
        let _ = std::fs::remove_file(&rrd);
        let _ = thread_cpu::take_finished();
        let cpu_before = process_cpu_s();
        let main_before = thread_cpu::current_thread_cpu_s();
        let started = Instant::now();
        let summary = replay_once(input, &rrd, mode)?;
        let wall_s = started.elapsed().as_secs_f64();
        let main_s = thread_cpu::current_thread_cpu_s()
            .zip(main_before)
            .map(|(after, before)| after - before);
        let threads = thread_cpu::take_finished();
        let cpu_s = process_cpu_s()
            .zip(cpu_before)
            .map(|(after, before)| after - before);
        let session_s = summary.session_duration_s();
        let rrd_bytes = std::fs::metadata(&rrd).map(|m| m.len()).unwrap_or(0);
        let speed = session_s / wall_s;
        if mode == RrdCompression::Auto {
            session_s_default = session_s;
            default_wall_s = wall_s;
            report.section("input").text(format!(
                "{}, {:.1} MiB, {} messages, session {:.3} s, {cores} cores",
                input.display(),
                bytes as f64 / 1048576.0,
                summary.messages,
                session_s
            ));
        }
        let sec = report.section(format!("replay to .rrd, {label}"));
        let mut fig = Figure::new("speed", speed, "x real time").note(format!(
            "{wall_s:.3} s wall, {:.0} MiB/s in, .rrd {:.1} MiB",
            bytes as f64 / 1048576.0 / wall_s,
            rrd_bytes as f64 / 1048576.0
        ));
        if mode == RrdCompression::Auto {
            fig = fig.target(Target::AtLeast(REPLAY_TARGET_X));
        }
        sec.figure(fig);
        sec.figure(
            Figure::maybe(
                "CPU per session second",
                cpu_s.map(|c| c / session_s),
                "s",
                "no /proc CPU time on this system",
            )
            .note(match cpu_s {
                Some(c) => format!("{c:.2} s CPU, {:.2} of {cores} cores busy", c / wall_s),
                None => String::new(),
            }),
        );
        if let (Some(total), Some(main_s)) = (cpu_s, main_s) {
            // Per thread role: pools summed; the busiest single thread bounds the speed on any
            // number of cores.
            let mut roles: Vec<(String, usize, f64, f64)> =
                vec![("main".into(), 1, main_s, main_s)];
            for (name, s) in &threads {
                let role = name
                    .trim_end_matches(|c: char| c.is_ascii_digit())
                    .trim_end_matches('-');
                match roles.iter_mut().find(|r| r.0 == role) {
                    Some(r) => {
                        r.1 += 1;
                        r.2 += s;
                        r.3 = r.3.max(*s);
                    }
                    None => roles.push((role.to_string(), 1, *s, *s)),
                }
            }
            let tracked: f64 = roles.iter().map(|r| r.2).sum();
            let listed: Vec<String> = roles
                .iter()
                .map(|(role, n, sum, _)| {
                    if *n > 1 {
                        format!("{role} x{n} {sum:.2}")
                    } else {
                        format!("{role} {sum:.2}")
                    }
                })
                .collect();
            sec.text(format!(
                "threads, CPU s: {}, other (rerun's batcher, exited helpers) {:.2}",
                listed.join(", "),
                (total - tracked).max(0.0)
            ));
            if let Some((role, _, _, max)) = roles
                .iter()
                .filter(|r| r.1 == 1)
                .max_by(|a, b| a.3.total_cmp(&b.3))
            {
                sec.text(format!(
                    "busiest single thread: {role} {max:.2} s, so at most {:.1}x on any number of cores",
                    session_s / max.max(1e-3)
                ));
            }
            if mode == RrdCompression::Auto {
                // What the target needs of this machine: the CPU time spread over every core.
                sec.text(format!(
                    "{REPLAY_TARGET_X}x needs {:.1} cores fully busy at this CPU cost per session second",
                    REPLAY_TARGET_X * total / session_s
                ));
            }
        }
    }

    // Scaling: the default run again on one core (the replay's threads inherit the affinity of
    // the thread that starts them).
    if cores >= 2 {
        let _ = std::fs::remove_file(&rrd);
        let pinned = std::thread::Builder::new()
            .name("bench-one-core".into())
            .spawn({
                let (input, rrd) = (input.to_path_buf(), rrd.clone());
                move || -> Option<Result<f64>> {
                    let core = core_affinity::get_core_ids()?.into_iter().next()?;
                    if !core_affinity::set_for_current(core) {
                        return None;
                    }
                    let started = Instant::now();
                    Some(
                        replay_once(&input, &rrd, RrdCompression::Auto)
                            .map(|_| started.elapsed().as_secs_f64()),
                    )
                }
            })
            .map_err(|e| ReplayError::Io {
                path: rrd.clone(),
                source: e,
            })?
            .join()
            .ok()
            .flatten()
            .transpose()?;
        let sec = report.section("the default run on one core");
        sec.figure(Figure::maybe(
            "speed",
            pinned.map(|s| session_s_default / s),
            "x real time",
            "could not pin to one core",
        ));
        if let Some(s) = pinned {
            sec.text(format!(
                "{s:.3} s wall; {cores} cores make it {:.2}x faster",
                s / default_wall_s
            ));
        }
    }

    // Play timing.
    let domain = format!("flexrec_bench_play_{}", std::process::id());
    let end = first_log_time(input)? + (opts.play_seconds.max(0.0) * 1e9) as u64;
    let options = PlayOptions::new().end_ns(end);
    let stop = AtomicBool::new(false);
    let played = play::play(input, &domain, &options, &stop, &mut |_, _| {})?;
    let p50 = played.timing_error_quantile_us(0.5);
    let max = played.timing_error_quantile_us(1.0);
    report
        .section(format!(
            "play onto the bus ({} samples, first {} s, rate 1)",
            played.published, opts.play_seconds
        ))
        .figure(
            Figure::maybe(
                "timing error |actual - recorded| p99",
                played.timing_error_quantile_us(0.99),
                "us",
                "nothing played",
            )
            .target(Target::AtMost(PLAY_P99_TARGET_US))
            .note(format!(
                "p50 {:.0} us, max {:.0} us",
                p50.unwrap_or(f64::NAN),
                max.unwrap_or(f64::NAN)
            )),
        );
    Ok(report)
}

fn first_log_time(path: &Path) -> Result<u64> {
    let reader = flexrec_schemas::mcap_io::McapReader::open(path)?;
    match reader
        .messages(flexrec_schemas::mcap_io::ReadFilter::new())?
        .next()
    {
        Some(m) => Ok(m?.log_time_ns),
        None => Err(ReplayError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other("no messages"),
        }),
    }
}

/// Target of `flexrec bench speed`: CPU seconds of a replay to `.rrd` (the default output, every
/// cloud coloured) per second of session.
pub const REPLAY_CPU_PER_SESSION_S_TARGET: f64 = 0.5;
/// Target: the replay's wall time at least this many times shorter than `rerun mcap convert`'s
/// on the same file.
pub const REPLAY_VS_RERUN_CONVERT_TARGET_X: f64 = 2.0;
/// Target: the `.rrd` at most this many times the input's size.
pub const RRD_TO_INPUT_TARGET: f64 = 1.0;

/// What `rerun mcap convert` took on the same file.
#[derive(Debug, Clone, PartialEq)]
pub struct RerunConvert {
    /// Wall time, s.
    pub wall_s: f64,
    /// CPU time of the process, s (`None` without `/proc`).
    pub cpu_s: Option<f64>,
    /// Size of its `.rrd`, bytes.
    pub rrd_bytes: u64,
}

/// The replay rows of `flexrec bench speed`: replays of a recording to `.rrd` with the default
/// output, each followed by `rerun mcap convert` of the same file, and their medians (on a
/// shared 2-core VM one replay's CPU time varied by a third from run to run).
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySpeed {
    /// The recording.
    pub input: PathBuf,
    /// Its size, bytes.
    pub input_bytes: u64,
    /// Session duration the replay refers to, s ([`ReplaySummary::session_duration_s`]).
    pub session_s: f64,
    /// Median wall time of the replays, s.
    pub wall_s: f64,
    /// Median CPU time of the replays, s (`None` without `/proc`).
    pub cpu_s: Option<f64>,
    /// Each replay's wall and CPU time, s, in the order run.
    pub runs: Vec<(f64, Option<f64>)>,
    /// Size of its `.rrd`, bytes.
    pub rrd_bytes: u64,
    /// Clouds logged and, of those, coloured.
    pub clouds: (u64, u64),
    /// `rerun mcap convert` (median wall and CPU time of its runs), or why it was not run.
    pub rerun: std::result::Result<RerunConvert, String>,
    /// Each `rerun mcap convert` run's wall and CPU time, s.
    pub rerun_runs: Vec<(f64, Option<f64>)>,
}

/// The `rerun` executable: on `PATH`, else in the virtualenv `.ci/setup` creates
/// (`$FLEXREC_VENV`, default `/var/tmp/flexrec-venv`); see [`crate::inspect::find_rerun_with`].
pub fn rerun_cli() -> Option<PathBuf> {
    crate::inspect::find_rerun_with(&|name| std::env::var_os(name)).ok()
}

/// Measures the replay rows on `input` (see [`ReplaySpeed`]) in `runs` (at least 1) alternating
/// passes of a replay and `rerun mcap convert`, writing the `.rrd` files into `work` (removed
/// after); `rerun` is the rerun CLI (`None`: that row is skipped with a note).
pub fn replay_speed(
    input: &Path,
    rerun: Option<&Path>,
    work: &Path,
    runs: usize,
) -> Result<ReplaySpeed> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| ReplayError::Io { path, source: e }
    };
    std::fs::create_dir_all(work).map_err(io(work))?;
    let input_bytes = std::fs::metadata(input).map_err(io(input))?.len();
    // Both read the input from the page cache: read it once before.
    {
        use std::io::Read as _;
        let mut f = std::fs::File::open(input).map_err(io(input))?;
        let mut buf = vec![0u8; 8 << 20];
        while f.read(&mut buf).map_err(io(input))? > 0 {}
    }
    let rrd = work.join("bench-speed-replay.rrd");
    let (mut replays, mut converts) = (Vec::new(), Vec::new());
    let (mut rrd_bytes, mut clouds, mut session_s) = (0, (0, 0), 0.0);
    let mut rerun_failed = None;
    for _ in 0..runs.max(1) {
        let _ = std::fs::remove_file(&rrd);
        let cpu_before = process_cpu_s();
        let started = Instant::now();
        let stream = RerunTarget::Rrd {
            path: rrd.clone(),
            compression: RrdCompression::Auto,
            encode_threads: None,
        }
        .open("flexrec")?;
        let summary = Replay::new(input)
            .rerun(stream, InspectOptions::new())
            .run(&mut |_| {})?;
        let wall_s = started.elapsed().as_secs_f64();
        let cpu_s = process_cpu_s()
            .zip(cpu_before)
            .map(|(after, before)| after - before);
        replays.push((wall_s, cpu_s));
        rrd_bytes = std::fs::metadata(&rrd).map_err(io(&rrd))?.len();
        let _ = std::fs::remove_file(&rrd);
        clouds = summary
            .inspect
            .as_ref()
            .map_or((0, 0), |s| (s.point_clouds, s.colored_point_clouds));
        session_s = summary.session_duration_s();
        if let (Some(exe), None) = (rerun, &rerun_failed) {
            match rerun_convert(exe, input, work) {
                Ok(r) => converts.push(r),
                Err(why) => rerun_failed = Some(why),
            }
        }
    }
    let rerun = match (rerun, rerun_failed) {
        (None, _) => Err(
            "the rerun CLI is not installed (`pip install rerun-sdk==0.36.3`, or `bash .ci/setup`)"
                .to_string(),
        ),
        (Some(_), Some(why)) => Err(why),
        (Some(_), None) => Ok(RerunConvert {
            wall_s: quantile(&converts.iter().map(|r| r.wall_s).collect::<Vec<_>>(), 0.5)
                .unwrap_or(0.0),
            cpu_s: quantile(
                &converts.iter().filter_map(|r| r.cpu_s).collect::<Vec<_>>(),
                0.5,
            ),
            rrd_bytes: converts.last().map_or(0, |r| r.rrd_bytes),
        }),
    };
    Ok(ReplaySpeed {
        input: input.to_path_buf(),
        input_bytes,
        session_s,
        wall_s: quantile(&replays.iter().map(|r| r.0).collect::<Vec<_>>(), 0.5).unwrap_or(0.0),
        cpu_s: quantile(&replays.iter().filter_map(|r| r.1).collect::<Vec<_>>(), 0.5),
        runs: replays,
        rrd_bytes,
        clouds,
        rerun,
        rerun_runs: converts.iter().map(|r| (r.wall_s, r.cpu_s)).collect(),
    })
}

/// One `rerun mcap convert` of `input` into `work` (its output removed after).
fn rerun_convert(
    exe: &Path,
    input: &Path,
    work: &Path,
) -> std::result::Result<RerunConvert, String> {
    let out = work.join("bench-speed-rerun.rrd");
    let children_before = flexrec_base::cpu::children_cpu_s();
    let started = Instant::now();
    let status = std::process::Command::new(exe)
        .args(["mcap", "convert"])
        .arg(input)
        .arg("-o")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status();
    let wall_s = started.elapsed().as_secs_f64();
    let cpu_s = flexrec_base::cpu::children_cpu_s()
        .zip(children_before)
        .map(|(after, before)| after - before);
    let result = match status {
        Ok(s) if s.success() => std::fs::metadata(&out)
            .map(|m| RerunConvert {
                wall_s,
                cpu_s,
                rrd_bytes: m.len(),
            })
            .map_err(|e| format!("{} wrote no {}: {e}", exe.display(), out.display())),
        Ok(s) => Err(format!("`{} mcap convert` failed ({s})", exe.display())),
        Err(e) => Err(format!("could not run {}: {e}", exe.display())),
    };
    let _ = std::fs::remove_file(&out);
    result
}

impl ReplaySpeed {
    /// Adds the replay rows (a table and the figures with their targets) to `report`.
    pub fn add_to(&self, report: &mut Report) {
        const MIB: f64 = 1048576.0;
        let sec = report.section(format!(
            "replay of the default rig's recording to .rrd (default output: {} of {} clouds coloured), against `rerun mcap convert` of the same file",
            self.clouds.1, self.clouds.0
        ));
        sec.text(format!(
            "{:<24} {:>8} {:>8} {:>14} {:>10}",
            "", "wall s", "CPU s", "CPU s/session s", ".rrd MiB"
        ));
        let cpu = |c: Option<f64>| c.map_or("-".to_string(), |c| format!("{c:.2}"));
        let per_s =
            |c: Option<f64>| c.map_or("-".to_string(), |c| format!("{:.3}", c / self.session_s));
        sec.text(format!(
            "{:<24} {:>8.2} {:>8} {:>14} {:>10.1}",
            format!(
                "flexrec replay --rrd{}",
                if self.runs.len() > 1 { " *" } else { "" }
            ),
            self.wall_s,
            cpu(self.cpu_s),
            per_s(self.cpu_s),
            self.rrd_bytes as f64 / MIB
        ));
        match &self.rerun {
            Ok(r) => sec.text(format!(
                "{:<24} {:>8.2} {:>8} {:>14} {:>10.1}",
                format!(
                    "rerun mcap convert{}",
                    if self.rerun_runs.len() > 1 { " *" } else { "" }
                ),
                r.wall_s,
                cpu(r.cpu_s),
                per_s(r.cpu_s),
                r.rrd_bytes as f64 / MIB
            )),
            Err(why) => sec.text(format!("rerun mcap convert: skipped, {why}")),
        };
        let each = |runs: &[(f64, Option<f64>)]| {
            runs.iter()
                .map(|(w, c)| format!("{w:.2}/{}", cpu(*c)))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if self.runs.len() > 1 {
            sec.text(format!(
                "  * medians of {} alternating runs (wall s/CPU s each): replay {}{}",
                self.runs.len(),
                each(&self.runs),
                if self.rerun_runs.is_empty() {
                    String::new()
                } else {
                    format!("; rerun mcap convert {}", each(&self.rerun_runs))
                }
            ));
        }
        sec.text(format!(
            "input {} ({:.1} MiB, session {:.2} s)",
            self.input.display(),
            self.input_bytes as f64 / MIB,
            self.session_s
        ));
        sec.figure(
            Figure::maybe(
                "replay CPU per session second",
                self.cpu_s.map(|c| c / self.session_s),
                "s",
                "no /proc CPU time on this system",
            )
            .target(Target::AtMost(REPLAY_CPU_PER_SESSION_S_TARGET)),
        )
        .figure(
            Figure::maybe(
                "replay speed against rerun mcap convert (wall)",
                self.rerun.as_ref().ok().map(|r| r.wall_s / self.wall_s),
                "x",
                self.rerun.as_ref().err().map_or("", String::as_str),
            )
            .target(Target::AtLeast(REPLAY_VS_RERUN_CONVERT_TARGET_X)),
        )
        .figure(
            Figure::new(
                ".rrd size / input size",
                self.rrd_bytes as f64 / self.input_bytes.max(1) as f64,
                "",
            )
            .target(Target::AtMost(RRD_TO_INPUT_TARGET)),
        );
    }
}
