//! `flexrec replay` (rerun inspection and plugins) and `flexrec play` (republish onto the bus).

use anyhow::{Context, bail};
use flexrec_replay::play::{self, PlayOptions};
use flexrec_replay::{InspectOptions, Replay, RerunTarget};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Arguments of `flexrec replay`.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("target").args(["rrd", "spawn", "connect"]).multiple(false)))]
pub struct ReplayArgs {
    /// The recording (MCAP).
    pub file: PathBuf,
    /// Write the rerun recording to this `.rrd` file.
    #[arg(long, value_name = "OUT.rrd")]
    pub rrd: Option<PathBuf>,
    /// How the `.rrd` messages are compressed: `auto` (LZ4 where it saves at least 10% of an
    /// entity's bytes: depth, clouds, meshes; noisy colour images and JPEGs are stored as they
    /// are), `lz4` (every message, as the rerun SDK does) or `off` (~1.5x the bytes).
    /// [default: auto]
    #[arg(long, requires = "rrd", value_name = "MODE")]
    pub rrd_compression: Option<flexrec_replay::rrd_sink::RrdCompression>,
    /// Same as `--rrd-compression off`.
    #[arg(long, requires = "rrd", conflicts_with = "rrd_compression")]
    pub rrd_uncompressed: bool,
    /// Spawn a rerun viewer and stream to it: `rerun` on PATH, else the one in the virtualenv
    /// `bash .ci/setup` creates ($FLEXREC_VENV/bin/rerun, default /var/tmp/flexrec-venv/bin/rerun).
    #[arg(long)]
    pub spawn: bool,
    /// Stream to a running rerun viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    #[arg(long, value_name = "URL")]
    pub connect: Option<String>,
    /// Run a plugin (repeatable): `stiffness`; `recon[:MODEL]` (the reconstruction model:
    /// a flexrec `.safetensors` model as `flexrec recon train` writes it, or an `.onnx` model
    /// following the contract of replay/recon/src/onnx.rs, run through the ONNX Runtime library,
    /// `pip install onnxruntime==1.31.1` or FLEXREC_ONNXRUNTIME=PATH/libonnxruntime.so; or an
    /// input's name, `robot`, `points`, `kinect`, ..., for that input's shipped model; default
    /// the shipped model for the file's inputs); `eval[:TOPIC]` (per-frame metrics of a mesh
    /// topic against the ground truth, default `/plugins/recon/mesh`).
    #[arg(long = "plugin", value_name = "NAME")]
    pub plugins: Vec<String>,
    /// Write a copy of the input with every plugin output added to this MCAP file.
    #[arg(long, value_name = "OUT.mcap")]
    pub out: Option<PathBuf>,
    /// Deproject every N-th depth pixel in each direction (1: every pixel).
    #[arg(
        long,
        visible_alias = "cloud-stride",
        value_name = "N",
        default_value_t = 4
    )]
    pub point_stride: usize,
    /// Do not deproject depth images to point clouds.
    #[arg(long)]
    pub no_clouds: bool,
    /// Threads of each worker pool (building point clouds, encoding the `.rrd`) [default: the
    /// number of cores, at most 8].
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Do not send the default viewer layout.
    #[arg(long)]
    pub no_blueprint: bool,
    #[command(flatten)]
    pub select: crate::tools_cmd::SelectArgs,
}

/// The plugin `spec` (`NAME` or `NAME:ARGUMENT`) for replaying `file`: `stiffness`,
/// `recon[:MODEL]` (a flexrec `.safetensors` model, an `.onnx` model, or `robot`, `points`,
/// `kinect`, ... for that input's shipped model; default: the shipped model for the inputs the
/// file has) or `eval[:TOPIC]` (default topic `/plugins/recon/mesh`).
pub fn plugin(
    spec: &str,
    file: &std::path::Path,
) -> anyhow::Result<Box<dyn flexrec_replay::plugin::Plugin>> {
    let (name, arg) = match spec.split_once(':') {
        Some((n, a)) => (n, Some(a)),
        None => (spec, None),
    };
    Ok(match name {
        "recon" => {
            let model = match arg {
                // `recon:KIND`: the shipped model of that input (a file of that name wins).
                Some(kind)
                    if !std::path::Path::new(kind).exists()
                        && let Ok(kind) = kind.parse::<flexrec_recon::model::InputKind>() =>
                {
                    flexrec_recon::plugin::shipped_model(kind)?
                }
                Some(path) => std::path::PathBuf::from(path),
                None => {
                    let head = flexrec_recon::recording::RecordingHead::read(file)?;
                    flexrec_recon::plugin::shipped_model(
                        flexrec_recon::plugin::default_model_kind(&head),
                    )?
                }
            };
            let source = flexrec_recon::plugin::ModelSource::load(&model, None)
                .with_context(|| format!("loading the model {}", model.display()))?;
            Box::new(flexrec_recon::plugin::ReconPlugin::for_file(file, source)?)
        }
        "eval" => Box::new(flexrec_recon::eval::EvalPlugin::for_file(file, arg)?),
        _ if arg.is_none() => flexrec_replay::builtin_plugin(name)?,
        _ => bail!("plugin {name} takes no argument (got `{spec}`)"),
    })
}

