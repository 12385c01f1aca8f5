//! The live view of a recording: a Foxglove WebSocket server (Foxglove's own SDK, the
//! `foxglove` crate) fed by the recorder's live tap ([`flexrec_schemas::live`]).
//!
//! Every topic of the tap is advertised with its ROS 2 schema (`ros2msg` text from the
//! project's registry, messages `cdr` as written into the file), so the Foxglove app shows the
//! images, depth and plots as they are; a `flexrec_msgs/TriangleMesh` topic is also sent as a
//! `foxglove.SceneUpdate` on `<topic>/scene`, and the template mesh (the recording's
//! `template_<object>.obj`) on `/flexrec/template_mesh`. Latched data (`/tf_static`, the
//! calibration on `/flexrec/calibration` as JSON, the template) reaches a client as soon as it
//! subscribes.
//!
//! The SDK accepts every connection, so clients reach it through flexrec's own gate: a TCP
//! listener on the live address that forwards at most [`LiveOptions::max_clients`] connections
//! to the SDK's server (bound on the loopback interface, port chosen by the OS) and answers
//! the others `503` at once. A client that stops reading for [`LiveOptions::stall`] is
//! disconnected; one that sends garbage is the SDK's to refuse. Nothing here reaches back into
//! the recording: the tap it reads never waits for it.

pub mod bench;
mod error;
pub mod scene;

pub use error::{LiveError, Result};

use flexrec_schemas::RosMessage;
use flexrec_schemas::live::{FeedControl, LiveFeed, LiveSample, TapClosed};
use flexrec_schemas::mcap_io::Attachment;
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{ChannelId, Context, Encode, PartialMetadata, RawChannel, Schema};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// Foxglove's own default address, where the app looks first.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// The latched channel of the calibration (`calibration.json`, JSON messages).
pub const CALIBRATION_TOPIC: &str = "/flexrec/calibration";

/// The latched channel of the template mesh (`foxglove.SceneUpdate`).
pub const TEMPLATE_TOPIC: &str = "/flexrec/template_mesh";

/// The suffix of a mesh topic's scene channel (`/mvs/mesh` -> `/mvs/mesh/scene`).
pub const SCENE_SUFFIX: &str = "/scene";

/// What the server answers a connection over the client bound, before closing it.
const BUSY_RESPONSE: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nConnection: close\r\nContent-Length: 46\r\n\r\nflexrec live view: too many clients connected\n";

/// Parses `ADDR:PORT` (an IP address; port 0 lets the OS choose).
pub fn parse_addr(value: &str) -> Result<SocketAddr> {
    value.trim().parse().map_err(|_| LiveError::Address {
        value: value.to_string(),
    })
}

/// Options of [`LiveServer::start`].
#[derive(Debug, Clone)]
pub struct LiveOptions {
    addr: SocketAddr,
    max_clients: usize,
    stall: Duration,
    backlog: usize,
    name: String,
}

impl Default for LiveOptions {
    fn default() -> Self {
        Self {
            addr: parse_addr(DEFAULT_ADDR).expect("a valid default"),
            max_clients: 4,
            stall: Duration::from_secs(5),
            backlog: 128,
            name: "flexrec".into(),
        }
    }
}

impl LiveOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Where clients connect. Default: [`DEFAULT_ADDR`] (this host only).
    pub fn addr(mut self, addr: SocketAddr) -> Self {
        self.addr = addr;
        self
    }
    /// Clients connected at once; more are refused (`503`). Default: 4.
    pub fn max_clients(mut self, n: usize) -> Self {
        self.max_clients = n.max(1);
        self
    }
    /// How long a client may leave what it was sent unread before it is disconnected.
    /// Default: 5 s.
    pub fn stall(mut self, stall: Duration) -> Self {
        self.stall = stall;
        self
    }
    /// Messages the SDK queues per client before it drops the oldest. Default: 128.
    pub fn backlog(mut self, n: usize) -> Self {
        self.backlog = n.max(1);
        self
    }
    /// The server name clients show. Default: `flexrec`.
    pub fn name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }
}

/// What the live view advertises besides the tap's topics: the static transforms (CDR
/// `tf2_msgs/TFMessage`, with their log time) when they are not one of the tap's topics, and
/// the recording's attachments (`calibration.json`, `template_<object>.obj`).
#[derive(Debug, Clone, Default)]
pub struct StaticData {
    /// `/tf_static` as written into the file: log time, ns, and CDR payload.
    pub tf_static: Option<(u64, Vec<u8>)>,
    /// The recording's attachments.
    pub attachments: Vec<Attachment>,
}

