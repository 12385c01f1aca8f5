//! `flexrec session`, `flexrec device` and `flexrec record`: the capture commands.

use anyhow::Context;
use flexrec_recorder::config::SessionConfig;
use flexrec_recorder::document::SessionDocument;
use flexrec_recorder::launcher::{DeviceLauncher, LaunchSpec, RunningDevice};
use flexrec_recorder::plan::SessionPlan;
use flexrec_recorder::session::{SessionOptions, run_session};
use flexrec_recorder::sim::Protocol;
use flexrec_recorder::streams::DeviceKind;
use flexrec_recorder::writer::{ChunkPolicy, RecordStats, record};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// What is recorded: the object, protocol, sequences and the simulated clocks. Each option
/// overrides the configuration file's `[session]` key of the same meaning.
#[derive(Debug, Clone, Default, clap::Args)]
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
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    pub kinect_clock_offset: Option<f64>,
    /// Kinect PC clock drift against LTC, ppm [default: 390].
    #[arg(long, allow_negative_numbers = true, value_name = "PPM")]
    pub kinect_clock_drift_ppm: Option<f64>,
    /// LTC instant of the session start, ns since the Unix epoch [default: now, to the second].
    #[arg(long, value_name = "NS")]
    pub ltc_start_ns: Option<i64>,
    /// Record only the first SECONDS of lab time [default: every sequence to its end].
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// The sync screen's delay from frame buffer to photons, ms [default: 23.5].
    #[arg(long, value_name = "MS")]
    pub screen_latency_ms: Option<f64>,
    /// The sync screen's display refresh rate, Hz [default: 240]; its phase, jitter and
    /// predicted latency are set in the config's `[screen]` (docs/configuration.md).
    #[arg(long, value_name = "HZ")]
    pub screen_refresh_hz: Option<f64>,
    /// Error of the sync screen's refresh clock against LTC, ppm [default: 0, locked].
    #[arg(long, allow_negative_numbers = true, value_name = "PPM")]
    pub screen_clock_ppm: Option<f64>,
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
    /// The settings given on the command line (unset ones stay unset).
    pub fn plan(&self) -> SessionPlan {
        SessionPlan {
            object: self.object.clone(),
            protocol: self.protocol.map(|p| match p {
                ProtocolArg::Poke => Protocol::Poke,
                ProtocolArg::Drop => Protocol::Drop,
            }),
            sequences: self.sequences,
            seed: self.seed,
            duration_s: self.duration,
            kinect_clock_offset_s: self.kinect_clock_offset,
            kinect_clock_drift_ppm: self.kinect_clock_drift_ppm,
            ltc_start_ns: self.ltc_start_ns,
            screen_latency_ms: self.screen_latency_ms,
            cameras: Default::default(),
            screen: flexrec_recorder::plan::ScreenSettings {
                refresh_hz: self.screen_refresh_hz,
                clock_ppm: self.screen_clock_ppm,
                ..Default::default()
            },
        }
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
    /// Let the simulated devices lose data as real ones would: camera streams go best effort
    /// (the bus overwrites the oldest sample of a full queue, the writer refuses images while
    /// its file is behind), each loss counted in flexrec.stream_status. Without it a simulated
    /// session never drops: the devices wait for the writer, so a slow or busy machine makes
    /// the session take longer (the real-time factor says by how much), never lose a sample.
    #[arg(long)]
    pub realtime: bool,
    /// Record even when the planned file size (printed before the start) exceeds the free
    /// space where the file goes (default: refuse, naming the options that shrink it).
    #[arg(long)]
    pub skip_space_check: bool,
    /// Session configuration: TOML ([session], [screen], [devices], [writer], [cameras.NAME],
    /// [[device]] for the lab's own devices (started by the session or joining by themselves,
    /// waited for, their samples checked; docs/device-contract.md), and for --remote [remote]
    /// and [zenoh]; every key in docs/configuration.md), a session
    /// document (the `session.json` every recording carries) or a recording (its document);
    /// command-line options win.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Resolve the session, write its document (the `session.json` a recording carries) to
    /// FILE and exit without recording.
    #[arg(long, value_name = "FILE")]
    pub write_plan: Option<PathBuf>,
    /// Restart a device process that dies during the session (at most --max-restarts times per
    /// device): it joins the running session, its streams resume with their sequence numbers
    /// continuing, and the outage is recorded in the file's flexrec.stream_status. Not with
    /// --fast.
    #[arg(long, conflicts_with = "fast")]
    pub restart_devices: bool,
    /// How many times --restart-devices restarts one device.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 3,
        requires = "restart_devices"
    )]
    pub max_restarts: u32,
    /// Each device also writes every sample it publishes to DIR/<device>.tsv (topic, sequence,
    /// publish wall time, log time): a record of what was sent, apart from the bus and the
    /// writer, to check the recording against [default: none].
    #[arg(long, value_name = "DIR")]
    pub published_log: Option<PathBuf>,
    /// Devices that run on other hosts, comma-separated (e.g. kinect-pc or kinect-pc,robot-pc):
    /// the session waits for each (`flexrec host KIND --connect ...` there), hands it the
    /// session over the link and records its streams into the same file.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        requires = "listen",
        value_name = "DEVICES"
    )]
    pub remote: Vec<DeviceArg>,
    /// Where the link to the remote hosts listens: tls/ADDR:PORT, with this host's TLS files
    /// in the `[zenoh]` table of --config (tls_root_ca, tls_cert, tls_key); repeatable. Only
    /// certificates of that CA whose common name is invited publish into the session: each
    /// --remote host's own name (kinect-pc), or the names `[zenoh.certificate_names]` gives
    /// it (`kinect-pc = ["kinect.lab"]`). Other peers are refused, logged and counted in the
    /// file's flexrec.link record. tcp/ADDR:PORT only with --insecure.
    #[arg(long, value_name = "ENDPOINT", requires = "remote")]
    pub listen: Vec<String>,
    /// Allow plain tcp/ endpoints: no peer is authenticated, so any host that reaches the port
    /// can publish into the session and read the plan. Warned about at the start and recorded
    /// in the file's flexrec.link record. For a closed network or a test bench only.
    #[arg(long, requires = "remote")]
    pub insecure: bool,
    /// How long a remote host may be unreachable before its devices count as dead, s.
    #[arg(long, value_name = "S", default_value_t = flexrec_recorder::remote::DEFAULT_LINK_BUFFER_S)]
    pub link_buffer_s: f64,
    /// The link's speed to the remote hosts, Mbit/s: a plan whose remote streams need more
    /// than 80% of it is refused, naming the streams.
    #[arg(long, value_name = "MBPS", default_value_t = 1000.0)]
    pub link_mbps: f64,
    /// How long to wait for the remote hosts to connect before giving up, s.
    #[arg(long, value_name = "S", default_value_t = 120.0)]
    pub remote_timeout_s: f64,
    #[command(flatten)]
    pub live: crate::live::LiveArgs,
}

