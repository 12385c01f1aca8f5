//! `flexrec session`, `flexrec device` and `flexrec record`: the capture commands.

use anyhow::Context;
use flexrec_recorder::plan::SessionPlan;
use flexrec_recorder::session::{SessionOptions, run_session};
use flexrec_recorder::sim::Protocol;
use flexrec_recorder::streams::DeviceKind;
use flexrec_recorder::writer::{RecordOptions, RecordStats, record};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// What is recorded: the object, protocol, sequences and the simulated clocks.
#[derive(Debug, Clone, clap::Args)]
pub struct PlanArgs {
    /// Object from the PokeFlex table (e.g. sponge, foam_dice, plush_moon) [default: sponge].
    #[arg(long)]
    pub object: Option<String>,
    /// Protocol: poke (the stick presses the object) or drop (free fall from about 2 m) [default: poke].
    #[arg(long, value_enum)]
    pub protocol: Option<ProtocolArg>,
    /// Sequences to record [default: the object's own count, 4-8 pokes or 3 drops].
    #[arg(long)]
    pub sequences: Option<u32>,
    /// Seed of everything random: the same seed gives the same session [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Kinect PC clock offset against LTC at the session start, seconds [default: 3.25].
    #[arg(long, allow_negative_numbers = true)]
    pub kinect_clock_offset: Option<f64>,
    /// Kinect PC clock drift against LTC, ppm [default: 390].
    #[arg(long, allow_negative_numbers = true)]
    pub kinect_clock_drift_ppm: Option<f64>,
    /// LTC instant of the session start, ns since the Unix epoch [default: now, to the second].
    #[arg(long)]
    pub ltc_start_ns: Option<i64>,
    /// Record only the first SECONDS of lab time [default: every sequence to its end].
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Internal: per-camera settings as JSON (the session passes its `[cameras]` to devices).
    #[arg(long, hide = true)]
    pub camera_settings: Option<String>,
}

/// The protocol on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ProtocolArg {
    /// Poke the object with the end effector's stick.
    Poke,
    /// Drop the object from about 2 m.
    Drop,
}

impl PlanArgs {
    /// Fills the options not given on the command line from a configuration file's `[session]`.
    pub fn merge(&mut self, file: &flexrec_recorder::config::SessionSection) -> anyhow::Result<()> {
        self.object = self.object.take().or_else(|| file.object.clone());
        if self.protocol.is_none()
            && let Some(p) = &file.protocol
        {
            self.protocol = Some(match p.as_str() {
                "poke" => ProtocolArg::Poke,
                "drop" => ProtocolArg::Drop,
                other => {
                    anyhow::bail!("[session] protocol = {other:?}: expected \"poke\" or \"drop\"")
                }
            });
        }
        self.sequences = self.sequences.or(file.sequences);
        self.seed = self.seed.or(file.seed);
        self.duration = self.duration.or(file.duration_s);
        self.kinect_clock_offset = self.kinect_clock_offset.or(file.kinect_clock_offset_s);
        self.kinect_clock_drift_ppm = self.kinect_clock_drift_ppm.or(file.kinect_clock_drift_ppm);
        Ok(())
    }

    /// Takes the configuration file's `[cameras]` unless the command line carries settings.
    pub fn merge_cameras(
        &mut self,
        cameras: &std::collections::BTreeMap<String, flexrec_recorder::plan::CameraSettings>,
    ) -> anyhow::Result<()> {
        if self.camera_settings.is_none() && !cameras.is_empty() {
            self.camera_settings = Some(serde_json::to_string(cameras)?);
        }
        Ok(())
    }