/// What the live view did, at its end.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveSummary {
    /// Connections forwarded to the server.
    pub clients_served: u64,
    /// Connections refused (over the client bound).
    pub clients_refused: u64,
    /// Connections dropped for leaving what they were sent unread.
    pub clients_stalled: u64,
    /// Most clients connected at once.
    pub peak_clients: u64,
    /// Samples handed to the server (for every subscribed client).
    pub samples_sent: u64,
    /// Mesh samples that did not make a scene (a malformed mesh).
    pub bad_meshes: u64,
}

#[derive(Debug, Default)]
struct GateStats {
    active: AtomicUsize,
    served: AtomicU64,
    refused: AtomicU64,
    stalled: AtomicU64,
    peak: AtomicU64,
}

/// What a channel of the server carries.
#[derive(Debug, Clone, Copy)]
enum Route {
    /// Tap topic `i`, as recorded.
    Topic(usize),
    /// The scene made of tap topic `i` (a mesh).
    Scene(usize),
    /// Static data only.
    Static,
}

/// The newest message of each latched channel (log time, payload), for late subscribers.
type Latched = Arc<Mutex<HashMap<ChannelId, (u64, Vec<u8>)>>>;

struct Listener {
    routes: HashMap<ChannelId, Route>,
    channels: HashMap<ChannelId, Arc<RawChannel>>,
    latched: Latched,
    control: FeedControl,
}

impl Listener {
    fn tap_index(&self, channel: ChannelId) -> Option<usize> {
        match self.routes.get(&channel)? {
            Route::Topic(i) | Route::Scene(i) => Some(*i),
            Route::Static => None,
        }
    }
}

impl ServerListener for Listener {
    fn on_subscribe(&self, client: Client, channel: ChannelView<'_>) {
        if let Some(i) = self.tap_index(channel.id()) {
            self.control.watch(i);
        }
        let newest = self
            .latched
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&channel.id())
            .cloned();
        if let (Some((log_time, payload)), Some(ch)) = (newest, self.channels.get(&channel.id())) {
            ch.log_with_meta_to_sink(
                &payload,
                PartialMetadata {
                    log_time: Some(log_time),
                },
                client.sink_id(),
            );
        }
    }

    fn on_unsubscribe(&self, _client: Client, channel: ChannelView<'_>) {
        if let Some(i) = self.tap_index(channel.id()) {
            self.control.unwatch(i);
        }
    }
}

/// The running live view (see the [crate](self) documentation).
#[derive(Debug)]
pub struct LiveServer {
    addr: SocketAddr,
    runtime: Option<tokio::runtime::Runtime>,
    server: Option<foxglove::WebSocketServerHandle>,
    feed_thread: Option<std::thread::JoinHandle<(u64, u64)>>,
    stop: Arc<AtomicBool>,
    gate: Arc<GateStats>,
    control: FeedControl,
    /// The SDK's context of the channels: its server and channels hold it weakly, so it lives
    /// as long as the live view.
    _context: Arc<Context>,
}

fn foxglove_err(what: impl Into<String>) -> impl FnOnce(foxglove::FoxgloveError) -> LiveError {
    let what = what.into();
    move |source| LiveError::Foxglove { what, source }
}

/// A channel of `M`, a Foxglove message type, on `topic`.
fn typed_channel<M: Encode>(ctx: &Arc<Context>, topic: &str) -> Result<Arc<RawChannel>> {
    ctx.channel_builder(topic)
        .schema(M::get_schema())
        .message_encoding(M::get_message_encoding())
        .build_raw()
        .map_err(foxglove_err(topic))
}

fn encoded<M: Encode>(msg: &M) -> Vec<u8> {
    let mut buf = Vec::with_capacity(msg.encoded_len().unwrap_or(1024));
    // Encoding into a growing vector has no size limit to fail on.
    let _ = msg.encode(&mut buf);
    buf
}

impl LiveServer {
    /// Starts the server on `options`' address, advertising `feed`'s topics and `statics`,
    /// and a thread that hands the feed's samples to it.
    pub fn start(options: LiveOptions, feed: LiveFeed, statics: StaticData) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("live-ws")
            .enable_all()
            .build()
            .map_err(|source| LiveError::Start {
                what: "the live view's runtime",
                source,
            })?;
        // The gate's listener first: a taken address fails before anything else starts.
        let gate_listener =
            runtime
                .block_on(TcpListener::bind(options.addr))
                .map_err(|source| LiveError::Bind {
                    addr: options.addr,
                    source,
                })?;
        let addr = gate_listener
            .local_addr()
            .map_err(|source| LiveError::Bind {
                addr: options.addr,
                source,
            })?;