/// Arguments of `flexrec host`.
#[derive(Debug, clap::Args)]
pub struct HostArgs {
    /// The machines this host stands in for, comma-separated (e.g. kinect-pc).
    #[arg(
        value_enum,
        value_delimiter = ',',
        required = true,
        value_name = "DEVICES"
    )]
    pub kinds: Vec<DeviceArg>,
    /// The recorder's link endpoint, as its `flexrec session --listen`: tls/ADDR:PORT with
    /// this host's TLS files in the `[zenoh]` table of --config (a certificate of the lab's CA
    /// whose common name the session invites: the host's own name, kinect-pc, unless the
    /// recorder's `[zenoh.certificate_names]` says otherwise); tcp/ADDR:PORT only with
    /// --insecure. Repeatable; retried until it answers.
    #[arg(long, value_name = "ENDPOINT", required = true)]
    pub connect: Vec<String>,
    /// Allow a plain tcp/ endpoint: the recorder is not authenticated and the link is not
    /// encrypted (the recorder must be started with --insecure too). Warned about at start.
    #[arg(long)]
    pub insecure: bool,
    /// How long to wait for a session to launch this host's devices, s.
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    pub wait_s: f64,
    /// A configuration file whose `[zenoh]` table gives this host's TLS files (`tls_root_ca`,
    /// `tls_cert`, `tls_key`) for tls/ endpoints; its other tables are not used here.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// How long the recorder may be unreachable before the devices are stopped, s.
    #[arg(long, value_name = "S", default_value_t = flexrec_recorder::remote::DEFAULT_LINK_BUFFER_S)]
    pub link_buffer_s: f64,
    /// Each of this host's devices also writes every sample it publishes to DIR/<device>.tsv
    /// (topic, sequence, publish wall time, log time), as `flexrec session --published-log`
    /// does: what this host sent, to check the recording on the other host against
    /// [default: none].
    #[arg(long, value_name = "DIR")]
    pub published_log: Option<PathBuf>,
}

/// Arguments of `flexrec device`.
#[derive(Debug, clap::Args)]
pub struct DeviceArgs {
    /// Which machine to stand in for.
    #[arg(value_enum)]
    pub kind: DeviceArg,
    /// The session document (JSON, as `flexrec session --write-plan` writes it); `-` reads it
    /// from standard input, as `flexrec session` hands it over. Required unless `--join` finds
    /// a running session.
    #[arg(
        long,
        value_name = "FILE|-",
        required_unless_present_any = ["join", "connect"],
        requires = "domain"
    )]
    pub plan: Option<PathBuf>,
    /// Run for a session on another host instead: connect to its link, fetch the session from
    /// it and send the streams up the link (as `flexrec host KIND --connect`, whose --config
    /// gives the TLS files of a tls/ endpoint).
    #[arg(long, value_name = "ENDPOINT", conflicts_with_all = ["plan", "join"])]
    pub connect: Vec<String>,
    /// With --connect: a configuration file whose `[zenoh]` table gives the TLS files.
    #[arg(long, value_name = "FILE", requires = "connect")]
    pub config: Option<PathBuf>,
    /// With --connect: allow a plain tcp/ endpoint (as `flexrec host --insecure`).
    #[arg(long, requires = "connect")]
    pub insecure: bool,
    /// Bus domain of the session (the writer's `--domain`).
    #[arg(long, requires = "plan")]
    pub domain: Option<String>,
    /// Join a session that is already running, as a device restarted after it died: its
    /// streams resume at the session's now with their sequence numbers continuing after the
    /// newest sample the file holds, and the outage is recorded. (A session that runs slower
    /// than real time is behind the wall clock: the device resumes where the session is, from
    /// the lag its predecessor had.) Without `--plan`, the session is found on this host: the only one running, or
    /// the one SESSION names (its bus domain, its process id, or its join record file).
    #[arg(long, value_name = "SESSION", num_args = 0..=1, default_missing_value = "")]
    pub join: Option<String>,
    /// Wall-clock instant (ns since the Unix epoch) of the session's LTC start [default: now].
    #[arg(long)]
    pub wall_start_unix_ns: Option<i64>,
    /// Stream as fast as possible instead of at wall-clock pace.
    #[arg(long)]
    pub fast: bool,
    /// Write every published sample to FILE (tab-separated topic, sequence, publish wall time
    /// ns, log time ns) [default: none]. With --connect, `flexrec host --published-log DIR`
    /// does this.
    #[arg(long, value_name = "FILE", conflicts_with = "connect")]
    pub published_log: Option<PathBuf>,
    /// Stop when the process that started this device exits (a session starts its devices
    /// so: an orphan of a killed session ends by itself).
    #[arg(long)]
    pub exit_with_parent: bool,
}

