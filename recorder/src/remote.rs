//! Sessions across hosts: devices on other machines join a session over the zenoh link.
//!
//! On the recording host, [`RemoteHosts`] listens on the link, watches which hosts are waiting
//! (`flexrec host KIND --connect ...` declares a liveliness token `flexrec/hosts/KIND`) and
//! wraps the local launcher ([`RemoteHosts::launcher`]): launching a remote device starts a
//! [`Downlink`] of its streams onto this host's bus, offers the launch (session document, start
//! instant, pacing) as a zenoh queryable the host fetches, and returns a [`RunningDevice`] that
//! ends when the host reports its device's exit (after the downlink has forwarded the device's
//! last sample) or when the host has been gone for longer than the link buffer.
//!
//! On the device's host, [`run_host`] fetches the launch, starts its devices on a bus domain
//! of its own through the local launcher, and sends their streams up the link with an
//! [`Uplink`]. Each host's clocks stay its own: samples carry the times the device gave them.
//!
//! Key expressions, with `<s>` the session's bus domain and `<h>` the host's device kind:
//! `flexrec/hosts/<h>` (liveliness of a waiting host), `flexrec/launch/<h>` (the launch),
//! `flexrec/<s>/recorder` (liveliness of the recording session), `flexrec/<s>/<h>/data/<topic>`
//! (samples), `flexrec/<s>/<h>/status` (a device's exit) and `flexrec/<s>/<h>/stop` (the
//! recorder's stop request).

use crate::document::SessionDocument;
use crate::launcher::{DeviceExit, DeviceLauncher, LaunchSpec, RunningDevice};
use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use flexrec_bus::{BusDomain, IoxTransport, TopicSpec};
use flexrec_link::zenoh::Wait;
use flexrec_link::zenoh::sample::SampleKind;
use flexrec_link::{Downlink, LinkConfig, LinkError, LinkTopic, Uplink, UplinkReport, zenoh};
use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long a link may be gone before its host counts as lost, by default, s.
pub const DEFAULT_LINK_BUFFER_S: f64 = 10.0;

/// The key expression prefix of host `host`'s samples in session `session`.
pub fn data_prefix(session: &str, host: DeviceKind) -> String {
    format!("flexrec/{session}/{host}/data")
}

fn status_key(session: &str, host: DeviceKind) -> String {
    format!("flexrec/{session}/{host}/status")
}

fn stop_key(session: &str, host: DeviceKind) -> String {
    format!("flexrec/{session}/{host}/stop")
}

fn recorder_key(session: &str) -> String {
    format!("flexrec/{session}/recorder")
}

fn host_token(host: DeviceKind) -> String {
    format!("flexrec/hosts/{host}")
}

fn launch_key(host: DeviceKind) -> String {
    format!("flexrec/launch/{host}")
}

/// What the recorder hands a remote host: everything `flexrec device` gets on one host.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct LaunchMessage {
    session: String,
    host: DeviceKind,
    wall_start_unix_ns: i64,
    realtime: bool,
    join: bool,
    document: serde_json::Value,
    /// How each topic's payloads cross the link.
    #[serde(default)]
    compression: HashMap<String, flexrec_link::LinkCompression>,
}

/// A launch a host fetched, checked: its message, its session document (as the device gets
/// it, and read) and the bus topics of the host's streams.
#[derive(Debug)]
struct Launch {
    message: LaunchMessage,
    document: Vec<u8>,
    doc: SessionDocument,
    topics: Vec<TopicSpec>,
}