/// Runs `flexrec replay`; returns the pass summary (also used by the benchmark).
pub fn replay_run(
    args: &ReplayArgs,
    show_progress: bool,
) -> anyhow::Result<flexrec_replay::ReplaySummary> {
    let target = match (&args.rrd, args.spawn, &args.connect) {
        (Some(path), _, _) => Some(RerunTarget::Rrd {
            path: path.clone(),
            compression: if args.rrd_uncompressed {
                flexrec_replay::rrd_sink::RrdCompression::Off
            } else {
                args.rrd_compression.unwrap_or_default()
            },
            encode_threads: args.threads,
        }),
        (None, true, _) => Some(RerunTarget::Spawn),
        (None, false, Some(url)) => Some(RerunTarget::Connect(url.clone())),
        (None, false, None) => None,
    };
    if args.rrd.is_none() && (args.rrd_compression.is_some() || args.rrd_uncompressed) {
        bail!("--rrd-compression and --rrd-uncompressed apply to an .rrd file: give --rrd OUT.rrd");
    }
    if target.is_none() && args.plugins.is_empty() {
        bail!(
            "nothing to do: give --rrd, --spawn or --connect, and/or --plugin NAME [--out OUT.mcap]"
        );
    }
    if args.out.is_some() && args.plugins.is_empty() {
        bail!("--out writes plugin outputs: give at least one --plugin");
    }
    let mut replay = Replay::new(&args.file);
    if !args.select.is_all() {
        replay = replay.select(args.select.selection(&args.file)?);
    }
    if let Some(target) = &target {
        let stream = target
            .open("flexrec")
            .with_context(|| format!("replaying {}", args.file.display()))?;
        let mut options = InspectOptions::new()
            .point_stride(args.point_stride)
            .point_clouds(!args.no_clouds)
            .blueprint(!args.no_blueprint);
        if let Some(n) = args.threads {
            options = options.cloud_threads(n);
        }
        replay = replay.rerun(stream, options);
    }
    for name in &args.plugins {
        replay = replay.plugin(plugin(name, &args.file)?);
    }
    if let Some(out) = &args.out {
        replay = replay.out(out);
    }
    let total = std::fs::metadata(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?
        .len();
    let bar = crate::progress::bytes_bar(total, "replay");
    if !show_progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let summary = replay
        .run(&mut |p| bar.set_position(p.bytes_read))
        .with_context(|| format!("replaying {}", args.file.display()))?;
    bar.finish_and_clear();
    Ok(summary)
}

/// `flexrec replay`.
pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let summary = replay_run(&args, true)?;
    println!("messages:    {}", summary.messages);
    println!("duration:    {:.3} s", summary.session_duration_s());
    if let Some(stats) = &summary.inspect {
        println!(
            "rerun:       {} images, {} depth images, {} point clouds ({} coloured, {} points), {} meshes",
            stats.images,
            stats.depth_images,
            stats.point_clouds,
            stats.colored_point_clouds,
            stats.points,
            stats.meshes
        );
        if let Some(rrd) = &args.rrd {
            println!("rrd:         {}", rrd.display());
        }
    }
    for (name, frames, results) in &summary.plugins {
        println!("plugin {name}: {frames} frames");
        for (k, v) in results {
            println!("  {k}: {v}");
        }
    }
    if let Some(out) = &args.out {
        println!(
            "out:         {} ({} messages)",
            out.display(),
            summary.messages_written
        );
    }
    if let Some(reason) = summary.stopped {
        bail!(
            "{}: input is damaged; replayed {} messages up to the last good one: {reason}",
            args.file.display(),
            summary.messages
        );
    }
    Ok(())
}