        let ctx = Context::new();
        let topics = feed.topics().to_vec();
        let mut routes = HashMap::new();
        let mut channels: HashMap<ChannelId, Arc<RawChannel>> = HashMap::new();
        let mut by_topic: Vec<Option<Arc<RawChannel>>> = vec![None; topics.len()];
        let mut scene_of: Vec<Option<Arc<RawChannel>>> = vec![None; topics.len()];
        let latched: Latched = Arc::default();
        for (i, t) in topics.iter().enumerate() {
            let schema = match flexrec_schemas::registry::schema_text(&t.type_name) {
                Ok(text) => text,
                Err(e) => {
                    tracing::warn!(
                        "live view: {} is not advertised: no schema for {} ({e})",
                        t.topic,
                        t.type_name
                    );
                    continue;
                }
            };
            let ch = ctx
                .channel_builder(&t.topic)
                .schema(Schema::new(&t.type_name, "ros2msg", schema.into_bytes()))
                .message_encoding("cdr")
                .build_raw()
                .map_err(foxglove_err(&t.topic))?;
            routes.insert(ch.id(), Route::Topic(i));
            channels.insert(ch.id(), ch.clone());
            by_topic[i] = Some(ch);
            if t.type_name == flexrec_schemas::flexrec_msgs::TriangleMesh::TYPE_NAME {
                let topic = format!("{}{SCENE_SUFFIX}", t.topic);
                let scene = typed_channel::<foxglove::messages::SceneUpdate>(&ctx, &topic)?;
                routes.insert(scene.id(), Route::Scene(i));
                channels.insert(scene.id(), scene.clone());
                scene_of[i] = Some(scene);
            }
        }
        // Static data: /tf_static (unless the tap carries it, then as the tap's newest), the
        // calibration and the template.
        let mut add_static = |ch: Arc<RawChannel>, log_time: u64, payload: Vec<u8>| {
            routes.entry(ch.id()).or_insert(Route::Static);
            latched
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .insert(ch.id(), (log_time, payload));
            channels.insert(ch.id(), ch);
        };
        if let Some((log_time, cdr)) = &statics.tf_static {
            let tf = flexrec_schemas::topics::TF_STATIC;
            let ch = match topics.iter().position(|t| t.topic == tf.name()) {
                Some(i) if by_topic[i].is_some() => by_topic[i].clone().expect("checked"),
                _ => ctx
                    .channel_builder(tf.name())
                    .schema(Schema::new(
                        tf.type_name(),
                        "ros2msg",
                        flexrec_schemas::tf2_msgs::TFMessage::schema_text().into_bytes(),
                    ))
                    .message_encoding("cdr")
                    .build_raw()
                    .map_err(foxglove_err(tf.name()))?,
            };
            add_static(ch, *log_time, cdr.clone());
        }
        let calibration = statics
            .attachments
            .iter()
            .find(|a| a.name == "calibration.json");
        let mut rest = None;
        if let Some(a) = calibration {
            let value: serde_json::Value =
                serde_json::from_slice(&a.data).map_err(|e| LiveError::Attachment {
                    name: a.name.clone(),
                    reason: format!("not JSON: {e}"),
                })?;
            rest = scene::rest_pose(&value);
            let ch = ctx
                .channel_builder(CALIBRATION_TOPIC)
                .message_encoding("json")
                .build_raw()
                .map_err(foxglove_err(CALIBRATION_TOPIC))?;
            add_static(ch, a.log_time_ns, a.data.clone());
        }
        if let Some(a) = statics
            .attachments
            .iter()
            .find(|a| a.name.starts_with("template_") && a.name.ends_with(".obj"))
        {
            let scene = scene::template_scene(
                &a.data,
                flexrec_schemas::lab::WORLD_FRAME,
                rest,
                a.log_time_ns,
            )
            .map_err(|reason| LiveError::Attachment {
                name: a.name.clone(),
                reason,
            })?;
            let ch = typed_channel::<foxglove::messages::SceneUpdate>(&ctx, TEMPLATE_TOPIC)?;
            add_static(ch, a.log_time_ns, encoded(&scene));
        }
        for (i, t) in topics.iter().enumerate() {
            if t.latched
                && let Some(ch) = &by_topic[i]
            {
                routes.insert(ch.id(), Route::Topic(i));
            }
        }