/// The launch of device `host` in `bytes`, a reply to the host's plan fetch (from whatever peer
/// answered): `None` when it is another host's. Every size in it is checked before the host
/// acts on it: the session's name must be a bus domain (it goes into key expressions), its
/// document must be the one its plan resolves to (so the rig, the streams and their message
/// sizes are the plan's, within its checked ranges), and the host's streams must be bus topics
/// of at most [`flexrec_link::wire::MAX_PAYLOAD_LEN`] a message.
fn read_launch(bytes: &[u8], host: DeviceKind) -> Result<Option<Launch>> {
    let source = format!("the launch of {host}");
    let message: LaunchMessage =
        serde_json::from_slice(bytes).map_err(|e| RecorderError::Document {
            source_name: source.clone(),
            reason: e.to_string(),
        })?;
    if message.host != host {
        return Ok(None);
    }
    BusDomain::new(&message.session)?;
    let document = serde_json::to_vec(&message.document).expect("a JSON value serialises");
    let doc = SessionDocument::from_json(&document, &source)?;
    doc.check_resolves(&source)?;
    let streams = doc.streams_of(host);
    if streams.is_empty() {
        return Err(RecorderError::Document {
            source_name: source,
            reason: format!("the session has no stream of {host}"),
        });
    }
    if let Some(s) = streams
        .iter()
        .find(|s| s.max_bytes > flexrec_link::wire::MAX_PAYLOAD_LEN)
    {
        return Err(RecorderError::Document {
            source_name: source,
            reason: format!(
                "{}: messages of {} bytes, more than the link carries ({})",
                s.topic,
                s.max_bytes,
                flexrec_link::wire::MAX_PAYLOAD_LEN
            ),
        });
    }
    let topics = streams
        .iter()
        .map(|s| s.bus_topic())
        .collect::<std::result::Result<_, _>>()?;
    Ok(Some(Launch {
        message,
        document,
        doc,
        topics,
    }))
}

/// The uplink spool of device `host`: the link buffer's worth of the device's planned rate,
/// with a quarter as headroom (what a link down for that long leaves waiting), bytes.
fn spool_bytes(doc: &SessionDocument, host: DeviceKind, link_buffer: Duration) -> usize {
    let rate = doc.planned_rate_of(host);
    (rate * link_buffer.as_secs_f64() * 1.25) as usize
}

/// The status report of device `host` in `bytes` (from whatever peer published it on the
/// host's status key): `None` when it is another device's.
fn read_status(bytes: &[u8], host: DeviceKind) -> std::result::Result<Option<HostStatus>, String> {
    let status: HostStatus = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    Ok((status.device == host).then_some(status))
}

/// The device kind whose waiting host the liveliness key `key` (`flexrec/hosts/<h>`) announces.
fn presence_host(key: &str) -> Option<&'static str> {
    let name = key.strip_prefix("flexrec/hosts/")?;
    DeviceKind::ALL
        .iter()
        .map(|k| k.as_str())
        .find(|k| *k == name)
}

/// The handshake's inputs as the two ends read them, for the `link_handshake` fuzz target
/// ([`crate::fuzz::link_handshake`]).
pub(crate) mod fuzz {
    use super::*;

    /// `bytes` as the launch a host of device `host` fetched, then what the host works out of
    /// it before it starts the device: its uplink spool.
    pub fn launch(bytes: &[u8], host: DeviceKind) {
        if let Ok(Some(launch)) = read_launch(bytes, host) {
            assert_eq!(launch.topics.len(), launch.doc.streams_of(host).len());
            let spool = spool_bytes(&launch.doc, host, Duration::from_secs(10));
            let _ = (spool, data_prefix(&launch.message.session, host));
        }
    }

