//! `flexrec bench`: benchmarks that print their speed and accuracy targets as measured ratios.
//! Each benchmark lives in the crate it measures and returns a report; this module parses the
//! options, draws progress, prints the report and exits non-zero when a target is missed.

use anyhow::Context;
use flexrec_base::bench::Report;
use flexrec_recorder::bench::{FeedMode, FeederLauncher};
use flexrec_recorder::launcher::RunningDevice;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// Arguments of `flexrec bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Debug, clap::Subcommand)]
enum BenchCommand {
    /// LTC decoder accuracy and throughput against libltc, and clock-mapping error.
    Ltc(LtcArgs),
    /// Offline Kinect alignment from the sync screen: error vs ground truth, frame-level baseline.
    Align(AlignArgs),
    /// Capture path: writer CPU share, drops and latency in real time; bus ingest against an in-process writer.
    Record(RecordArgs),
    /// Kill anywhere: SIGKILL a session or one of its devices at seeded random instants of its
    /// streaming (drawn from the devices' first published sample on),
    /// recover, check the file against what the devices published, and that nothing is left.
    Crash(CrashArgs),
    /// Render rate of every simulated camera against the 30 Hz it needs, and where each
    /// camera's time goes.
    Sim(SimArgs),
    /// Real-time factor and drops of a simulated session of the default rig and of
    /// recorder/configs/small.toml, paced to wall-clock time as `flexrec session` records them.
    Speed(SpeedArgs),
    /// The Kinect PC's streams through the zenoh hop (another network namespace, a veth
    /// link shaped by tc, plain TCP chosen as with --insecure) against the same streams over
    /// iceoryx2 on one host: throughput and publish-to-written latency as ratios. Needs root
    /// and iproute2.
    Link(LinkArgs),
    /// Replay-to-.rrd speed (multiple of real time) and `play` timing error.
    Replay(ReplayArgs),
    /// What a connected live client (`--live`) costs a session of the default rig: CPU,
    /// publish-to-written p50/p99 and drops, with and without, alternating.
    Live(LiveBenchArgs),
    /// The paper's mesh metrics: frames per second on one core against the 30 fps they score.
    Eval(EvalBenchArgs),
    /// Reconstruction models: inference rate on 1 and 2 cores, accuracy on held-out sequences
    /// and unseen objects against the template baseline, the paper's table beside it.
    Recon(ReconBenchArgs),
}

/// Arguments of `flexrec bench eval`.
#[derive(Debug, clap::Args)]
struct EvalBenchArgs {
    /// Timed passes over the frames (the best is reported).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
}

/// Arguments of `flexrec bench recon`.
#[derive(Debug, clap::Args)]
struct ReconBenchArgs {
    /// An exported dataset whose test part the models are scored on (`flexrec dataset make
    /// --split object`, as the shipped models were trained).
    #[arg(long)]
    data: PathBuf,
    /// Directory of the models (`<kind>.safetensors`) [default: the shipped models].
    #[arg(long)]
    models: Option<PathBuf>,
    /// Frames scored per set at most (spread evenly over it).
    #[arg(long, default_value_t = 400)]
    max_frames: usize,
    /// Draw the share of the J and CD_UL1 gaps each model closes, per object, as a bar chart
    /// into this PNG.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
}

/// Arguments of `flexrec bench ltc`.
#[derive(Debug, clap::Args)]
struct LtcArgs {
    /// Seconds of audio per accuracy case.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Sample rate of the accuracy cases, Hz.
    #[arg(long, default_value_t = 48_000)]
    rate: u32,
    /// Length of the simulated session for the clock mapping, s.
    #[arg(long, default_value_t = 600.0)]
    session_s: f64,
    /// Directory to build the libltc harness in [default: a fresh directory under the system
    /// temporary directory, removed afterwards].
    #[arg(long)]
    work_dir: Option<PathBuf>,
}