        let control = feed.control();
        control.note("address", addr.to_string());
        control.note("max_clients", options.max_clients.to_string());
        let listener = Arc::new(Listener {
            routes,
            channels,
            latched: latched.clone(),
            control: control.clone(),
        });
        let server = runtime
            .block_on(
                ctx.websocket_server()
                    .name(&options.name)
                    .bind("127.0.0.1", 0)
                    .message_backlog_size(options.backlog)
                    .listener(listener)
                    .start(),
            )
            .map_err(foxglove_err("the WebSocket server"))?;
        let inner: SocketAddr = SocketAddr::from(([127, 0, 0, 1], server.port()));
        let gate = Arc::new(GateStats::default());
        let stop = Arc::new(AtomicBool::new(false));
        runtime.spawn(run_gate(
            gate_listener,
            inner,
            options.clone(),
            gate.clone(),
            control.clone(),
        ));

        let feed_stop = stop.clone();
        let feed_thread = std::thread::Builder::new()
            .name("live-feed".into())
            .spawn(move || {
                run_feed(
                    feed,
                    &by_topic,
                    &scene_of,
                    &latched,
                    &topics_latched(&topics),
                    &feed_stop,
                )
            })
            .map_err(|source| LiveError::Start {
                what: "the live-feed thread",
                source,
            })?;
        tracing::info!(
            "live view on ws://{addr} (Foxglove: Open connection, Foxglove WebSocket; at most {} clients)",
            options.max_clients
        );
        Ok(Self {
            addr,
            runtime: Some(runtime),
            server: Some(server),
            feed_thread: Some(feed_thread),
            stop,
            gate,
            control,
            _context: ctx,
        })
    }

    /// The address clients connect to (the port the OS chose for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.gate.active.load(Ordering::Relaxed)
    }

    /// Stops the server (its feed thread first ends with the tap) and says what it did.
    pub fn stop(mut self) -> LiveSummary {
        self.finish()
    }

    fn finish(&mut self) -> LiveSummary {
        self.stop.store(true, Ordering::Relaxed);
        let (samples_sent, bad_meshes) = self
            .feed_thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default();
        if let Some(server) = self.server.take() {
            drop(server.stop());
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(1));
        }
        let summary = LiveSummary {
            clients_served: self.gate.served.load(Ordering::Relaxed),
            clients_refused: self.gate.refused.load(Ordering::Relaxed),
            clients_stalled: self.gate.stalled.load(Ordering::Relaxed),
            peak_clients: self.gate.peak.load(Ordering::Relaxed),
            samples_sent,
            bad_meshes,
        };
        note_gate(&self.control, &self.gate);
        summary
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        if self.runtime.is_some() {
            self.finish();
        }
    }
}

fn topics_latched(topics: &[flexrec_schemas::live::TapTopic]) -> Vec<bool> {
    topics.iter().map(|t| t.latched).collect()
}

/// Hands the feed's samples to their channels until the tap ends or `stop` is set; returns the
/// samples sent and the meshes that made no scene.
fn run_feed(
    feed: LiveFeed,
    by_topic: &[Option<Arc<RawChannel>>],
    scene_of: &[Option<Arc<RawChannel>>],
    latched: &Latched,
    is_latched: &[bool],
    stop: &AtomicBool,
) -> (u64, u64) {
    let mut sent = 0u64;
    let mut bad = 0u64;
    let mut warned = vec![false; by_topic.len()];
    while !stop.load(Ordering::Relaxed) {
        let sample: LiveSample = match feed.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(TapClosed) => break,
        };
        let i = sample.topic;
        let meta = PartialMetadata {
            log_time: Some(sample.log_time_ns),
        };
        if let Some(ch) = by_topic.get(i).and_then(Option::as_ref) {
            if is_latched.get(i).copied().unwrap_or(false) {
                latched
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .insert(ch.id(), (sample.log_time_ns, sample.payload.clone()));
            }
            if ch.has_sinks() {
                ch.log_with_meta(&sample.payload, meta);
                sent += 1;
            }
        }
        if let Some(scene) = scene_of.get(i).and_then(Option::as_ref)
            && scene.has_sinks()
        {
            let topic = by_topic[i].as_ref().map_or("", |c| c.topic());
            match scene::mesh_scene(topic, &sample.payload, sample.log_time_ns) {
                Ok(update) => {
                    scene.log_with_meta(&encoded(&update), meta);
                    sent += 1;
                }
                Err(e) => {
                    bad += 1;
                    if !std::mem::replace(&mut warned[i], true) {
                        tracing::warn!(
                            "live view: {topic}: a mesh makes no scene ({e}); further ones are counted"
                        );
                    }
                }
            }
        }
        feed.recycle(sample.payload);
    }
    (sent, bad)
}

