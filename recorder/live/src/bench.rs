//! `flexrec bench live`: what a connected live client costs the recording. Records the default
//! rig's session (as `flexrec session` does, device processes paced to wall-clock time) without
//! a live view and with one that a client watches (subscribed to every channel, reading all it
//! is sent), alternating, and reports per run the session's CPU (its process tree, less the
//! client's own thread), the writer's publish-to-written latency p50/p99 and the drops; the
//! targets: no drop added, p99 within 10% of the runs without.

use crate::{LiveOptions, LiveServer, Result, StaticData};
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_recorder::config::SessionConfig;
use flexrec_recorder::document::SessionDocument;
use flexrec_recorder::launcher::DeviceLauncher;
use flexrec_recorder::session::{SessionOptions, record_options, run_session};
use flexrec_schemas::live::{TapOptions, TapTopic, live_tap};
use flexrec_schemas::mcap_io::Qos;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Options of [`live_bench`].
#[derive(Debug, Clone)]
pub struct LiveBenchOptions {
    runs: u32,
    sequences: u32,
    dir: Option<PathBuf>,
}

impl Default for LiveBenchOptions {
    fn default() -> Self {
        Self {
            runs: 2,
            sequences: 1,
            dir: None,
        }
    }
}

impl LiveBenchOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Sessions of each kind (without, with a client), alternating. Default: 2.
    pub fn runs(mut self, n: u32) -> Self {
        self.runs = n.max(1);
        self
    }
    /// Sequences per session. Default: 1.
    pub fn sequences(mut self, n: u32) -> Self {
        self.sequences = n.max(1);
        self
    }
    /// Directory of the recordings (each removed once measured). Default: a fresh one under
    /// the system temporary directory.
    pub fn dir(mut self, dir: Option<PathBuf>) -> Self {
        self.dir = dir;
        self
    }
}

/// One session of the bench.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveCase {
    /// With a live view and a client.
    pub live: bool,
    /// Lab time recorded, s.
    pub lab_s: f64,
    /// CPU seconds of the session's process tree per lab second, less the client's thread.
    pub cpu_per_lab_s: Option<f64>,
    /// Publish-to-written latency quantiles, s.
    pub p50_s: Option<f64>,
    /// See `p50_s`.
    pub p99_s: Option<f64>,
    /// Samples dropped on the bus or by the writer.
    pub dropped: u64,
    /// Messages the client received (live runs).
    pub client_messages: u64,
    /// Payload bytes the client received, MB.
    pub client_mb: f64,
    /// Samples the tap forwarded and skipped.
    pub tap_forwarded: u64,
    /// See `tap_forwarded`.
    pub tap_skipped: u64,
}

fn process_tree_cpu_s() -> Option<f64> {
    Some(flexrec_base::cpu::process_cpu_s()? + flexrec_base::cpu::children_cpu_s()?)
}

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// What the client thread saw: messages, bytes, and its own CPU seconds.
type ClientFigures = (u64, u64, f64);