    /// The seeds of the `link_handshake` corpus, by name, each behind the byte
    /// [`crate::fuzz::link_handshake`] reads first: the launches a recorder offers (a one-sequence
    /// session of every device, as `RemoteLauncher` writes them), the reports and liveliness keys
    /// a host sends, and forgeries of each (a plan of four billion sequences, a stream claiming
    /// a terabyte a message, a camera of a million pixels a side, a session named as a
    /// wildcard).
    pub fn seeds() -> Vec<(String, Vec<u8>)> {
        let mut plan = crate::plan::SessionPlan::new("sponge", flexrec_sim::Protocol::Poke);
        plan.sequences = Some(1);
        plan.duration_s = Some(1.0);
        plan.ltc_start_ns = Some(1_773_480_600_000_000_000);
        let (doc, _) = SessionDocument::resolve(
            &plan,
            &DeviceKind::ALL,
            crate::writer::ChunkPolicy::default(),
            0,
        )
        .expect("the seeds' session resolves");
        let pick = |host: DeviceKind, status: bool| -> u8 {
            let k = DeviceKind::ALL.iter().position(|k| *k == host).unwrap_or(0) as u8;
            k << 1 | u8::from(status)
        };
        let launch = |host: DeviceKind, doc: &SessionDocument, session: &str| {
            let message = LaunchMessage {
                session: session.to_string(),
                host,
                wall_start_unix_ns: 1_773_480_605_000_000_000,
                realtime: true,
                join: false,
                document: serde_json::to_value(doc).expect("a document serialises"),
                compression: doc
                    .streams_of(host)
                    .iter()
                    .map(|s| (s.topic.clone(), flexrec_link::LinkCompression::Lz4))
                    .collect(),
            };
            // The compression table in topic order, so a seed is the same from run to run.
            let mut value = serde_json::to_value(&message).expect("a launch serialises");
            let sorted: std::collections::BTreeMap<_, _> = message.compression.iter().collect();
            value["compression"] = serde_json::to_value(sorted).expect("a table serialises");
            serde_json::to_vec(&value).expect("a launch serialises")
        };
        let mut out = Vec::new();
        let mut push = |name: String, pick: u8, bytes: &[u8]| {
            let mut data = vec![pick];
            data.extend_from_slice(bytes);
            out.push((name, data));
        };
        for host in DeviceKind::ALL {
            push(
                format!("launch-{host}"),
                pick(host, false),
                &launch(host, &doc, "flexrec_seed"),
            );
            let status = HostStatus {
                device: host,
                success: true,
                status: "exit status: 0".into(),
                last_seq: doc
                    .streams_of(host)
                    .iter()
                    .map(|s| (s.topic.clone(), 29))
                    .collect(),
            };
            let mut value = serde_json::to_value(&status).expect("a status serialises");
            let sorted: std::collections::BTreeMap<_, _> = status.last_seq.iter().collect();
            value["last_seq"] = serde_json::to_value(sorted).expect("a table serialises");
            push(
                format!("status-{host}"),
                pick(host, true),
                &serde_json::to_vec(&value).expect("a status serialises"),
            );
            push(
                format!("presence-{host}"),
                pick(host, true),
                host_token(host).as_bytes(),
            );
        }
        let host = DeviceKind::KinectPc;
        let mut many = doc.clone();
        many.plan.sequences = Some(u32::MAX);
        let mut huge = doc.clone();
        if let Some(s) = huge.streams.iter_mut().find(|s| s.device == host) {
            s.max_bytes = 1 << 40;
        }
        let mut wide = doc.clone();
        if let Some(c) = wide.rig.iter_mut().find(|c| c.id.device() == host) {
            c.color.width = 1 << 20;
            c.color.height = 1 << 20;
        }
        for (name, forged, session) in [
            ("launch-forged-sequences", &many, "flexrec_seed"),
            ("launch-forged-stream-size", &huge, "flexrec_seed"),
            ("launch-forged-camera-size", &wide, "flexrec_seed"),
            ("launch-forged-session-name", &doc, "**"),
        ] {
            push(
                name.into(),
                pick(host, false),
                &launch(host, forged, session),
            );
        }
        out
    }

    /// Whether [`read_launch`] accepts `bytes` as the launch of `host` (`false`: another host's).
    pub fn accepted(bytes: &[u8], host: DeviceKind) -> Result<bool> {
        read_launch(bytes, host).map(|l| l.is_some())
    }

    /// `bytes` as the status report of device `host`, and as a liveliness key.
    pub fn status(bytes: &[u8], host: DeviceKind) {
        if let Ok(Some(status)) = read_status(bytes, host) {
            assert_eq!(status.device, host);
        }
        if let Ok(key) = std::str::from_utf8(bytes)
            && let Some(name) = presence_host(key)
        {
            assert!(key.ends_with(name));
        }
    }
}

/// A remote host's report of its device's end.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct HostStatus {
    device: DeviceKind,
    success: bool,
    status: String,
    /// The last sequence number the uplink sent, per topic.
    last_seq: HashMap<String, u64>,
}

fn zerr(what: &'static str, key: &str, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Link(LinkError::Zenoh {
        what,
        key: key.to_string(),
        reason: e.to_string(),
    })
}

/// The recording host's side of the link: which hosts are there, and a launcher for their
/// devices.
#[derive(Debug)]
pub struct RemoteHosts {
    session: zenoh::Session,
    config: LinkConfig,
    hosts: Vec<DeviceKind>,
    present: Arc<Mutex<BTreeSet<String>>>,
    _presence: zenoh::pubsub::Subscriber<()>,
    _peers: flexrec_link::PeerWatch,
    link_buffer: Duration,
    fetch_timeout: Duration,
    status: crate::writer::LinkStatus,
    compression: crate::config::RemoteSection,
}