/// Arguments of `flexrec bench align`.
#[derive(Debug, clap::Args)]
struct AlignArgs {
    /// Number of random sessions.
    #[arg(long, default_value_t = 16)]
    sessions: usize,
    /// Seconds of each session rendered (a poke sequence lasts 5-6 s; the drift needs a span:
    /// against a free-running display its error falls as 1/span, 0.5 ppm at 12 s, 0.2 at 24 s).
    #[arg(long, default_value_t = 24.0)]
    seconds: f64,
    /// Share of frames whose screen is occluded or unreadable.
    #[arg(long, default_value_t = 0.3)]
    occluded_share: f64,
    /// Share of decoded frames given a wrong value (misreads).
    #[arg(long, default_value_t = 0.02)]
    misread_share: f64,
    /// Seed of the random sessions.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Object of the sessions.
    #[arg(long, default_value = "sponge")]
    object: String,
    /// Refresh rates the sessions' sync displays are drawn from, Hz (each display's clock
    /// error is drawn within +-100 ppm).
    #[arg(long, value_delimiter = ',', default_values_t = flexrec_recorder::bench::align::REFRESH_RATES_HZ)]
    refresh_hz: Vec<u32>,
    /// How each session's display refresh phase is drawn; every session runs in each case
    /// given: `random` (uniform over the period) and `worst` (the marker row changes as far from
    /// every camera's exposure as the cameras' phases allow: at 60 Hz no exposure spans a change
    /// of the row).
    #[arg(long, value_delimiter = ',', default_values_t = [AlignPhase::Random, AlignPhase::Worst])]
    phase: Vec<AlignPhase>,
}

/// A `flexrec bench align --phase` case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum AlignPhase {
    /// Uniform over the refresh period.
    Random,
    /// Farthest from every camera's exposure.
    Worst,
}

impl std::fmt::Display for AlignPhase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            AlignPhase::Random => "random",
            AlignPhase::Worst => "worst",
        })
    }
}

/// Arguments of `flexrec bench record`.
#[derive(Debug, clap::Args)]
struct RecordArgs {
    /// Seconds of real-time feeding for (a).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Passes over the payloads for (b).
    #[arg(long, default_value_t = 3)]
    loops: u32,
    /// A recorded session to take the payloads from [default: record a 2 s session first].
    #[arg(long)]
    source: Option<PathBuf>,
    /// Directory for the bench's files [default: a temporary directory].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Internal: run as the feeder process on this bus domain.
    #[arg(long, hide = true)]
    feeder_domain: Option<String>,
    /// Internal: the feeder runs as fast as possible.
    #[arg(long, hide = true)]
    feeder_fast: bool,
}