/// A client of the live view at `addr`: subscribes to every channel it is advertised and reads
/// until `stop`; on its own thread with its own runtime.
fn spawn_client(
    addr: std::net::SocketAddr,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<ClientFigures>> {
    std::thread::Builder::new()
        .name("bench-client".into())
        .spawn(move || {
            let figures = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map(|rt| rt.block_on(client(addr, stop)))
                .unwrap_or((0, 0));
            let cpu = flexrec_base::cpu::thread_cpu_s().unwrap_or(0.0);
            (figures.0, figures.1, cpu)
        })
}

async fn client(addr: std::net::SocketAddr, stop: Arc<AtomicBool>) -> (u64, u64) {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let Ok(mut request) = format!("ws://{addr}").into_client_request() else {
        return (0, 0);
    };
    request.headers_mut().insert(
        "sec-websocket-protocol",
        tokio_tungstenite::tungstenite::http::HeaderValue::from_static("foxglove.sdk.v1"),
    );
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(request).await else {
        tracing::warn!("bench live: the client could not connect to {addr}");
        return (0, 0);
    };
    let (mut messages, mut bytes) = (0u64, 0u64);
    let mut next_sub = 1u32;
    while !stop.load(Ordering::Relaxed) {
        let next = tokio::time::timeout(std::time::Duration::from_millis(100), ws.next()).await;
        let msg = match next {
            Err(_) => continue,
            Ok(None) | Ok(Some(Err(_))) => break,
            Ok(Some(Ok(m))) => m,
        };
        match msg {
            Message::Binary(b) => {
                messages += 1;
                bytes += b.len() as u64;
            }
            Message::Text(t) => {
                let Ok(op) = serde_json::from_str::<serde_json::Value>(t.as_str()) else {
                    continue;
                };
                if op["op"] == "advertise" {
                    let subs: Vec<serde_json::Value> = op["channels"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|c| c["id"].as_u64())
                        .map(|id| {
                            next_sub += 1;
                            serde_json::json!({"id": next_sub, "channelId": id})
                        })
                        .collect();
                    let sub = serde_json::json!({"op": "subscribe", "subscriptions": subs});
                    if ws
                        .send(Message::Text(sub.to_string().into()))
                        .await
                        .is_err()
                    {
                        break;
                    }
                }
            }
            _ => {}
        }
    }
    let _ = ws.close(None).await;
    (messages, bytes)
}

fn run_case(
    live: bool,
    sequences: u32,
    dir: &std::path::Path,
    launcher: &dyn DeviceLauncher,
) -> Result<LiveCase> {
    let config = SessionConfig::default();
    let mut plan = config.plan();
    plan.sequences = Some(sequences);
    let (doc, worlds) = SessionDocument::resolve(
        &plan,
        &config.devices.enabled(),
        config.chunk_policy(),
        now_ns(),
    )?;
    let out = dir.join(format!(
        "live-{}.mcap",
        if live { "with" } else { "without" }
    ));
    flexrec_recorder::session::check_disk_space(&doc, &out)?;
    let cpu_before = process_tree_cpu_s();
    let mut options = SessionOptions::new(doc.clone(), &out);
    let stop_client = Arc::new(AtomicBool::new(false));
    let mut running = None;
    if live {
        let preview = record_options(&doc, &worlds, &out, "bench");
        let topics = preview
            .topics()
            .iter()
            .map(|t| TapTopic::new(&t.topic, &t.type_name, t.class, t.qos == Qos::Latched))
            .collect();
        let tf_static = match preview.static_transforms() {
            Some((t, tf)) => Some(((*t).max(0) as u64, flexrec_schemas::cdr::encode(tf)?)),
            None => None,
        };
        let (tap, feed) = live_tap(topics, TapOptions::default());
        let server = LiveServer::start(
            LiveOptions::new().addr(crate::parse_addr("127.0.0.1:0")?),
            feed,
            StaticData {
                tf_static,
                attachments: preview.attachments().to_vec(),
            },
        )?;
        let client = spawn_client(server.local_addr(), stop_client.clone()).map_err(|source| {
            crate::LiveError::Start {
                what: "the bench client",
                source,
            }
        })?;
        options = options.live_tap(tap);
        running = Some((server, client));
    }
    let stop = AtomicBool::new(false);
    let report = run_session(&options, &worlds, launcher, &stop, |_| {})?;
    stop_client.store(true, Ordering::Relaxed);
    let (client_messages, client_bytes, client_cpu) = match running {
        Some((server, client)) => {
            let figures = client.join().unwrap_or((0, 0, 0.0));
            let _ = server.stop();
            figures
        }
        None => (0, 0, 0.0),
    };
    let cpu_s = process_tree_cpu_s()
        .zip(cpu_before)
        .map(|(a, b)| a - b - client_cpu);
    let _ = std::fs::remove_file(&out);
    let stats = &report.record.stats;
    let tap = report
        .record
        .live
        .as_ref()
        .map(|r| r.total())
        .unwrap_or_default();
    Ok(LiveCase {
        live,
        lab_s: report.lab_s,
        cpu_per_lab_s: cpu_s
            .filter(|_| report.lab_s > 0.0)
            .map(|c| c / report.lab_s),
        p50_s: stats.latency.quantile_s(0.5),
        p99_s: stats.latency.quantile_s(0.99),
        dropped: report.dropped(),
        client_messages,
        client_mb: client_bytes as f64 / 1e6,
        tap_forwarded: tap.forwarded,
        tap_skipped: tap.skipped(),
    })
}

/// Runs `flexrec bench live` (see the module documentation); `progress` hears of each run.
pub fn live_bench(
    opts: &LiveBenchOptions,
    launcher: &dyn DeviceLauncher,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    let dir = match &opts.dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("flexrec-bench-live-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).map_err(|source| crate::LiveError::Start {
        what: "the bench directory",
        source,
    })?;
    let mut cases = Vec::new();
    let mut failure = None;
    for k in 0..opts.runs * 2 {
        // A B B A ...: neither kind always runs first on a machine whose load drifts.
        let live = (k % 4 == 1) || (k % 4 == 2);
        progress(&format!(
            "run {}/{}: the default rig {} ...",
            k + 1,
            opts.runs * 2,
            if live {
                "with a live client"
            } else {
                "without a live view"
            }
        ));
        match run_case(live, opts.sequences, &dir, launcher) {
            Ok(c) => cases.push(c),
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
    Ok(live_report(&cases, opts.sequences))
}

fn median(values: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = values.collect();
    flexrec_base::bench::quantile(&v, 0.5)
}

/// The report of [`live_bench`].
pub fn live_report(cases: &[LiveCase], sequences: u32) -> Report {
    let mut report = Report::new("bench live");
    let sec = report.section(format!(
        "the default rig, {sequences} sequence(s) per session, paced to wall-clock time, without a live view and with one a client watches (every channel subscribed, all read)"
    ));
    sec.text(format!(
        "{:<9} {:>7} {:>14} {:>9} {:>9} {:>8} {:>10} {:>9} {:>11} {:>9}",
        "live",
        "lab s",
        "CPU-s / lab-s",
        "p50 ms",
        "p99 ms",
        "dropped",
        "client msg",
        "client MB",
        "forwarded",
        "skipped"
    ));
    let ms = |s: Option<f64>| s.map_or("-".into(), |s| format!("{:.2}", s * 1e3));
    for c in cases {
        sec.text(format!(
            "{:<9} {:>7.1} {:>14} {:>9} {:>9} {:>8} {:>10} {:>9.1} {:>11} {:>9}",
            if c.live { "client" } else { "none" },
            c.lab_s,
            c.cpu_per_lab_s.map_or("-".into(), |f| format!("{f:.2}")),
            ms(c.p50_s),
            ms(c.p99_s),
            c.dropped,
            c.client_messages,
            c.client_mb,
            c.tap_forwarded,
            c.tap_skipped
        ));
    }
    sec.text(
        "CPU: the session's process tree (devices, writer, live view) less the client's own thread; p50/p99: publish-to-written latency of every sample (the writer's histogram)",
    );
    let of = |live: bool| cases.iter().filter(move |c| c.live == live);
    let p99_without = median(of(false).filter_map(|c| c.p99_s));
    let p99_with = median(of(true).filter_map(|c| c.p99_s));
    let cpu_without = median(of(false).filter_map(|c| c.cpu_per_lab_s));
    let cpu_with = median(of(true).filter_map(|c| c.cpu_per_lab_s));
    let dropped_without: u64 = of(false).map(|c| c.dropped).sum();
    let dropped_with: u64 = of(true).map(|c| c.dropped).sum();
    let client_messages: u64 = of(true).map(|c| c.client_messages).sum();
    let ratio = p99_with.zip(p99_without).map(|(a, b)| a / b);
    let cpu_added = cpu_with.zip(cpu_without).map(|(a, b)| a - b);
    sec.figure(
        Figure::maybe(
            "publish-to-written p99 with a live client / without (medians)",
            ratio,
            "x",
            "a run recorded no sample",
        )
        .target(Target::AtMost(1.10)),
    )
    .figure(
        Figure::new(
            "samples dropped with a live client, over those without",
            dropped_with.saturating_sub(dropped_without) as f64,
            "",
        )
        .target(Target::AtMost(0.0)),
    )
    .figure(Figure::maybe(
        "CPU added by the live view (medians)",
        cpu_added,
        "CPU-s / lab-s",
        "/proc not readable",
    ))
    .figure(
        Figure::new("messages the clients received", client_messages as f64, "")
            .target(Target::AtLeast(1.0)),
    );
    report
}