impl RemoteHosts {
    /// Opens the link (`config`, usually `--listen`) for the devices of `hosts`, and watches
    /// who connects ([`flexrec_link::PeerWatch`]): the `flexrec.link` record of the file says
    /// how peers were authenticated and which were refused.
    pub fn open(config: &LinkConfig, hosts: Vec<DeviceKind>) -> Result<Self> {
        let session = config.open()?;
        let peers = flexrec_link::PeerWatch::start(&session, config)?;
        let mut security = std::collections::BTreeMap::new();
        security.insert(
            "security".to_string(),
            if config.is_insecure() {
                "insecure: plain TCP allowed by --insecure, its peers are not authenticated"
            } else {
                "mutual TLS: only the invited certificate names publish into the session"
            }
            .to_string(),
        );
        security.insert("endpoints".to_string(), config.endpoints());
        security.insert(
            "hosts".to_string(),
            hosts
                .iter()
                .map(|h| h.as_str())
                .collect::<Vec<_>>()
                .join(","),
        );
        security.insert(
            "certificate_names".to_string(),
            config
                .admitted()
                .map_or_else(|| "any of the CA".to_string(), |n| n.join(",")),
        );
        let status = crate::writer::LinkStatus {
            security: Arc::new(Mutex::new(security)),
            peers: Some(peers.log()),
            ..Default::default()
        };
        let present: Arc<Mutex<BTreeSet<String>>> = Default::default();
        let key = "flexrec/hosts/*";
        let presence = session
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .callback({
                let present = present.clone();
                move |sample| {
                    // Only the device kinds' names: a peer declaring tokens of other names
                    // grows no set.
                    let Some(host) = presence_host(sample.key_expr().as_str()) else {
                        return;
                    };
                    let mut p = present.lock().unwrap_or_else(|e| e.into_inner());
                    match sample.kind() {
                        SampleKind::Put => {
                            p.insert(host.to_string());
                        }
                        SampleKind::Delete => {
                            p.remove(host);
                        }
                    }
                }
            })
            .wait()
            .map_err(|e| zerr("liveliness subscriber", key, e))?;
        Ok(Self {
            session,
            config: config.clone(),
            hosts,
            present,
            _presence: presence,
            _peers: peers,
            link_buffer: Duration::from_secs_f64(DEFAULT_LINK_BUFFER_S),
            fetch_timeout: Duration::from_secs(30),
            status,
            compression: Default::default(),
        })
    }

    /// How long a host may be unreachable before its devices count as dead. Default: 10 s.
    pub fn link_buffer(mut self, buffer: Duration) -> Self {
        self.link_buffer = buffer;
        self
    }

    /// How the remote streams cross the link, per stream class (`[remote]`). Default: none
    /// compressed.
    pub fn compression(mut self, section: crate::config::RemoteSection) -> Self {
        self.compression = section;
        self
    }

    /// The remote devices.
    pub fn hosts(&self) -> &[DeviceKind] {
        &self.hosts
    }

    /// Whether `kind` runs on another host.
    pub fn is_remote(&self, kind: DeviceKind) -> bool {
        self.hosts.contains(&kind)
    }

    /// The remote hosts not (yet) connected.
    pub fn missing(&self) -> Vec<DeviceKind> {
        let present = self.present.lock().unwrap_or_else(|e| e.into_inner());
        self.hosts
            .iter()
            .copied()
            .filter(|h| !present.contains(h.as_str()))
            .collect()
    }

    /// Waits until every remote host is connected, calling `tick(seconds left, missing hosts)`
    /// about every 100 ms; after `timeout` the error names the hosts that never came.
    pub fn wait_for_hosts(
        &self,
        timeout: Duration,
        stop: &AtomicBool,
        mut tick: impl FnMut(f64, &[DeviceKind]),
    ) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            let missing = self.missing();
            if missing.is_empty() {
                return Ok(());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || stop.load(Ordering::Relaxed) {
                let names: Vec<&str> = missing.iter().map(|h| h.as_str()).collect();
                return Err(RecorderError::Device {
                    device: names.join(", "),
                    reason: format!(
                        "no remote host connected to {} within {:.0} s (start `flexrec host {} --connect ...` there)",
                        self.config.endpoints(),
                        timeout.as_secs_f64(),
                        names.join(",")
                    ),
                });
            }
            tick(left.as_secs_f64(), &missing);
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The link figures per remote host (`link.<host>` entries for the file's final stream
    /// status, filled as the remote devices end) and as they grow (for the live status).
    pub fn link_status(&self) -> crate::writer::LinkStatus {
        self.status.clone()
    }

    /// A launcher that starts the remote devices over the link and the others through `local`.
    pub fn launcher<'a>(&'a self, local: &'a dyn DeviceLauncher) -> RemoteLauncher<'a> {
        RemoteLauncher {
            hosts: self,
            local,
            recorder_token: Mutex::new(None),
        }
    }
}

/// Launches remote devices over the link, the rest locally.
pub struct RemoteLauncher<'a> {
    hosts: &'a RemoteHosts,
    local: &'a dyn DeviceLauncher,
    recorder_token: Mutex<Option<zenoh::liveliness::LivelinessToken>>,
}

impl std::fmt::Debug for RemoteLauncher<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteLauncher")
            .field("hosts", &self.hosts.hosts)
            .finish_non_exhaustive()
    }
}