    /// The session plan these arguments describe.
    pub fn plan(&self) -> anyhow::Result<SessionPlan> {
        let protocol = match self.protocol.unwrap_or(ProtocolArg::Poke) {
            ProtocolArg::Poke => Protocol::Poke,
            ProtocolArg::Drop => Protocol::Drop,
        };
        let object = self.object.clone().unwrap_or_else(|| "sponge".to_string());
        let seed = self.seed.unwrap_or(0);
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_secs() as i64;
        let mut plan = SessionPlan::new(
            &object,
            protocol,
            self.ltc_start_ns.unwrap_or(now * 1_000_000_000),
        );
        plan.seed = seed;
        plan.sequences =
            flexrec_recorder::sim::world::sequences_per_object(seed, &object, protocol);
        if let Some(n) = self.sequences {
            anyhow::ensure!(n >= 1, "--sequences must be at least 1, got {n}");
            plan.sequences = n;
        }
        if let Some(offset_s) = self.kinect_clock_offset {
            anyhow::ensure!(
                offset_s.is_finite() && offset_s.abs() < 86_400.0,
                "--kinect-clock-offset {offset_s} s is out of range"
            );
            plan.kinect_offset_ns = (offset_s * 1e9).round() as i64;
        }
        if let Some(ppm) = self.kinect_clock_drift_ppm {
            anyhow::ensure!(
                ppm.is_finite() && ppm.abs() < 10_000.0,
                "--kinect-clock-drift-ppm {ppm} is out of range"
            );
            plan.kinect_drift_ppm = ppm;
        }
        if let Some(d) = self.duration {
            anyhow::ensure!(
                d.is_finite() && d > 0.0,
                "--duration must be a positive number of seconds, got {d}"
            );
            plan.max_duration_ns = Some((d * 1e9).round() as i64);
        }
        if let Some(json) = &self.camera_settings {
            plan.cameras = serde_json::from_str(json).context("--camera-settings")?;
        }
        // Validate the plan (object name, clocks, cameras) before anything starts.
        plan.worlds().with_context(|| format!("object {object}"))?;
        flexrec_recorder::device::check_camera_settings(&plan)?;
        Ok(plan)
    }
}

/// Arguments of `flexrec session`.
#[derive(Debug, clap::Args)]
pub struct SessionArgs {
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Output file [default: session-<UTC timestamp>.mcap].
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// Also write the ground truth (meshes, contact, clocks, capture instants) to this JSON file.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Run the devices as fast as they can instead of at wall-clock pace (timestamps stay exact).
    #[arg(long)]
    pub fast: bool,
    /// Session configuration (TOML: [session], [devices], [writer]); command-line options win.
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
}

/// Arguments of `flexrec device`.
#[derive(Debug, clap::Args)]
pub struct DeviceArgs {
    /// Which machine to stand in for.
    #[arg(value_enum)]
    pub kind: DeviceKind,
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Bus domain of the session (the writer's `--domain`).
    #[arg(long)]
    pub domain: String,
    /// Wall-clock instant (ns since the Unix epoch) of the session's LTC start [default: now].
    #[arg(long)]
    pub wall_start_unix_ns: Option<i64>,
    /// Stream as fast as possible instead of at wall-clock pace.
    #[arg(long)]
    pub fast: bool,
}

/// Arguments of `flexrec record`.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Bus domain to record from (the devices' `--domain`).
    #[arg(long)]
    pub domain: String,
    /// Output file.
    #[arg(short, long)]
    pub out: PathBuf,
}

fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    })
    .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

fn progress_bar(total_s: f64) -> ProgressBar {
    let bar = ProgressBar::new((total_s * 1000.0) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] [{bar:30}] {percent:>3}% (eta {eta}) {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(250));
    bar
}

fn describe(stats: &RecordStats, file: &std::path::Path) -> String {
    let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    let mbps = if stats.elapsed_s > 0.0 {
        stats.bytes_written as f64 / stats.elapsed_s / 1e6
    } else {
        0.0
    };
    let dropped: u64 = stats
        .streams
        .iter()
        .map(|s| s.transport_dropped + s.writer_dropped)
        .sum();
    format!(
        "{:.1} MB/s, file {:.1} MB, {} messages, {} dropped",
        mbps,
        size as f64 / 1e6,
        stats.messages_written,
        dropped
    )
}