/// A machine of the lab on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum DeviceArg {
    /// Robot PC: end-effector pose, wrench, contact at 120 Hz; two eye-in-hand D405 RGB-D.
    RobotPc,
    /// Kinect PC: two hardware-synced Azure Kinects on a free-running clock.
    KinectPc,
    /// LTC reader: decodes the sync box's timecode audio.
    LtcReader,
    /// Volumetric capture system: LTC-locked cameras and ground-truth meshes.
    Mvs,
}

impl From<DeviceArg> for DeviceKind {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::RobotPc => DeviceKind::RobotPc,
            DeviceArg::KinectPc => DeviceKind::KinectPc,
            DeviceArg::LtcReader => DeviceKind::LtcReader,
            DeviceArg::Mvs => DeviceKind::Mvs,
        }
    }
}

/// Arguments of `flexrec record`.
///
/// With a session plan (`--plan FILE` or the plan options) the file carries the session's
/// metadata, attachments and static transforms; without one it records the catalogue's topics
/// and nothing it does not know. `--from-play` records what `flexrec play` plays: its topics
/// and a copy of the played file's metadata and attachments, plus a `flexrec.replay` record.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub plan: PlanArgs,
    /// The session document to record [default: resolved from the options above, when one is
    /// given; otherwise no session metadata is written].
    #[arg(long = "plan", value_name = "FILE", conflicts_with_all = ["object", "protocol", "sequences", "seed"])]
    pub document: Option<PathBuf>,
    /// Record what `flexrec play` plays on the domain: wait for the player's announcement, record
    /// its topics and copy the played file's metadata and attachments (plus a `flexrec.replay`
    /// record: source, rate, window). Start it before or after the player (`flexrec play
    /// --wait-for-subscribers 1` waits for it).
    #[arg(long, conflicts_with_all = ["document", "object", "protocol", "sequences", "seed", "duration", "ltc_start_ns"])]
    pub from_play: bool,
    /// Bus domain to record from (the devices' or the player's `--domain`).
    #[arg(long)]
    pub domain: String,
    /// Output file.
    #[arg(short, long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub live: crate::live::LiveArgs,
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

/// The per-topic drops of a finished recording, one line each; empty when nothing was lost.
fn drop_lines(stats: &RecordStats, droppable: &dyn Fn(&str) -> bool) -> Vec<String> {
    stats
        .streams
        .iter()
        .filter(|s| s.transport_dropped + s.writer_dropped > 0)
        .map(|s| {
            format!(
                "{}: {} of {} dropped ({} on the bus, {} by the writer; {})",
                s.topic,
                s.transport_dropped + s.writer_dropped,
                s.published,
                s.transport_dropped,
                s.writer_dropped,
                if droppable(&s.topic) {
                    "best-effort camera topic: the recorder did not keep up"
                } else {
                    "reliable topic: its publisher gave up on a stalled recorder"
                }
            )
        })
        .collect()
}