impl DeviceLauncher for RemoteLauncher<'_> {
    fn launch(&self, spec: &LaunchSpec<'_>) -> Result<Box<dyn RunningDevice>> {
        let host = spec.kind;
        if !self.hosts.is_remote(host) {
            return self.local.launch(spec);
        }
        let h = self.hosts;
        {
            let mut token = self
                .recorder_token
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            if token.is_none() {
                let key = recorder_key(spec.domain);
                *token = Some(
                    h.session
                        .liveliness()
                        .declare_token(key.clone())
                        .wait()
                        .map_err(|e| zerr("liveliness token", &key, e))?,
                );
            }
        }
        let doc = SessionDocument::from_json(spec.document, "the session")?;
        // On this host the downlink is each stream's one publisher and waits for the writer
        // (lossless, `SessionOptions::linked_devices`): what the writer cannot take yet waits
        // in the sending host's spool, so a burst after an outage is written, not dropped.
        let topics: Vec<LinkTopic> = doc
            .streams_of(host)
            .iter()
            .map(|s| {
                s.bus_topic_lossless().map(|spec| LinkTopic {
                    spec,
                    type_name: s.type_name.clone(),
                    max_bytes: s.max_bytes,
                })
            })
            .collect::<std::result::Result<_, _>>()?;
        let domain = BusDomain::new(spec.domain)?;
        let prefix = data_prefix(spec.domain, host);
        let downlink = Downlink::start(
            &h.session,
            &prefix,
            &domain,
            &format!("link-{host}"),
            &topics,
            Duration::from_secs(30),
        )?;
        h.status
            .live
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(host.to_string(), downlink.live_figures());
        let status_key = status_key(spec.domain, host);
        let status = h
            .session
            .declare_subscriber(status_key.clone())
            .wait()
            .map_err(|e| zerr("subscriber", &status_key, e))?;
        let message = LaunchMessage {
            session: spec.domain.to_string(),
            host,
            wall_start_unix_ns: spec.wall_start_unix_ns,
            realtime: spec.realtime,
            join: spec.join,
            compression: doc
                .streams_of(host)
                .iter()
                .map(|s| (s.topic.clone(), h.compression.for_class(s.class)))
                .collect(),
            document: serde_json::from_slice(spec.document).map_err(|e| {
                RecorderError::Document {
                    source_name: "the session".into(),
                    reason: e.to_string(),
                }
            })?,
        };
        let bytes = serde_json::to_vec(&message).expect("the launch serialises");
        let fetched = Arc::new(AtomicBool::new(false));
        let key = launch_key(host);
        let queryable = h
            .session
            .declare_queryable(key.clone())
            .callback({
                let fetched = fetched.clone();
                move |query| {
                    let key = query.key_expr().clone();
                    match query.reply(key, bytes.clone()).wait() {
                        Ok(()) => fetched.store(true, Ordering::Relaxed),
                        Err(e) => tracing::warn!("answering host {host}'s launch query: {e}"),
                    }
                }
            })
            .wait()
            .map_err(|e| zerr("queryable", &key, e))?;
        let deadline = Instant::now() + h.fetch_timeout;
        while !fetched.load(Ordering::Relaxed) {
            if Instant::now() >= deadline {
                return Err(RecorderError::Device {
                    device: host.to_string(),
                    reason: format!(
                        "the remote host did not fetch its launch within {:.0} s",
                        h.fetch_timeout.as_secs_f64()
                    ),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        tracing::info!("remote host {host} fetched its launch; its streams come over the link");
        Ok(Box::new(RemoteDevice {
            host,
            session: h.session.clone(),
            domain: spec.domain.to_string(),
            downlink: Some(downlink),
            status,
            present: h.present.clone(),
            lost_since: None,
            link_buffer: h.link_buffer,
            link_status: h.status.clone(),
            _queryable: queryable,
            done: None,
        }))
    }
}

/// A device on another host, as the recording host sees it.
struct RemoteDevice {
    host: DeviceKind,
    session: zenoh::Session,
    domain: String,
    downlink: Option<Downlink>,
    status: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    present: Arc<Mutex<BTreeSet<String>>>,
    lost_since: Option<Instant>,
    link_buffer: Duration,
    link_status: crate::writer::LinkStatus,
    _queryable: zenoh::query::Queryable<()>,
    done: Option<DeviceExit>,
}

impl RemoteDevice {
    /// Forwards what is still on its way (up to the host's last sequence numbers), closes the
    /// downlink and records its figures.
    fn finish(&mut self, last_seq: &HashMap<String, u64>, exit: DeviceExit) {
        if let Some(downlink) = self.downlink.take() {
            if !downlink.wait_for(last_seq, Duration::from_secs(5)) {
                tracing::warn!(
                    "remote host {}: the link did not deliver every sample the host sent within 5 s",
                    self.host
                );
            }
            match downlink.finish() {
                Ok(figures) => {
                    self.link_status
                        .entries
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(format!("link.{}", self.host), figures.summary());
                    // The link has ended: its last figures, no longer counting a silence.
                    let mut last = figures;
                    last.last_arrival = None;
                    self.link_status
                        .live
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(self.host.to_string(), Arc::new(Mutex::new(last)));
                }
                Err(e) => tracing::warn!("remote host {}: {e}", self.host),
            }
        }
        self.done = Some(exit);
    }
}

impl RunningDevice for RemoteDevice {
    fn try_wait(&mut self) -> Result<Option<DeviceExit>> {
        if let Some(done) = &self.done {
            return Ok(Some(done.clone()));
        }
        while let Ok(Some(sample)) = self.status.try_recv() {
            let bytes = sample.payload().to_bytes();
            match read_status(&bytes, self.host) {
                Ok(Some(s)) => {
                    let exit = DeviceExit {
                        success: s.success,
                        status: format!("{} (on its host)", s.status),
                    };
                    self.finish(&s.last_seq, exit);
                    return Ok(self.done.clone());
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(
                    "remote host {}: a status report that is not one ({e}); ignored",
                    self.host
                ),
            }
        }
        let present = self
            .present
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .contains(self.host.as_str());
        if present {
            self.lost_since = None;
        } else {
            let since = *self.lost_since.get_or_insert_with(Instant::now);
            if since.elapsed() >= self.link_buffer {
                let exit = DeviceExit {
                    success: false,
                    status: format!(
                        "host lost: no link for {:.0} s",
                        self.link_buffer.as_secs_f64()
                    ),
                };
                self.finish(&HashMap::new(), exit);
                return Ok(self.done.clone());
            }
        }
        Ok(None)
    }

    fn kill(&mut self) {
        let key = stop_key(&self.domain, self.host);
        if let Err(e) = self.session.put(key.clone(), "stop").wait() {
            tracing::warn!("asking remote host {} to stop: {e}", self.host);
        }
        self.finish(
            &HashMap::new(),
            DeviceExit {
                success: false,
                status: "stopped".into(),
            },
        );
    }
}

/// Options of [`run_host`].
#[derive(Debug, Clone)]
pub struct HostOptions {
    hosts: Vec<DeviceKind>,
    link: LinkConfig,
    fetch_timeout: Duration,
    link_buffer: Duration,
}

impl HostOptions {
    /// Run the devices `hosts` for the recorder the link `link` reaches (`--connect`).
    pub fn new(hosts: Vec<DeviceKind>, link: LinkConfig) -> Self {
        Self {
            hosts,
            link: link.outage(Duration::from_secs_f64(DEFAULT_LINK_BUFFER_S)),
            fetch_timeout: Duration::from_secs(600),
            link_buffer: Duration::from_secs_f64(DEFAULT_LINK_BUFFER_S),
        }
    }
    /// How long to wait for a session to launch this host's devices. Default: 600 s.
    pub fn fetch_timeout(mut self, timeout: Duration) -> Self {
        self.fetch_timeout = timeout;
        self
    }
    /// How long the recorder may be unreachable before the devices are stopped. Default: 10 s.
    pub fn link_buffer(mut self, buffer: Duration) -> Self {
        self.link_buffer = buffer;
        self.link = self.link.outage(buffer);
        self
    }
}

/// How one device of a host ended.
#[derive(Debug, Clone)]
pub struct HostDeviceReport {
    /// The device.
    pub device: DeviceKind,
    /// The session it ran in (its bus domain on the recording host).
    pub session: String,
    /// How its process ended.
    pub exit: DeviceExit,
    /// What the uplink sent.
    pub uplink: UplinkReport,
}

/// Runs this host's devices for one session of the recorder `opts` connects to: waits for the
/// launch, starts the devices through `local` on a bus domain of this host, sends their
/// streams up the link, reports each device's end and returns when all have ended.
pub fn run_host(
    opts: &HostOptions,
    local: &dyn DeviceLauncher,
    stop: &AtomicBool,
    mut waiting: impl FnMut(Duration),
) -> Result<Vec<HostDeviceReport>> {
    let session = opts.link.open()?;
    let mut tokens = Vec::new();
    for host in &opts.hosts {
        let key = host_token(*host);
        tokens.push(
            session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .map_err(|e| zerr("liveliness token", &key, e))?,
        );
    }
    // Fetch every device's launch first (asking for all of them in each round, in whatever
    // order the recorder offers them): they start together.
    let started = Instant::now();
    let mut launches: Vec<Launch> = Vec::new();
    while launches.len() < opts.hosts.len() {
        if stop.load(Ordering::Relaxed) {
            return Ok(Vec::new());
        }
        if started.elapsed() > opts.fetch_timeout {
            let missing: Vec<&str> = opts
                .hosts
                .iter()
                .filter(|h| !launches.iter().any(|m| m.message.host == **h))
                .map(|h| h.as_str())
                .collect();
            return Err(RecorderError::Link(LinkError::Timeout {
                what: format!(
                    "a session launching {} at {}",
                    missing.join(", "),
                    opts.link.endpoints()
                ),
                waited_s: opts.fetch_timeout.as_secs_f64(),
            }));
        }
        waiting(started.elapsed());
        for host in &opts.hosts {
            if launches.iter().any(|m| m.message.host == *host) {
                continue;
            }
            let key = launch_key(*host);
            let replies = session
                .get(key.clone())
                .timeout(Duration::from_millis(500))
                .wait()
                .map_err(|e| zerr("query", &key, e))?;
            while let Ok(reply) = replies.recv() {
                let Ok(sample) = reply.result() else { continue };
                match read_launch(&sample.payload().to_bytes(), *host) {
                    Ok(Some(launch)) => {
                        if !launches.iter().any(|l| l.message.host == *host) {
                            launches.push(launch);
                        }
                    }
                    Ok(None) => {}
                    Err(e) => tracing::warn!("{key}: a launch that is not one ({e}); ignored"),
                }
            }
        }
        if launches.len() < opts.hosts.len() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    // The tokens stay declared while the devices run: the recorder watches them.
    let reports = std::thread::scope(|scope| -> Result<Vec<HostDeviceReport>> {
        let handles: Vec<_> = launches
            .into_iter()
            .map(|m| {
                let session = &session;
                std::thread::Builder::new()
                    .name(format!("host-{}", m.message.host))
                    .spawn_scoped(scope, move || run_one(session, m, opts, local, stop))
            })
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| RecorderError::Device {
                device: "host".into(),
                reason: e.to_string(),
            })?;
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(RecorderError::Device {
                        device: "host".into(),
                        reason: "a device thread panicked".into(),
                    })
                })
            })
            .collect()
    })?;
    // Let the last status reports leave before the session closes.
    std::thread::sleep(Duration::from_millis(300));
    drop(tokens);
    let _ = session.close().wait();
    Ok(reports)
}