/// Arguments of `flexrec play`.
#[derive(Debug, clap::Args)]
pub struct PlayArgs {
    /// The recording (MCAP).
    pub file: PathBuf,
    /// Playback speed as a multiple of the recorded rate.
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// Start again at the end, until Ctrl-C (or `--passes`). The bus sequence numbers go on
    /// across passes; the recorded log times and sequence numbers repeat.
    #[arg(long = "loop")]
    pub looped: bool,
    /// With `--loop`: stop after this many passes over the file [default: until Ctrl-C].
    #[arg(long, value_name = "N", requires = "looped")]
    pub passes: Option<u64>,
    /// Before the first sample, wait until N receivers have subscribed to the played topics and
    /// attached (the bus handshake), printing what it waits for [default: the receivers already
    /// subscribed and every `flexrec record --from-play` waiting on the domain; 0 does not wait
    /// for anyone new].
    #[arg(long, value_name = "N")]
    pub wait_for_subscribers: Option<usize>,
    /// Start at this LTC timecode (HH:MM:SS:FF) or this many seconds after the first message.
    #[arg(long, value_name = "TC")]
    pub start: Option<String>,
    /// End at this LTC timecode (HH:MM:SS:FF) or this many seconds after the first message.
    #[arg(long, value_name = "TC")]
    pub end: Option<String>,
    /// Only these topics.
    #[arg(long, num_args = 1..)]
    pub topics: Vec<String>,
    /// Bus domain to publish on.
    #[arg(long, default_value = play::DEFAULT_DOMAIN)]
    pub domain: String,
    /// After the last message, stay on the bus until Ctrl-C: the latched topics' newest samples
    /// (`/tf_static`) and the announcement stay there for a recorder that starts later. Without
    /// it they end with the player, and a recorder started afterwards gets nothing.
    #[arg(long)]
    pub hold: bool,
    #[command(flatten)]
    pub live: crate::live::LiveArgs,
}

/// Builds the play options of `args` (bounds need the file's first log time and frame rate).
pub fn play_options(args: &PlayArgs) -> anyhow::Result<PlayOptions> {
    let mut options = PlayOptions::new()
        .rate(args.rate)
        .looped(args.looped)
        .hold(args.hold);
    if let Some(n) = args.passes {
        options = options.passes(n);
    }
    if let Some(n) = args.wait_for_subscribers {
        options = options.wait_for_subscribers(n);
    }
    if !args.topics.is_empty() {
        options = options.topics(args.topics.clone());
    }
    if args.start.is_some() || args.end.is_some() {
        let (first, rate) = first_time_and_rate(&args.file)?;
        if let Some(s) = &args.start {
            options = options.start_ns(crate::tools_cmd::bound_ns("--start", s, first, rate)?);
        }
        if let Some(e) = &args.end {
            options = options.end_ns(crate::tools_cmd::bound_ns("--end", e, first, rate)?);
        }
    }
    Ok(options)
}

/// The file's first log time and its LTC frame rate (`flexrec.session` `ltc_fps`, 30 when the
/// file does not say).
fn first_time_and_rate(path: &std::path::Path) -> anyhow::Result<(u64, flexrec_sync::FrameRate)> {
    use flexrec_schemas::mcap_io::{FileEvent, McapReader, SESSION_METADATA};
    let reader = McapReader::open(path)?;
    let mut fps = flexrec_sync::FrameRate::Fps30;
    for event in reader.events()? {
        match event? {
            FileEvent::Metadata { name, values } if name == SESSION_METADATA => {
                if let Some(f) = values.get("ltc_fps").and_then(|v| v.parse().ok()) {
                    fps = f;
                }
            }
            FileEvent::Message(m) => return Ok((m.log_time_ns, fps)),
            _ => {}
        }
    }
    bail!("{}: no messages", path.display())
}

/// `flexrec play`.
pub fn play_cmd(args: PlayArgs) -> anyhow::Result<()> {
    let options = play_options(&args)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let mut count = 0u64;
    let mut live_server = None;
    let summary = play::play_with_tap(
        &args.file,
        &args.domain,
        &options,
        &stop,
        &mut |_, _| count += 1,
        &mut |plan| {
            let topics = plan
                .topics
                .iter()
                .map(|(topic, t)| {
                    flexrec_schemas::live::TapTopic::new(
                        topic,
                        &t.type_name,
                        t.class,
                        t.qos == flexrec_schemas::mcap_io::Qos::Latched,
                    )
                })
                .collect();
            let statics = flexrec_live::StaticData {
                tf_static: None,
                attachments: plan.attachments.clone(),
            };
            let live =
                crate::live::start(&args.live, topics, statics).map_err(|e| format!("{e:#}"))?;
            Ok(live.map(|l| {
                live_server = Some(l.server);
                l.tap
            }))
        },
    )
    .with_context(|| format!("playing {}", args.file.display()))?;
    if let Some(server) = live_server {
        println!(
            "{}",
            crate::live::summary_line(summary.live.as_ref(), &server.stop())
        );
    }
    println!(
        "published {} samples on domain {} in {} pass(es); timing error p50 {:.0} us, p99 {:.0} us",
        summary.published,
        args.domain,
        summary.passes,
        summary.timing_error_quantile_us(0.5).unwrap_or(0.0),
        summary.timing_error_quantile_us(0.99).unwrap_or(0.0)
    );
    if let Some(reason) = summary.stopped {
        bail!(
            "{}: input is damaged; stopped at the last good message: {reason}",
            args.file.display()
        );
    }
    Ok(())
}