fn describe(stats: &RecordStats, file: &Path) -> String {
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

/// Starts devices as `flexrec device KIND --plan -`, the session document on standard input.
#[derive(Debug)]
pub struct ExeLauncher {
    exe: PathBuf,
    published_log: Option<PathBuf>,
}

impl ExeLauncher {
    /// Devices run by this very executable.
    pub fn current() -> anyhow::Result<Self> {
        Ok(Self {
            exe: std::env::current_exe().context("locating the flexrec executable")?,
            published_log: None,
        })
    }

    /// Devices log what they publish into `dir` (`<device>.tsv`). Default: none.
    pub fn published_log(mut self, dir: Option<PathBuf>) -> Self {
        self.published_log = dir;
        self
    }
}

impl DeviceLauncher for ExeLauncher {
    fn launch(&self, spec: &LaunchSpec<'_>) -> flexrec_recorder::Result<Box<dyn RunningDevice>> {
        let fail = |reason: String| flexrec_recorder::RecorderError::Device {
            device: spec.kind.to_string(),
            reason,
        };
        let mut cmd = Command::new(&self.exe);
        // Device processes report problems only, so their lines do not break the session's
        // progress display; `FLEXREC_LOG` (inherited) overrides this.
        if std::env::var_os("FLEXREC_LOG").is_none() {
            cmd.args(["--log", "warn"]);
        }
        // The devices render without transparent huge pages: mimalloc asks for them on its
        // arenas, and every frame's buffers freed and taken again then cost the kernel a 2 MiB
        // page to zero (ARCHITECTURE.md, the simulator's speed). Other commands keep them
        // (training is faster with them). An inherited setting wins.
        if std::env::var_os("MIMALLOC_ALLOW_THP").is_none() {
            cmd.env("MIMALLOC_ALLOW_THP", "0");
        }
        cmd.args(["device", spec.kind.as_str(), "--domain"])
            .arg(spec.domain)
            .args(["--plan", "-"])
            .arg("--wall-start-unix-ns")
            .arg(spec.wall_start_unix_ns.to_string());
        if !spec.realtime {
            cmd.arg("--fast");
        }
        if spec.join {
            cmd.arg("--join");
        }
        cmd.arg("--exit-with-parent");
        if let Some(dir) = &self.published_log {
            cmd.arg("--published-log")
                .arg(dir.join(format!("{}.tsv", spec.kind.as_str())));
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .spawn()
            .map_err(|e| fail(format!("could not start {}: {e}", self.exe.display())))?;
        let written = child
            .stdin
            .take()
            .map(|mut stdin| stdin.write_all(spec.document))
            .unwrap_or_else(|| Err(std::io::Error::other("no stdin pipe")));
        if let Err(e) = written {
            let _ = child.kill();
            return Err(fail(format!("handing over the session document: {e}")));
        }
        Ok(Box::new(child))
    }
}

/// The configuration of `--config FILE`, or the defaults.
fn load_config(path: Option<&Path>) -> anyhow::Result<SessionConfig> {
    Ok(match path {
        Some(path) => SessionConfig::load(path)?,
        None => SessionConfig::default(),
    })
}

fn now_ns() -> i64 {
    chrono::Utc::now().timestamp_nanos_opt().unwrap_or(0)
}

/// `flexrec session`.
pub fn session(args: SessionArgs) -> anyhow::Result<()> {
    let config = load_config(args.config.as_deref())?;
    let plan = args.plan.plan().or(&config.plan());
    let (doc, worlds) = SessionDocument::resolve(
        &plan,
        &config.devices.enabled(),
        config.chunk_policy(),
        now_ns(),
    )?;
    let doc = doc
        .lossless(!args.realtime)
        .with_external(config.external_devices()?)?;
    if let Some(path) = &args.write_plan {
        std::fs::write(path, doc.to_json())
            .with_context(|| format!("writing {}", path.display()))?;
        println!(
            "wrote {} (config_hash {}): record it with flexrec session --config {}",
            path.display(),
            doc.config_hash(),
            path.display()
        );
        return Ok(());
    }
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "session-{}.mcap",
            chrono::Utc::now().format("%Y%m%dT%H%M%SZ")
        ))
    });
    let p = &doc.plan;
    let start = p.ltc_start_ns();
    let total_s = (doc.end_ltc_ns - start) as f64 * 1e-9;
    let starts: Vec<i64> = doc.sequences.iter().map(|s| s.start_ltc_ns).collect();
    tracing::info!(
        "session: {} {} x{} (seed {}), {:.1} s of lab time, writing {}",
        p.object(),
        p.protocol().as_str(),
        p.sequences(),
        p.seed(),
        total_s,
        out.display()
    );
    let planned = doc.planned_bytes();
    let free = flexrec_recorder::session::free_bytes(&out);
    tracing::info!(
        "planned file size about {:.2} GB ({})",
        planned as f64 / 1e9,
        match free {
            Some(f) => format!("{:.1} GB free there", f as f64 / 1e9),
            None => "free space unknown".into(),
        }
    );
    if !args.skip_space_check {
        flexrec_recorder::session::check_disk_space(&doc, &out)?;
    }
    let devices: Vec<&str> = doc.devices.iter().map(|d| d.as_str()).collect();
    tracing::info!("devices: {}", devices.join(", "));
    if !doc.devices.contains(&DeviceKind::RobotPc) && doc.sequences.iter().all(|s| !s.robot) {
        tracing::info!(
            "a {} has no robot in the scene: the robot PC and its eye-in-hand D405s are not started",
            p.protocol().as_str()
        );
    }
    if !args.fast {
        tracing::info!(
            "devices pace themselves on simulated time: where rendering is slower than real time they fall behind, and every timestamp stays exact"
        );
    }
    if args.realtime {
        tracing::info!(
            "--realtime: camera streams are best effort; a writer that falls behind drops images (counted)"
        );
    }
    let stop = stop_flag()?;
    let tls = link_tls(&config, args.config.as_deref())?;
    let remote = remote_hosts(&args, &config, &doc, &stop, tls)?
        .map(|r| r.compression(config.remote.clone()));
    let bar = progress_bar(total_s);
    let options = SessionOptions::new(doc.clone(), &out)
        .truth(args.truth.clone())
        .realtime(!args.fast)
        .restart_devices(if args.restart_devices {
            args.max_restarts
        } else {
            0
        })
        // Devices on other hosts, and a lab's own devices (a Python driver takes a second or
        // two to import its libraries), need longer to be ready.
        .start_lead(Duration::from_secs(
            if remote.is_some() || !doc.external.is_empty() {
                5
            } else {
                2
            },
        ))
        .linked_devices(remote.iter().flat_map(|r| r.hosts().to_vec()))
        .link_status(remote.as_ref().map(|r| r.link_status()));
    // The writer's topics, attachments and static transforms, as `run_session` records them.
    let preview = flexrec_recorder::session::record_options(&doc, &worlds, &out, "live");
    let live = crate::live::start(
        &args.live,
        crate::live::tap_topics(&preview),
        crate::live::statics(&preview)?,
    )?;
    let (options, live_server) = match live {
        Some(l) => (options.live_tap(l.tap), Some(l.server)),
        None => (options, None),
    };
    let out_for_progress = out.clone();
    if let Some(dir) = &args.published_log {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let exe = ExeLauncher::current()?.published_log(args.published_log.clone());
    let remote_launcher = remote.as_ref().map(|r| r.launcher(&exe));
    let launcher: &dyn DeviceLauncher = match &remote_launcher {
        Some(l) => l,
        None => &exe,
    };
    let report = run_session(&options, &worlds, launcher, &stop, |stats| {
        if let Some(t) = stats.last_log_time_ns {
            bar.set_position(((t - start).max(0) as f64 * 1e-6) as u64);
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
    if let Some(server) = live_server {
        println!(
            "{}",
            crate::live::summary_line(report.record.live.as_ref(), &server.stop())
        );
    }
    for (device, topic) in &report.record.died {
        println!(
            "device {device} died (noticed on {topic}); its gap is recorded in flexrec.stream_status"
        );
    }
    for (device, status) in &report.recovered_devices {
        println!("device {device} exited with {status} and came back: its streams resumed");
    }
    for o in &report.record.outages {
        println!(
            "outage on {}: {} samples missing over {:.2} s of log time (recorded in flexrec.stream_status)",
            o.topic,
            o.lost,
            o.duration_s()
        );
    }
    for (device, status) in &report.failed_devices {
        println!("device {device} failed: {status}");
    }
    for (device, status) in &report.failed_external {
        println!("device {device} failed: {status}");
    }
    for (topic, r) in &report.record.rejected {
        println!(
            "{topic}: refused {} malformed, {} out-of-order and {} unknown-device samples (rejected.{topic} in flexrec.stream_status)",
            r.malformed, r.out_of_order, r.unknown_device
        );
    }
    if let Some(r) = &remote {
        for (host, figures) in r.link_status().entries() {
            println!("{host}: {figures}");
        }
        let record = r.link_status().link_record();
        let get = |k: &str| record.get(k).map_or("0", String::as_str);
        println!(
            "link: {}; refused peers: {} ({}), {} in the TLS handshake (flexrec.link in the file)",
            get("security"),
            get("refused"),
            get("refused_peers"),
            get("handshake_refused")
        );
    }
    println!("{}", realtime_line(&report, args.fast));
    let ms = |q: f64, h: &flexrec_recorder::writer::LatencyHistogram| {
        h.quantile_s(q)
            .map_or_else(|| "-".to_string(), |s| format!("{:.2}", s * 1e3))
    };
    for e in &stats.external {
        println!(
            "{} ({}): {} messages, {} Hz, {} MB/s, publish-to-written p50 {} ms, p99 {} ms",
            e.topic,
            e.device,
            e.messages,
            e.rate_hz().map_or("-".into(), |r| format!("{r:.2}")),
            e.mb_per_s().map_or("-".into(), |r| format!("{r:.1}")),
            ms(0.5, &e.latency),
            ms(0.99, &e.latency)
        );
    }
    if !stats.external.is_empty() {
        println!(
            "flexrec's own devices: publish-to-written p50 {} ms, p99 {} ms",
            ms(0.5, &stats.builtin_latency),
            ms(0.99, &stats.builtin_latency)
        );
    }
    if report.record.interrupted {
        println!("interrupted: the file is finalized and valid up to the stop");
        return Ok(());
    }
    let recovered: Vec<String> = report
        .recovered_devices
        .iter()
        .map(|(d, _)| d.to_string())
        .collect();
    let still_dead = report
        .record
        .died
        .iter()
        .filter(|(d, _)| !recovered.contains(d));
    if !report.failed_devices.is_empty()
        || !report.failed_external.is_empty()
        || still_dead.clone().next().is_some()
    {
        let names: Vec<String> = report
            .failed_devices
            .iter()
            .map(|(d, _)| d.to_string())
            .chain(report.failed_external.iter().map(|(d, _)| d.clone()))
            .chain(still_dead.map(|(d, _)| d.clone()))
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

/// The link to the remote hosts of `--remote`, once every one has connected (a countdown
/// meanwhile); `None` for a session on this host alone.
fn remote_hosts(
    args: &SessionArgs,
    config: &SessionConfig,
    doc: &SessionDocument,
    stop: &AtomicBool,
    tls: Option<flexrec_link::TlsFiles>,
) -> anyhow::Result<Option<flexrec_recorder::remote::RemoteHosts>> {
    if args.remote.is_empty() {
        return Ok(None);
    }
    let hosts: Vec<DeviceKind> = args.remote.iter().map(|d| DeviceKind::from(*d)).collect();
    for h in &hosts {
        if !doc.devices.contains(h) {
            let running: Vec<&str> = doc.devices.iter().map(|d| d.as_str()).collect();
            anyhow::bail!(
                "--remote {h}: this session does not run {h} (its devices: {})",
                running.join(", ")
            );
        }
    }
    // Each remote host's planned rate against the link, with a fifth as headroom.
    let budget_mbps = args.link_mbps * 0.8;
    let mut too_much = Vec::new();
    for h in &hosts {
        let mbps = doc.planned_rate_of(*h) * 8.0 / 1e6;
        println!(
            "{h}: {mbps:.0} Mbit/s planned over the link ({:.0}% of {:.0} Mbit/s)",
            100.0 * mbps / args.link_mbps,
            args.link_mbps
        );
        if mbps > budget_mbps {
            let mut streams: Vec<(f64, String)> = doc
                .streams_of(*h)
                .iter()
                .map(|s| {
                    let per = match s.class {
                        flexrec_recorder::streams::StreamClass::Jpeg => s.max_bytes as f64 / 6.0,
                        _ => s.max_bytes as f64,
                    };
                    (s.rate_hz * per * 8.0 / 1e6, s.topic.clone())
                })
                .collect();
            streams.sort_by(|a, b| b.0.total_cmp(&a.0));
            let named: Vec<String> = streams
                .iter()
                .take(4)
                .map(|(m, t)| format!("{t} {m:.0} Mbit/s"))
                .collect();
            too_much.push(format!("{h} plans {mbps:.0} Mbit/s ({})", named.join(", ")));
        }
    }
    if !too_much.is_empty() {
        anyhow::bail!(
            "the plan does not fit the {:.0} Mbit/s link with 20% headroom ({budget_mbps:.0} Mbit/s): {}; compress the depth at the source (`[remote] compression_depth = \"lz4\"` in --config: LZ4 makes a Kinect's depth about 1.5x and a D405's about 10x smaller, raw colour barely; then --link-mbps with what the link really carries), shrink the cameras (--config recorder/configs/small.toml), or run that device on the recorder's host",
            args.link_mbps,
            too_much.join("; ")
        );
    }
    // The largest zenoh message a peer may make this host reassemble: one sample of the largest
    // payload the remote hosts' streams carry (the catalogue's bound), or the plan the hosts
    // fetch, far smaller than 4 MiB.
    let largest_payload = hosts
        .iter()
        .flat_map(|h| {
            doc.streams_of(*h)
                .iter()
                .map(|s| s.max_bytes)
                .collect::<Vec<_>>()
        })
        .max()
        .unwrap_or(0);
    // Only the invited hosts' certificate names publish into the session.
    let invited = config
        .zenoh
        .invited(&hosts)
        .with_context(|| match &args.config {
            Some(p) => p.display().to_string(),
            None => "the configuration".into(),
        })?;
    let mut link = flexrec_link::LinkConfig::new()
        .outage(Duration::from_secs_f64(args.link_buffer_s))
        .max_message_bytes(flexrec_link::wire::max_message_len(largest_payload).max(4 << 20))
        .tls(tls)
        .insecure(args.insecure)
        .admit(invited.values().flatten().cloned());
    for endpoint in &args.listen {
        link = link.listen(endpoint);
    }
    let remote = flexrec_recorder::remote::RemoteHosts::open(&link, hosts)?
        .link_buffer(Duration::from_secs_f64(args.link_buffer_s));
    {
        let status = remote.link_status();
        let mut security = status.security.lock().unwrap_or_else(|e| e.into_inner());
        for (host, names) in &invited {
            security.insert(format!("invited.{host}"), names.join(","));
        }
    }
    if !args.insecure {
        let names: Vec<String> = invited
            .iter()
            .map(|(h, n)| format!("{h} as {}", n.join(" or ")))
            .collect();
        tracing::info!(
            "the link admits certificates of the [zenoh] CA named: {}",
            names.join("; ")
        );
    }
    tracing::info!(
        "the link listens on {}; waiting for the remote hosts",
        args.listen.join(", ")
    );
    let bar = ProgressBar::new_spinner();
    bar.enable_steady_tick(Duration::from_millis(100));
    remote.wait_for_hosts(
        Duration::from_secs_f64(args.remote_timeout_s),
        stop,
        |left, missing| {
            let names: Vec<&str> = missing.iter().map(|h| h.as_str()).collect();
            bar.set_message(format!(
                "waiting for {} to connect ({left:.0} s left): start `flexrec host {} --connect ...` there",
                names.join(", "),
                names.join(",")
            ));
        },
    )?;
    bar.finish_and_clear();
    let names: Vec<&str> = remote.hosts().iter().map(|h| h.as_str()).collect();
    tracing::info!("remote hosts connected: {}", names.join(", "));
    Ok(Some(remote))
}

/// The TLS files of the configuration's `[zenoh]` table, relative to its file.
fn link_tls(
    config: &SessionConfig,
    path: Option<&Path>,
) -> anyhow::Result<Option<flexrec_link::TlsFiles>> {
    let base = path
        .and_then(|p| p.parent())
        .map(Path::to_path_buf)
        .unwrap_or_default();
    config.zenoh.tls(&base).with_context(|| match path {
        Some(p) => format!("{}", p.display()),
        None => "the configuration".into(),
    })
}

/// `flexrec host`: this host's devices for a session recorded on another host.
pub fn host(args: HostArgs) -> anyhow::Result<()> {
    let kinds: Vec<DeviceKind> = args.kinds.iter().map(|d| DeviceKind::from(*d)).collect();
    let config = load_config(args.config.as_deref())?;
    let tls = link_tls(&config, args.config.as_deref())?;
    // What the recorder sends this host is its plan (a document of some kilobytes) and the
    // link's own traffic: no message of it comes near 16 MiB.
    let mut link = flexrec_link::LinkConfig::new()
        .max_message_bytes(16 << 20)
        .tls(tls)
        .insecure(args.insecure);
    for endpoint in &args.connect {
        link = link.connect(endpoint);
    }
    let opts = flexrec_recorder::remote::HostOptions::new(kinds.clone(), link)
        .fetch_timeout(Duration::from_secs_f64(args.wait_s))
        .link_buffer(Duration::from_secs_f64(args.link_buffer_s));
    let stop = stop_flag()?;
    if let Some(dir) = &args.published_log {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let exe = ExeLauncher::current()?.published_log(args.published_log.clone());
    let bar = ProgressBar::new_spinner();
    bar.enable_steady_tick(Duration::from_millis(100));
    let names: Vec<&str> = kinds.iter().map(|k| k.as_str()).collect();
    let endpoints = args.connect.join(", ");
    let reports = flexrec_recorder::remote::run_host(&opts, &exe, &stop, |waited| {
        bar.set_message(format!(
            "{}: waiting for a session at {endpoints} ({:.0} of {:.0} s)",
            names.join(", "),
            waited.as_secs_f64(),
            args.wait_s
        ));
    });
    bar.finish_and_clear();
    let reports = reports?;
    let mut failed = Vec::new();
    for r in &reports {
        println!(
            "{}: {} in session {}; {} samples ({:.1} MB) sent up the link",
            r.device,
            r.exit.status,
            r.session,
            r.uplink.samples,
            r.uplink.bytes as f64 / 1e6
        );
        if !r.exit.success {
            failed.push(r.device.as_str());
        }
    }
    if !failed.is_empty() {
        anyhow::bail!("device(s) {} failed", failed.join(", "));
    }
    Ok(())
}

/// The session's closing line: its real-time factor and drops.
fn realtime_line(report: &flexrec_recorder::session::SessionReport, fast: bool) -> String {
    let pace = if fast {
        "as fast as the devices could"
    } else {
        "target 1.00x, 0 dropped"
    };
    match (report.realtime_factor(), report.streaming_wall_s()) {
        (Some(f), Some(wall)) => format!(
            "real time: {f:.2}x ({:.1} s of lab time recorded in {wall:.1} s), {} dropped ({pace})",
            report.lab_s,
            report.dropped()
        ),
        _ => "real time: unknown (no sample was recorded)".to_string(),
    }
}

/// Reads a session document from `path` (`-`: standard input).
fn read_document(path: &Path) -> anyhow::Result<SessionDocument> {
    let (bytes, name) = if path == Path::new("-") {
        let mut bytes = Vec::new();
        std::io::stdin()
            .read_to_end(&mut bytes)
            .context("reading the session document from standard input")?;
        (bytes, "stdin".to_string())
    } else {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        (bytes, path.display().to_string())
    };
    Ok(SessionDocument::from_json(&bytes, &name)?)
}

/// `flexrec device`.
pub fn device(args: DeviceArgs) -> anyhow::Result<()> {
    let kind = DeviceKind::from(args.kind);
    if !args.connect.is_empty() {
        return host(HostArgs {
            kinds: vec![args.kind],
            connect: args.connect,
            insecure: args.insecure,
            config: args.config,
            wait_s: 600.0,
            link_buffer_s: flexrec_recorder::remote::DEFAULT_LINK_BUFFER_S,
            published_log: None,
        });
    }
    let (doc, domain, mut wall_start, mut fast) = match (&args.plan, &args.domain) {
        (Some(plan), Some(domain)) => (read_document(plan)?, domain.clone(), None, false),
        _ => {
            let selector = args.join.as_deref().filter(|s| !s.is_empty());
            let record = flexrec_recorder::launcher::JoinRecord::find(selector)?;
            tracing::info!(
                "joining the session of process {} on bus domain {}, writing {}",
                record.pid,
                record.domain,
                record.out.display()
            );
            (
                record.session_document()?,
                record.domain.clone(),
                Some(record.wall_start_unix_ns),
                !record.realtime,
            )
        }
    };
    wall_start = args.wall_start_unix_ns.or(wall_start);
    fast |= args.fast;
    let parent = args
        .exit_with_parent
        .then(std::os::unix::process::parent_id);
    let mut options = flexrec_recorder::device::DeviceOptions::new(kind, doc, domain.clone())
        .realtime(!fast)
        .published_log(args.published_log.clone())
        .exit_with_parent(parent)
        .join(args.join.is_some());
    if args.join.is_some() {
        // Restarted by the session or joined by hand: the session's record on this host says
        // where the file holds this device's streams.
        if let Some(record) = flexrec_recorder::launcher::JoinRecord::of_domain(&domain) {
            options = options.resume_after(record.resume_of(kind));
        }
    }
    if let Some(w) = wall_start {
        options = options.wall_start_unix_ns(w);
    }
    let stop = stop_flag()?;
    let report = flexrec_recorder::device::run_device(&options, &stop).map_err(|e| match e {
        // Already names the device.
        flexrec_recorder::RecorderError::Device { .. } => anyhow::Error::from(e),
        e => anyhow::Error::from(e).context(format!("device {kind}")),
    })?;
    let total: u64 = report.published.values().sum();
    tracing::info!(
        "device {kind}: published {total} samples, max lag {:.3} s",
        report.max_lag_s
    );
    if report.skipped > 0 {
        tracing::info!(
            "device {kind}: joined late, {} samples due before it was ready were numbered and not sent",
            report.skipped
        );
    }
    Ok(())
}

/// `flexrec record`.
pub fn record_cmd(args: RecordArgs) -> anyhow::Result<()> {
    let stop = stop_flag()?;
    if args.from_play {
        return record_from_play(&args, &stop);
    }
    let planned = args.document.is_some() || args.plan.plan() != SessionPlan::default();
    let (doc, worlds) = match &args.document {
        Some(path) => {
            let doc = read_document(path)?;
            let worlds = doc.worlds()?;
            (doc, worlds)
        }
        None => SessionDocument::resolve(
            &args.plan.plan(),
            &DeviceKind::ALL,
            ChunkPolicy::default(),
            now_ns(),
        )?,
    };
    // Without a plan, the catalogue as real devices (and `flexrec play`) publish it: camera
    // streams best effort, not the waiting bus of a simulated session.
    let doc = if planned { doc } else { doc.lossless(false) };
    let options = if planned {
        flexrec_recorder::session::record_options(&doc, &worlds, &args.out, &args.domain)
    } else {
        tracing::info!(
            "no session plan: recording the catalogue's topics without session metadata, \
             calibration or static transforms (give --plan FILE for a session, --from-play for \
             what flexrec play plays)"
        );
        // The catalogue's streams and its latched topics: a session's writer writes
        // `/tf_static` itself, but `flexrec play` and a lab's own devices publish it on the
        // bus, once, and the bus keeps it for a recorder that subscribes later.
        let mut topics: Vec<flexrec_recorder::writer::RecordTopic> = doc.record_topics();
        for latched in flexrec_schemas::topics::latched_topics() {
            if !topics.iter().any(|t| t.topic == latched.name) {
                topics.push(flexrec_recorder::writer::RecordTopic {
                    topic: latched.name.clone(),
                    type_name: latched.type_name.clone(),
                    class: latched.class,
                    qos: latched.qos(),
                    lossless: false,
                    checked_device: None,
                });
            }
        }
        flexrec_recorder::writer::RecordOptions::from_topics(&args.out, &args.domain, topics)
            .chunk_policy(doc.writer)
    };
    let (options, live) = with_live(&args.live, options)?;
    let report = record(options, &stop, |s| {
        tracing::info!("{}", describe(s, &args.out))
    })?;
    let droppable = |topic: &str| {
        doc.streams
            .iter()
            .any(|s| s.topic == topic && s.droppable())
    };
    finish_record(&args.out, &report, &droppable, live);
    Ok(())
}

/// Starts the live view of `args` over `options`' topics and hands its tap to the writer.
fn with_live(
    args: &crate::live::LiveArgs,
    options: flexrec_recorder::writer::RecordOptions,
) -> anyhow::Result<(
    flexrec_recorder::writer::RecordOptions,
    Option<flexrec_live::LiveServer>,
)> {
    let live = crate::live::start(
        args,
        crate::live::tap_topics(&options),
        crate::live::statics(&options)?,
    )?;
    Ok(match live {
        Some(l) => (options.live_tap(l.tap), Some(l.server)),
        None => (options, None),
    })
}

/// Prints what a finished recording wrote and, per topic, what it lost.
fn finish_record(
    out: &Path,
    report: &flexrec_recorder::writer::RecordReport,
    droppable: &dyn Fn(&str) -> bool,
    live: Option<flexrec_live::LiveServer>,
) {
    let drops = drop_lines(&report.stats, droppable);
    println!(
        "wrote {} ({} messages, {} dropped)",
        out.display(),
        report.stats.messages_written,
        report
            .stats
            .streams
            .iter()
            .map(|s| s.transport_dropped + s.writer_dropped)
            .sum::<u64>()
    );
    for line in drops {
        println!("  {line}");
    }
    if let Some(server) = live {
        println!(
            "{}",
            crate::live::summary_line(report.live.as_ref(), &server.stop())
        );
    }
}

/// `flexrec record --from-play`: waits for a player's announcement, then records its topics
/// into a file that carries the played file's metadata and attachments and a replay record.
fn record_from_play(args: &RecordArgs, stop: &AtomicBool) -> anyhow::Result<()> {
    use flexrec_replay::play::{ANNOUNCEMENT, Announcement, REPLAY_METADATA, parse_qos};
    let domain = flexrec_bus::BusDomain::new(&args.domain)?;
    let transport = flexrec_bus::IoxTransport::new(&domain, "writer_listen")?;
    // Kept while recording: a player waiting for its recorders counts this listener.
    let listener = transport.announcement_listener(ANNOUNCEMENT)?;
    let started = std::time::Instant::now();
    let mut said: Option<std::time::Instant> = None;
    let bytes = loop {
        if let Some(bytes) = listener.try_take()? {
            break bytes;
        }
        if stop.load(Ordering::Relaxed) {
            anyhow::bail!(
                "stopped before a player announced itself on bus domain {}",
                args.domain
            );
        }
        if said.is_none_or(|t| t.elapsed() >= Duration::from_secs(2)) {
            said = Some(std::time::Instant::now());
            tracing::info!(
                "waiting for flexrec play on bus domain {} ({:.0} s)",
                args.domain,
                started.elapsed().as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let (announcement, attachments) = Announcement::from_bytes(&bytes)?;
    tracing::info!(
        "recording {} topics of {} played at {}x",
        announcement.topics.len(),
        announcement.source,
        announcement.rate
    );
    let status = flexrec_schemas::topics::STREAM_STATUS;
    let status_topic = status.name();
    let mut topics = Vec::new();
    for t in &announcement.topics {
        // The recorder writes its own delivery counters on this topic.
        if t.topic == status_topic {
            continue;
        }
        let qos = parse_qos(&t.qos).with_context(|| {
            format!(
                "play announcement: topic {} has QoS {:?} (expected reliable, best_effort or latched)",
                t.topic, t.qos
            )
        })?;
        topics.push(flexrec_recorder::writer::RecordTopic {
            topic: t.topic.clone(),
            type_name: t.type_name.clone(),
            class: t.class,
            qos,
            lossless: false,
            checked_device: None,
        });
    }
    let mut options =
        flexrec_recorder::writer::RecordOptions::from_topics(&args.out, &args.domain, topics);
    for (name, values) in announcement.copied_metadata() {
        options = options.metadata(name, values.clone());
    }
    options = options.metadata(REPLAY_METADATA, announcement.replay_metadata());
    for a in attachments {
        options = options.attachment(a);
    }
    let (options, live) = with_live(&args.live, options)?;
    let report = record(options, stop, |s| {
        tracing::info!("{}", describe(s, &args.out))
    })?;
    drop(listener);
    let droppable = |topic: &str| {
        announcement
            .topics
            .iter()
            .any(|t| t.topic == topic && t.class.droppable())
    };
    finish_record(&args.out, &report, &droppable, live);
    Ok(())
}