fn run_one(
    session: &zenoh::Session,
    launch: Launch,
    opts: &HostOptions,
    local: &dyn DeviceLauncher,
    stop: &AtomicBool,
) -> Result<HostDeviceReport> {
    let Launch {
        message: m,
        document,
        doc,
        topics,
    } = launch;
    let host = m.host;
    let prefix = data_prefix(&m.session, host);
    let spool_bytes = spool_bytes(&doc, host, opts.link_buffer);
    let rate = doc.planned_rate_of(host);
    tracing::info!(
        "device {host}: {:.1} MB/s planned; the uplink spool holds up to {:.0} MB ({:.0} s of it)",
        rate / 1e6,
        spool_bytes as f64 / 1e6,
        opts.link_buffer.as_secs_f64()
    );
    let uplink = Uplink::declare(session, &prefix, &topics)?.compression(&m.compression);
    uplink.wait_matched(Duration::from_secs(30))?;
    // This host's own bus domain: the devices and the uplink meet there.
    let local_domain = format!(
        "flexrec_{}_{}h{}",
        std::process::id(),
        chrono::Utc::now().timestamp_subsec_micros() % 100_000,
        DeviceKind::ALL.iter().position(|k| *k == host).unwrap_or(0)
    );
    let domain = BusDomain::new(&local_domain)?;
    let recorder_alive = Arc::new(AtomicBool::new(true));
    let key = recorder_key(&m.session);
    let _recorder = session
        .liveliness()
        .declare_subscriber(key.clone())
        .history(true)
        .callback({
            let alive = recorder_alive.clone();
            move |sample| alive.store(sample.kind() == SampleKind::Put, Ordering::Relaxed)
        })
        .wait()
        .map_err(|e| zerr("liveliness subscriber", &key, e))?;
    let key = stop_key(&m.session, host);
    let stop_requests = session
        .declare_subscriber(key.clone())
        .wait()
        .map_err(|e| zerr("subscriber", &key, e))?;
    let finished = AtomicBool::new(false);
    let uplink_stop = AtomicBool::new(false);
    let transport = IoxTransport::new(&domain, "uplink")?;
    let (exit, uplink_report) = std::thread::scope(|scope| -> Result<_> {
        let up = std::thread::Builder::new()
            .name(format!("uplink-{host}"))
            .spawn_scoped(scope, || {
                uplink.run(
                    &transport,
                    &uplink_stop,
                    &|| finished.load(Ordering::Relaxed),
                    spool_bytes,
                )
            })
            .map_err(|e| RecorderError::Device {
                device: host.to_string(),
                reason: e.to_string(),
            })?;
        let spec = LaunchSpec {
            kind: host,
            document: &document,
            domain: &local_domain,
            wall_start_unix_ns: m.wall_start_unix_ns,
            realtime: m.realtime,
            join: m.join,
        };
        tracing::info!("device {host}: starting for session {}", m.session);
        let mut child = match local.launch(&spec) {
            Ok(c) => c,
            Err(e) => {
                uplink_stop.store(true, Ordering::Relaxed);
                let _ = up.join();
                return Err(e);
            }
        };
        let mut recorder_lost: Option<Instant> = None;
        let exit = loop {
            if let Some(exit) = child.try_wait()? {
                break exit;
            }
            let asked = matches!(stop_requests.try_recv(), Ok(Some(_)));
            let alive = recorder_alive.load(Ordering::Relaxed);
            if alive {
                recorder_lost = None;
            }
            let lost = !alive
                && recorder_lost.get_or_insert_with(Instant::now).elapsed() >= opts.link_buffer;
            if asked || lost || stop.load(Ordering::Relaxed) {
                tracing::info!(
                    "device {host}: stopping ({})",
                    if asked {
                        "the recorder asked"
                    } else if lost {
                        "the recorder is gone"
                    } else {
                        "interrupted"
                    }
                );
                child.kill();
                break child.wait().unwrap_or(DeviceExit {
                    success: false,
                    status: "killed".into(),
                });
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        finished.store(true, Ordering::Relaxed);
        let report = up.join().map_err(|_| RecorderError::Device {
            device: host.to_string(),
            reason: "the uplink thread panicked".into(),
        })??;
        Ok((exit, report))
    })?;
    drop(transport);
    if let Err(e) = flexrec_bus::remove_domain_files(&domain) {
        tracing::warn!("cleaning up bus domain {local_domain}: {e}");
    }
    let status = HostStatus {
        device: host,
        success: exit.success,
        status: exit.status.clone(),
        last_seq: uplink_report
            .last_seq
            .iter()
            .map(|(t, s)| (t.clone(), *s))
            .collect(),
    };
    let key = status_key(&m.session, host);
    session
        .put(
            key.clone(),
            serde_json::to_vec(&status).expect("status serialises"),
        )
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| zerr("put", &key, e))?;
    tracing::info!(
        "device {host}: ended ({}); {} samples, {:.1} MB sent up the link",
        exit.status,
        uplink_report.samples,
        uplink_report.bytes as f64 / 1e6
    );
    Ok(HostDeviceReport {
        device: host,
        session: m.session,
        exit,
        uplink: uplink_report,
    })
}