/// Arguments of `flexrec bench crash`.
#[derive(Debug, clap::Args)]
struct CrashArgs {
    /// Kill points.
    #[arg(long, default_value_t = 200)]
    kills: usize,
    /// Seed of the kill targets and instants.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Lab time of each session, seconds.
    #[arg(long, default_value_t = 4.0)]
    duration: f64,
    /// Work directory [default: a fresh directory under the system temporary directory; a
    /// kill point's files are removed once it passed].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Keep every kill point's files (the killed and the recovered recording, the devices'
    /// published logs).
    #[arg(long)]
    keep: bool,
    /// Also write the kill points and the verdict as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// Arguments of `flexrec bench sim`.
#[derive(Debug, clap::Args)]
struct SimArgs {
    /// Object to render [default: the default session's].
    #[arg(long, default_value = "sponge")]
    object: String,
    /// Frames per camera, spread over a poke sequence.
    #[arg(long, default_value_t = 90)]
    frames: usize,
}

/// Arguments of `flexrec bench live`.
#[derive(Debug, clap::Args)]
struct LiveBenchArgs {
    /// Sessions of each kind (without a live view, with a client watching), alternating
    /// (A B B A ...).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=10))]
    runs: u32,
    /// Sequences per session (one poke of the default object is about 6 s of lab time).
    #[arg(long, default_value_t = 1)]
    sequences: u32,
    /// Directory for the recordings, each removed once measured [default: a temporary
    /// directory].
    #[arg(long)]
    dir: Option<PathBuf>,
}

/// Arguments of `flexrec bench speed`.
#[derive(Debug, clap::Args)]
struct SpeedArgs {
    /// Sequences per session (one poke of the default object is about 6 s of lab time and,
    /// with the default rig, 1.4 GB).
    #[arg(long, default_value_t = 1)]
    sequences: u32,
    /// Replays of the default rig's recording (each followed by `rerun mcap convert`); the
    /// replay rows are their medians, each run is printed.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=20))]
    replay_runs: u32,
    /// Directory for the recordings, each removed once measured [default: a temporary
    /// directory].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Another flexrec executable (e.g. a build of the main branch) to compare with: the
    /// default rig's `flexrec session` is run by this executable and by BINARY in turn (as
    /// child processes, alternating A B B A ...), and the bench prints each one's CPU-seconds
    /// per lab-second and their ratio.
    #[arg(long, value_name = "BINARY")]
    baseline: Option<PathBuf>,
    /// Sessions each executable runs in the comparison with --baseline.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=10))]
    baseline_runs: u32,
}

/// One `flexrec session` run as a child process by one executable.
#[derive(Debug, Clone)]
struct ChildSession {
    /// Lab time recorded, s (from the session's closing line).
    lab_s: f64,
    /// Streaming wall time, s (the same line).
    wall_s: f64,
    /// Samples dropped (the same line).
    dropped: u64,
    /// CPU seconds of the session's process and its device processes (user and system).
    cpu_s: f64,
}

/// Reads `real time: F x (L s of lab time recorded in W s), D dropped` from a session's output.
fn parse_realtime_line(output: &str) -> Option<(f64, f64, u64)> {
    let line = output
        .lines()
        .rev()
        .find(|l| l.starts_with("real time: "))?;
    let lab = line.split_once('(')?.1.split_once(" s of lab time")?.0;
    let wall = line.split_once("recorded in ")?.1.split_once(" s)")?.0;
    let dropped = line.split_once("), ")?.1.split_once(" dropped")?.0;
    Some((lab.parse().ok()?, wall.parse().ok()?, dropped.parse().ok()?))
}

/// Runs `exe session --sequences N --out FILE` as a child process and measures it.
fn child_session(exe: &Path, sequences: u32, out: &Path) -> anyhow::Result<ChildSession> {
    let cpu_before = flexrec_base::cpu::children_cpu_s()
        .context("bench speed --baseline: no CPU time of child processes on this system")?;
    let output = std::process::Command::new(exe)
        .arg("session")
        .arg("--sequences")
        .arg(sequences.to_string())
        .arg("--out")
        .arg(out)
        .stdin(std::process::Stdio::null())
        .output()
        .with_context(|| format!("starting {}", exe.display()))?;
    let cpu_s = flexrec_base::cpu::children_cpu_s().unwrap_or(cpu_before) - cpu_before;
    let _ = std::fs::remove_file(out);
    let text = String::from_utf8_lossy(&output.stdout);
    if !output.status.success() {
        let err = String::from_utf8_lossy(&output.stderr);
        let tail: Vec<&str> = err.lines().rev().take(5).collect();
        anyhow::bail!(
            "{} session failed ({}): {}",
            exe.display(),
            output.status,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        );
    }
    let (lab_s, wall_s, dropped) = parse_realtime_line(&text).with_context(|| {
        format!(
            "{} session printed no `real time: ... s of lab time recorded in ... s, ... dropped` line",
            exe.display()
        )
    })?;
    Ok(ChildSession {
        lab_s,
        wall_s,
        dropped,
        cpu_s,
    })
}

/// The comparison of `flexrec bench speed --baseline`: `runs` sessions of the default rig by
/// this executable and by `baseline`, alternating (A B B A A B ...), added to `report`.
fn baseline_comparison(
    report: &mut Report,
    baseline: &Path,
    runs: u32,
    sequences: u32,
    dir: &Path,
) -> anyhow::Result<()> {
    use flexrec_base::bench::{Figure, Target};
    let this = std::env::current_exe().context("finding this executable")?;
    if !baseline.is_file() {
        anyhow::bail!(
            "bench speed --baseline {}: no such file",
            baseline.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut results: [Vec<ChildSession>; 2] = [Vec::new(), Vec::new()];
    for k in 0..2 * runs as usize {
        // A B B A A B ...: each executable as often first as second in a pair.
        let which = (k + k / 2) % 2;
        let exe = if which == 0 { &this } else { baseline };
        println!(
            "bench speed: default rig by {} ({} of {}) ...",
            exe.display(),
            results[which].len() + 1,
            runs
        );
        let out = dir.join(format!("baseline-{k}.mcap"));
        results[which].push(child_session(exe, sequences, &out)?);
    }
    let sec = report.section(format!(
        "CPU per lab second of the default rig, {sequences} sequence(s), this build against {} (child processes, alternating)",
        baseline.display()
    ));
    sec.text(format!(
        "{:<10} {:>4} {:>8} {:>8} {:>8} {:>8} {:>8} {:>14}",
        "build", "run", "lab s", "wall s", "x real", "dropped", "CPU s", "CPU-s / lab-s"
    ));
    let per_lab = |c: &ChildSession| c.cpu_s / c.lab_s.max(1e-9);
    for (which, name) in [(0, "this"), (1, "baseline")] {
        for (i, c) in results[which].iter().enumerate() {
            sec.text(format!(
                "{:<10} {:>4} {:>8.1} {:>8.1} {:>8.2} {:>8} {:>8.2} {:>14.3}",
                name,
                i + 1,
                c.lab_s,
                c.wall_s,
                c.lab_s / c.wall_s.max(1e-9),
                c.dropped,
                c.cpu_s,
                per_lab(c)
            ));
        }
    }
    let median = |which: usize| {
        let v: Vec<f64> = results[which].iter().map(per_lab).collect();
        flexrec_base::bench::quantile(&v, 0.5)
    };
    let (ours, theirs) = (median(0), median(1));
    sec.figure(Figure::maybe(
        "default rig: CPU-s per lab-s, this build (median)",
        ours,
        "CPU-s / lab-s",
        "no session ran",
    ))
    .figure(Figure::maybe(
        "default rig: CPU-s per lab-s, baseline (median)",
        theirs,
        "CPU-s / lab-s",
        "no session ran",
    ))
    .figure(
        Figure::maybe(
            "default rig: CPU per lab second, this build / baseline",
            ours.zip(theirs).map(|(a, b)| a / b.max(1e-12)),
            "",
            "no session ran",
        )
        .target(Target::AtMost(0.67)),
    );
    Ok(())
}

/// Arguments of `flexrec bench link`.
#[derive(Debug, clap::Args)]
struct LinkArgs {
    /// Lab time each of the four sessions without a cut records, s.
    #[arg(long, default_value_t = 4.0)]
    lab_s: f64,
    /// The link's speed, as `tc` takes it (e.g. 1gbit, 100mbit).
    #[arg(long, default_value = "1gbit")]
    rate: String,
    /// Directory for the recordings, each removed once measured [default: a temporary
    /// directory].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Internal: run the recorder's side, inside its namespace, the remote host's namespace
    /// being this one.
    #[arg(long, hide = true, requires = "listen")]
    host_netns: Option<String>,
    /// Internal: the link endpoint of the recorder's side.
    #[arg(long, hide = true)]
    listen: Option<String>,
    /// Also record a paced session whose link goes down for this long, two seconds into
    /// streaming (0: no such case), s.
    #[arg(long, default_value_t = 3.0)]
    cut_s: f64,
    /// Internal: the recorder's end of the link, which the cut case takes down.
    #[arg(long, hide = true)]
    cut_link: Option<String>,
}

/// `flexrec bench link`: sets up the two hosts and runs the recorder's side in its namespace
/// (this executable again), which starts the remote host's `flexrec host` in the other.
fn link_bench(a: &LinkArgs) -> anyhow::Result<Report> {
    let exe = std::env::current_exe().context("locating the flexrec executable")?;
    let dir = a
        .dir
        .clone()
        .unwrap_or_else(|| flexrec_recorder::bench::link::scratch_dir(&std::env::temp_dir()));
    if let (Some(ns), Some(listen)) = (&a.host_netns, &a.listen) {
        let mut opts = flexrec_recorder::bench::link::LinkBenchOptions::new(&dir, listen)
            .lab_s(a.lab_s)
            .link(format!("{} (tc)", a.rate));
        if let Some(interface) = a.cut_link.as_ref().filter(|_| a.cut_s > 0.0) {
            opts = opts.cut(interface, std::time::Duration::from_secs_f64(a.cut_s));
        }
        let child: std::cell::RefCell<Option<std::process::Child>> = Default::default();
        let report = flexrec_recorder::bench::link::link_bench(
            &opts,
            &crate::capture::ExeLauncher::current()?,
            &mut |endpoint| {
                let c = std::process::Command::new("ip")
                    .args(["netns", "exec", ns])
                    .arg(&exe)
                    .args(["--log", "warn", "host", "kinect-pc", "--insecure"])
                    .args(["--connect", endpoint])
                    .args(["--wait-s", "60"])
                    .stdout(std::process::Stdio::null())
                    .spawn()
                    .map_err(|e| flexrec_recorder::RecorderError::Device {
                        device: "kinect-pc".into(),
                        reason: format!("starting flexrec host in namespace {ns}: {e}"),
                    })?;
                *child.borrow_mut() = Some(c);
                Ok(())
            },
            &mut || {
                if let Some(mut c) = child.borrow_mut().take() {
                    let _ = c.wait();
                }
                Ok(())
            },
            &mut |case| println!("bench link: recording the Kinect PC, {case} ..."),
        );
        let _ = std::fs::remove_dir_all(&dir);
        return Ok(report?);
    }
    let hosts = flexrec_link::netns::TwoHosts::new();
    hosts.shape(0, &a.rate);
    hosts.shape(1, &a.rate);
    println!(
        "bench link: recorder in namespace {}, Kinect PC in {}, a veth link shaped to {}",
        hosts.names[0], hosts.names[1], a.rate
    );
    let status = hosts
        .command(0, &exe)
        .args([
            "bench",
            "link",
            "--lab-s",
            &a.lab_s.to_string(),
            "--rate",
            &a.rate,
            "--cut-s",
            &a.cut_s.to_string(),
            "--cut-link",
            &hosts.links[0],
        ])
        .arg("--dir")
        .arg(&dir)
        .args(["--host-netns", &hosts.names[1]])
        .args(["--listen", &format!("tcp/{}:7447", hosts.addrs[0])])
        .status()
        .context("running the recorder's side of the bench")?;
    drop(hosts);
    std::process::exit(status.code().unwrap_or(1));
}

/// Arguments of `flexrec bench replay`.
#[derive(Debug, clap::Args)]
struct ReplayArgs {
    /// Recording to replay [default: record a 3 s simulated session into a temporary directory].
    #[arg(long)]
    input: Option<PathBuf>,
    /// Seconds of the session to record when no input is given.
    #[arg(long, default_value_t = 3.0)]
    duration: f64,
    /// Seconds of the file to play in the timing benchmark (from its start).
    #[arg(long, default_value_t = 3.0)]
    play_seconds: f64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let report = match args.command {
        BenchCommand::Ltc(a) => {
            let bar = fraction_bar();
            let r = flexrec_sync::bench::ltc_bench(
                &flexrec_sync::bench::LtcBenchOptions::new()
                    .seconds(a.seconds)
                    .sample_rate(a.rate)
                    .session_s(a.session_s)
                    .work_dir(a.work_dir),
                &mut |stage, f| {
                    bar.set_message(stage.to_string());
                    bar.set_position((f * 1000.0) as u64);
                },
            );
            bar.finish_and_clear();
            r?
        }
        BenchCommand::Align(a) => {
            let bar = ProgressBar::new((a.sessions * a.phase.len().max(1)) as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "bench align [{bar:30}] {pos}/{len} session runs, {elapsed}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let r = flexrec_recorder::bench::align::align_bench(
                &flexrec_recorder::bench::align::AlignBenchOptions::new()
                    .sessions(a.sessions)
                    .seconds(a.seconds)
                    .occluded_share(a.occluded_share)
                    .misread_share(a.misread_share)
                    .seed(a.seed)
                    .object(a.object)
                    .refresh_rates_hz(a.refresh_hz)
                    .phases(
                        a.phase
                            .iter()
                            .map(|p| match p {
                                AlignPhase::Random => {
                                    flexrec_recorder::bench::align::PhaseCase::Random
                                }
                                AlignPhase::Worst => {
                                    flexrec_recorder::bench::align::PhaseCase::Worst
                                }
                            })
                            .collect(),
                    ),
                // Each session's line is in the report; the bar only counts.
                &mut |done, _, _| bar.set_position(done as u64),
            );
            bar.finish_and_clear();
            r?
        }
        BenchCommand::Record(a) => {
            if let Some(domain) = &a.feeder_domain {
                return feeder(&a, domain);
            }
            println!("bench record: recording, feeding and writing (takes about a minute) ...");
            flexrec_recorder::bench::record_bench(
                &flexrec_recorder::bench::RecordBenchOptions::new()
                    .seconds(a.seconds)
                    .loops(a.loops)
                    .source(a.source)
                    .dir(a.dir),
                &crate::capture::ExeLauncher::current()?,
                &ExeFeeder::current(a.seconds, a.loops)?,
            )?
        }
        BenchCommand::Crash(a) => {
            let dir = a.dir.clone().unwrap_or_else(|| {
                std::env::temp_dir().join(format!("flexrec-bench-crash-{}", std::process::id()))
            });
            let exe = std::env::current_exe().context("locating the flexrec executable")?;
            let options = flexrec_recorder::bench::crash::CrashOptions::new(exe, &dir)
                .kills(a.kills)
                .seed(a.seed)
                .duration_s(a.duration)
                .keep(a.keep);
            let bar = ProgressBar::new(a.kills as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "bench crash [{bar:30}] {pos}/{len} kill points, {elapsed} (eta {eta}) {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let mut failed = 0;
            let r = flexrec_recorder::bench::crash::crash_bench(&options, &mut |p| {
                if !p.passed() {
                    failed += 1;
                }
                bar.set_message(format!("{failed} failed"));
                bar.inc(1);
            });
            bar.finish_and_clear();
            let (report, points) = r?;
            if let Some(path) = &a.json {
                let verdict: Vec<serde_json::Value> = report
                    .figures()
                    .map(|f| serde_json::json!({"name": f.name, "value": f.value, "unit": f.unit}))
                    .collect();
                let json = serde_json::json!({"kill_points": points, "verdict": verdict});
                std::fs::write(path, format!("{json:#}\n"))
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            if a.dir.is_none() && !a.keep && points.iter().all(|p| p.passed()) {
                let _ = std::fs::remove_dir_all(&dir);
            }
            report
        }
        BenchCommand::Sim(a) => {
            println!(
                "rendering {} frames per camera of a {} poke on one core ...",
                a.frames, a.object
            );
            flexrec_recorder::sim::bench::sim_bench(&a.object, a.frames)?
        }
        BenchCommand::Speed(a) => {
            let options = flexrec_recorder::bench::speed::SpeedOptions::new()
                .sequences(a.sequences)
                .dir(a.dir.clone());
            // The replay rows: the default rig's recording replayed to .rrd and converted by
            // `rerun mcap convert`, before the file is removed.
            let rerun = flexrec_replay::bench::rerun_cli();
            let work = a.dir.clone().unwrap_or_else(std::env::temp_dir);
            let mut replay = None;
            let mut report = flexrec_recorder::bench::speed::speed_bench(
                &options,
                &crate::capture::ExeLauncher::current()?,
                &mut |name| println!("bench speed: recording a session of the {name} ..."),
                &mut |name, file| {
                    if name == flexrec_recorder::bench::speed::DEFAULT_RIG {
                        println!(
                            "bench speed: replaying it to .rrd{}, {} times ...",
                            if rerun.is_some() {
                                " and through `rerun mcap convert`"
                            } else {
                                ""
                            },
                            a.replay_runs
                        );
                        replay = Some(flexrec_replay::bench::replay_speed(
                            file,
                            rerun.as_deref(),
                            &work,
                            a.replay_runs as usize,
                        ));
                    }
                },
            )?;
            match replay {
                Some(r) => r?.add_to(&mut report),
                None => anyhow::bail!("bench speed: the default rig recorded nothing to replay"),
            }
            if let Some(baseline) = &a.baseline {
                let dir = work.join(format!("flexrec-bench-baseline-{}", std::process::id()));
                let r =
                    baseline_comparison(&mut report, baseline, a.baseline_runs, a.sequences, &dir);
                let _ = std::fs::remove_dir_all(&dir);
                r?;
            }
            report
        }
        BenchCommand::Link(a) => link_bench(&a)?,
        BenchCommand::Replay(a) => {
            let work = std::env::temp_dir()
                .join(format!("flexrec-bench-replay-src-{}", std::process::id()));
            let input = match &a.input {
                Some(p) => p.clone(),
                None => {
                    std::fs::create_dir_all(&work)
                        .with_context(|| format!("creating {}", work.display()))?;
                    let path = work.join("session.mcap");
                    eprintln!(
                        "recording a {} s session into {} ...",
                        a.duration,
                        path.display()
                    );
                    flexrec_recorder::bench::record_source_session(
                        &path,
                        a.duration,
                        1,
                        &crate::capture::ExeLauncher::current()?,
                    )?;
                    path
                }
            };
            eprintln!("replaying {} (about ten passes) ...", input.display());
            let r = flexrec_replay::bench::replay_bench(
                &input,
                &flexrec_replay::bench::ReplayBenchOptions::new().play_seconds(a.play_seconds),
            );
            let _ = std::fs::remove_dir_all(&work);
            r?
        }
        BenchCommand::Live(a) => flexrec_live::bench::live_bench(
            &flexrec_live::bench::LiveBenchOptions::new()
                .runs(a.runs)
                .sequences(a.sequences)
                .dir(a.dir.clone()),
            &crate::capture::ExeLauncher::current()?,
            &mut |what| println!("bench live: {what}"),
        )?,
        BenchCommand::Eval(a) => {
            println!("bench eval: scoring simulated pokes ...");
            flexrec_recon::bench::eval_bench(a.rounds)?
        }
        BenchCommand::Recon(a) => {
            let models = a
                .models
                .clone()
                .unwrap_or_else(flexrec_recon::plugin::shipped_models_dir);
            println!(
                "bench recon: models in {}, data {} ...",
                models.display(),
                a.data.display()
            );
            flexrec_recon::bench::recon_bench(&models, &a.data, a.max_frames, a.plot.as_deref())?
        }
    };
    finish(&report)
}

/// Prints `report`; an error (non-zero exit) when a target was missed.
fn finish(report: &Report) -> anyhow::Result<()> {
    print!("{}", report.render());
    let missed = report.missed();
    if !missed.is_empty() {
        anyhow::bail!("{}: {} target(s) missed", report.title, missed.len());
    }
    Ok(())
}

fn fraction_bar() -> ProgressBar {
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent}% ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

/// The feeder process of `flexrec bench record`.
fn feeder(a: &RecordArgs, domain: &str) -> anyhow::Result<()> {
    let source = a.source.as_ref().context("the feeder needs --source")?;
    let streams = flexrec_recorder::bench::bench_document(None, 0)?.0.streams;
    let payloads = flexrec_recorder::bench::load_payloads(source, &streams)?;
    let mode = if a.feeder_fast {
        FeedMode::Fast { loops: a.loops }
    } else {
        FeedMode::Realtime { seconds: a.seconds }
    };
    flexrec_recorder::bench::feed(&payloads, domain, mode, &AtomicBool::new(false))?;
    Ok(())
}

/// Starts the feeder as `flexrec bench record --feeder-domain ...`.
struct ExeFeeder {
    exe: PathBuf,
    seconds: f64,
    loops: u32,
}

impl ExeFeeder {
    fn current(seconds: f64, loops: u32) -> anyhow::Result<Self> {
        Ok(Self {
            exe: std::env::current_exe().context("locating the flexrec executable")?,
            seconds,
            loops,
        })
    }
}

impl FeederLauncher for ExeFeeder {
    fn start_feeder(
        &self,
        domain: &str,
        source: &Path,
        mode: FeedMode,
    ) -> flexrec_recorder::Result<Box<dyn RunningDevice>> {
        let mut cmd = std::process::Command::new(&self.exe);
        cmd.args(["bench", "record", "--feeder-domain", domain, "--source"])
            .arg(source)
            .args(["--seconds", &self.seconds.to_string()])
            .args(["--loops", &self.loops.to_string()]);
        if matches!(mode, FeedMode::Fast { .. }) {
            cmd.arg("--feeder-fast");
        }
        let child = cmd
            .spawn()
            .map_err(|e| flexrec_recorder::RecorderError::Device {
                device: "bench-feeder".into(),
                reason: format!("could not start {}: {e}", self.exe.display()),
            })?;
        Ok(Box::new(child))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sessions_closing_line_parses() {
        let out = "attachments:\n  session.json\nreal time: 0.30x (4.0 s of lab time recorded in 13.3 s), 7 dropped (target 1.00x, 0 dropped)\n";
        assert_eq!(parse_realtime_line(out), Some((4.0, 13.3, 7)));
        assert_eq!(
            parse_realtime_line("real time: unknown (no sample was recorded)"),
            None
        );
    }
}