fn note_gate(control: &FeedControl, gate: &GateStats) {
    control.note(
        "clients_served",
        gate.served.load(Ordering::Relaxed).to_string(),
    );
    control.note(
        "clients_refused",
        gate.refused.load(Ordering::Relaxed).to_string(),
    );
    control.note(
        "clients_stalled",
        gate.stalled.load(Ordering::Relaxed).to_string(),
    );
}

/// Counts a forwarded connection while it lasts.
struct Active(Arc<GateStats>);

impl Drop for Active {
    fn drop(&mut self) {
        self.0.active.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The gate: accepts clients on the live address, refuses those over the bound, and pipes the
/// others to the SDK's server at `inner`.
async fn run_gate(
    listener: TcpListener,
    inner: SocketAddr,
    options: LiveOptions,
    gate: Arc<GateStats>,
    control: FeedControl,
) {
    loop {
        let (mut stream, peer) = match listener.accept().await {
            Ok(c) => c,
            Err(e) => {
                // Out of descriptors and the like: wait a little rather than spin.
                tracing::warn!("live view: accepting a connection: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        if gate.active.load(Ordering::Relaxed) >= options.max_clients {
            gate.refused.fetch_add(1, Ordering::Relaxed);
            note_gate(&control, &gate);
            tracing::warn!(
                "live view: refusing {peer}: {} clients connected already (--live-clients)",
                options.max_clients
            );
            tokio::spawn(async move {
                let _ =
                    tokio::time::timeout(Duration::from_secs(1), stream.write_all(BUSY_RESPONSE))
                        .await;
            });
            continue;
        }
        let now = gate.active.fetch_add(1, Ordering::Relaxed) + 1;
        gate.peak.fetch_max(now as u64, Ordering::Relaxed);
        gate.served.fetch_add(1, Ordering::Relaxed);
        note_gate(&control, &gate);
        tracing::info!("live view: client {peer} connected ({now} now)");
        let active = Active(gate.clone());
        let gate = gate.clone();
        let control = control.clone();
        let stall = options.stall;
        tokio::spawn(async move {
            let _active = active;
            let _ = stream.set_nodelay(true);
            match TcpStream::connect(inner).await {
                Ok(upstream) => {
                    let _ = upstream.set_nodelay(true);
                    if pipe(stream, upstream, stall).await {
                        gate.stalled.fetch_add(1, Ordering::Relaxed);
                        note_gate(&control, &gate);
                        tracing::warn!(
                            "live view: client {peer} read nothing for {:.0} s: disconnected",
                            stall.as_secs_f64()
                        );
                    }
                }
                Err(e) => tracing::warn!("live view: reaching the server for {peer}: {e}"),
            }
            tracing::info!("live view: client {peer} gone");
        });
    }
}

/// Pipes `client` and `upstream` until either side ends; true when the client stopped reading
/// (a write to it did not finish within `stall`).
async fn pipe(client: TcpStream, upstream: TcpStream, stall: Duration) -> bool {
    let (mut client_rx, mut client_tx) = client.into_split();
    let (mut up_rx, mut up_tx) = upstream.into_split();
    let inbound = async {
        let _ = tokio::io::copy(&mut client_rx, &mut up_tx).await;
    };
    let outbound = async {
        let mut buf = vec![0u8; 64 << 10];
        loop {
            let n = match up_rx.read(&mut buf).await {
                Ok(0) | Err(_) => return false,
                Ok(n) => n,
            };
            match tokio::time::timeout(stall, client_tx.write_all(&buf[..n])).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => return false,
                Err(_) => return true,
            }
        }
    };
    tokio::select! {
        () = inbound => false,
        stalled = outbound => stalled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_refusal_is_a_well_formed_http_response() {
        let text = std::str::from_utf8(BUSY_RESPONSE).expect("ASCII");
        let (head, body) = text.split_once("\r\n\r\n").expect("a header and a body");
        assert!(head.starts_with("HTTP/1.1 503 "));
        let length: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("Content-Length: "))
            .and_then(|n| n.parse().ok())
            .expect("a Content-Length");
        assert_eq!(length, body.len());
    }

    #[test]
    fn addresses_parse_or_are_refused_by_name() {
        assert_eq!(parse_addr(DEFAULT_ADDR).expect("valid").port(), 8765);
        let e = parse_addr("localhost").expect_err("no port").to_string();
        assert!(e.contains("localhost") && e.contains("ADDR:PORT"), "{e}");
    }
}
