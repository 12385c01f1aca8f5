//! `--live`: the live view of `flexrec session`, `flexrec record` and `flexrec play` (the
//! Foxglove WebSocket server of `flexrec-live`, fed by the recorder's live tap).

use anyhow::Context;
use flexrec_live::{LiveOptions, LiveServer, LiveSummary, StaticData};
use flexrec_recorder::writer::RecordOptions;
use flexrec_schemas::live::{LiveTap, TapOptions, TapReport, TapTopic, live_tap};
use flexrec_schemas::mcap_io::Qos;

/// The live view's options (shared by the commands that record or play).
#[derive(Debug, Clone, clap::Args)]
pub struct LiveArgs {
    /// Serve a live view while recording: a Foxglove WebSocket server (open it in Foxglove
    /// with "Open connection", Foxglove WebSocket, ws://ADDR:PORT) advertising every recorded
    /// topic with its ROS 2 schema, meshes as scenes, the calibration, the template mesh and
    /// /tf_static for clients that connect late. It reads what the writer has already
    /// written, never waits for a viewer and never makes the recording drop. Default address
    /// 127.0.0.1:8765 (this host only); another address, e.g. 0.0.0.0:8765, lets any host
    /// that reaches the port watch the session. With `flexrec play`, give the file first or
    /// write --live=ADDR:PORT (a bare --live would take the file for its address).
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = flexrec_live::DEFAULT_ADDR)]
    pub live: Option<String>,
    /// Clients the live view serves at once; more are refused (HTTP 503).
    #[arg(long, value_name = "N", default_value_t = 4, requires = "live")]
    pub live_clients: usize,
    /// Samples per second the live view forwards, per stream class or topic, as KEY=RATE
    /// (repeatable or comma-separated): KEY raw_image, depth, jpeg, camera_info, robot, mesh,
    /// timecode, meta or a topic (/robot/wrench); RATE a number, `all` or 0 (none). Defaults:
    /// raw_image, depth and camera_info 2, jpeg 5, robot 60, mesh 10, timecode and meta all.
    /// What the view skips is counted per topic in the file's flexrec.live record, apart from
    /// the recording's drops.
    #[arg(
        long,
        value_name = "KEY=RATE",
        value_delimiter = ',',
        requires = "live"
    )]
    pub live_rate: Vec<String>,
}

/// The tap's topics for the writer's topics, in its order.
pub fn tap_topics(options: &RecordOptions) -> Vec<TapTopic> {
    options
        .topics()
        .iter()
        .map(|t| TapTopic::new(&t.topic, &t.type_name, t.class, t.qos == Qos::Latched))
        .collect()
}

/// The static data of a recording's options: its `/tf_static` and attachments.
pub fn statics(options: &RecordOptions) -> anyhow::Result<StaticData> {
    let tf_static = match options.static_transforms() {
        Some((t, tf)) => Some((
            (*t).max(0) as u64,
            flexrec_schemas::cdr::encode(tf).context("encoding /tf_static for the live view")?,
        )),
        None => None,
    };
    Ok(StaticData {
        tf_static,
        attachments: options.attachments().to_vec(),
    })
}

/// The running live view: the tap goes to the writer, the server stays here.
pub struct Live {
    pub tap: LiveTap,
    pub server: LiveServer,
}

/// Starts the live view of `args` over `topics` (None without `--live`).
pub fn start(
    args: &LiveArgs,
    topics: Vec<TapTopic>,
    statics: StaticData,
) -> anyhow::Result<Option<Live>> {
    let Some(addr) = &args.live else {
        return Ok(None);
    };
    let addr = flexrec_live::parse_addr(addr)?;
    let mut tap_options = TapOptions::default();
    for spec in &args.live_rate {
        tap_options.rates.set(spec)?;
    }
    if !addr.ip().is_loopback() {
        tracing::warn!(
            "--live {addr}: any host that reaches this address can watch the session (no authentication)"
        );
    }
    let (tap, feed) = live_tap(topics, tap_options);
    let server = LiveServer::start(
        LiveOptions::new().addr(addr).max_clients(args.live_clients),
        feed,
        statics,
    )?;
    println!(
        "live view: ws://{} (Foxglove: Open connection, Foxglove WebSocket)",
        server.local_addr()
    );
    Ok(Some(Live { tap, server }))
}

/// The closing line of a live view: clients and what the tap forwarded and skipped.
pub fn summary_line(report: Option<&TapReport>, live: &LiveSummary) -> String {
    let tap = report.map(TapReport::total).unwrap_or_default();
    format!(
        "live view: {} client(s) served, {} refused, {} dropped for not reading; the tap forwarded {} of {} samples, skipped {} unwatched, {} over their live rate, {} while the view was behind (not recording drops; per topic in flexrec.live)",
        live.clients_served,
        live.clients_refused,
        live.clients_stalled,
        tap.forwarded,
        tap.offered,
        tap.unwatched,
        tap.decimated,
        tap.viewer_behind
    )
}