/// `flexrec session`.
pub fn session(mut args: SessionArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => flexrec_recorder::config::SessionConfig::load(path)?,
        None => flexrec_recorder::config::SessionConfig::default(),
    };
    args.plan.merge(&config.session)?;
    args.plan.merge_cameras(&config.cameras)?;
    let plan = args.plan.plan()?;
    let out = args.out.unwrap_or_else(|| {
        PathBuf::from(format!(
            "session-{}.mcap",
            chrono::Utc::now().format("%Y%m%dT%H%M%SZ")
        ))
    });
    let exe = std::env::current_exe().context("locating the flexrec executable")?;
    let worlds = plan.worlds()?;
    let end = plan.end_ltc_ns(&worlds);
    let total_s = (end - plan.ltc_start_ns) as f64 * 1e-9;
    let starts: Vec<i64> = worlds.iter().map(|w| w.session_start_ltc_ns()).collect();
    drop(worlds);
    tracing::info!(
        "session: {} {} x{} (seed {}), {:.1} s of lab time, writing {}",
        plan.object,
        plan.protocol.as_str(),
        plan.sequences,
        plan.seed,
        total_s,
        out.display()
    );
    if !args.fast {
        tracing::info!(
            "devices pace themselves on simulated time: where rendering is slower than real time they fall behind, and every timestamp stays exact"
        );
    }
    let stop = stop_flag()?;
    let bar = progress_bar(total_s);
    let options = SessionOptions::new(plan.clone(), &out, exe)
        .truth(args.truth.clone())
        .realtime(!args.fast)
        .chunk_policy(config.chunk_policy())
        .devices(config.devices.enabled());
    let out_for_progress = out.clone();
    let report = run_session(&options, &stop, |stats| {
        if let Some(t) = stats.last_log_time_ns {
            bar.set_position(((t - plan.ltc_start_ns).max(0) as f64 * 1e-6) as u64);
            let k = starts.iter().filter(|s| **s <= t).count().max(1);
            bar.set_message(format!(
                "sequence {k}/{}, {}",
                starts.len(),
                describe(stats, &out_for_progress)
            ));
        }
    })?;
    bar.finish_and_clear();
    let stats = &report.record.stats;
    println!("wrote {} ({})", out.display(), describe(stats, &out));
    crate::info::show(&out)?;
    for (device, topic) in &report.record.died {
        println!(
            "device {device} died (noticed on {topic}); its gap is recorded in flexrec.stream_status"
        );
    }
    for (device, status) in &report.failed_devices {
        println!("device {device} failed: {status}");
    }
    if report.record.interrupted {
        println!("interrupted: the file is finalized and valid up to the stop");
        return Ok(());
    }
    if !report.failed_devices.is_empty() || !report.record.died.is_empty() {
        let names: Vec<String> = report
            .failed_devices
            .iter()
            .map(|(d, _)| d.to_string())
            .chain(report.record.died.iter().map(|(d, _)| d.clone()))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        anyhow::bail!(
            "session incomplete: device(s) {} failed; {} is valid and records where their streams stop",
            names.join(", "),
            out.display()
        );
    }
    Ok(())
}

/// `flexrec device`.
pub fn device(args: DeviceArgs) -> anyhow::Result<()> {
    let plan = args.plan.plan()?;
    let mut options = flexrec_recorder::device::DeviceOptions::new(args.kind, plan, args.domain)
        .realtime(!args.fast);
    if let Some(w) = args.wall_start_unix_ns {
        options = options.wall_start_unix_ns(w);
    }
    let stop = stop_flag()?;
    let report = flexrec_recorder::device::run_device(&options, &stop)
        .with_context(|| format!("device {}", args.kind))?;
    let total: u64 = report.published.values().sum();
    tracing::info!(
        "device {}: published {total} samples, max lag {:.3} s",
        args.kind,
        report.max_lag_s
    );
    Ok(())
}

/// `flexrec record`.
pub fn record_cmd(args: RecordArgs) -> anyhow::Result<()> {
    let plan = args.plan.plan()?;
    let streams = flexrec_recorder::device::plan_streams(&plan)?;
    let stop = stop_flag()?;
    let options = RecordOptions::new(&args.out, &args.domain, streams)
        .metadata(
            flexrec_schemas::mcap_io::SESSION_METADATA,
            flexrec_recorder::session::session_metadata(&plan),
        )
        .tf_static(
            plan.ltc_start_ns,
            flexrec_recorder::session::static_transforms(&plan, plan.ltc_start_ns)?,
        );
    let report = record(options, &stop, |s| {
        tracing::info!("{}", describe(s, &args.out))
    })?;
    println!(
        "wrote {} ({} messages)",
        args.out.display(),
        report.stats.messages_written
    );
    Ok(())
}
