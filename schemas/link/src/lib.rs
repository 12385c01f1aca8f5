//! The cross-host hop: bus samples between hosts over zenoh.
//!
//! Devices keep publishing on their own host's iceoryx2 bus. On a sending host an [`Uplink`]
//! receives a set of bus topics and puts every sample on zenoh, one key expression per topic
//! (`<prefix>/<topic>`, [`topic_key`]), carrying the bus header (sequence number, device time,
//! log time, flags, publish wall time) and the payload unchanged ([`wire`]). On the recording
//! host a [`Downlink`] subscribes to those keys and publishes each sample onto the local bus with
//! its header as it was, so the writer records it as if the device ran there, gaps included.
//!
//! Every publication blocks under congestion: the link pushes back into the uplink's spool,
//! bounded in bytes, instead of losing a sample, and a link that is down for less than its
//! outage ([`LinkConfig::outage`]) keeps its zenoh session, so what waited goes on in order.
//! Camera images go at a lower priority than the reliable streams. Peers meet on explicit
//! endpoints ([`LinkConfig`]); multicast and gossip scouting are off.
//!
//! A zenoh peer names itself (its zenoh id is whatever it says), so who may publish into a
//! session is decided by mutual TLS and an access list: on `tls/` endpoints both ends show a
//! certificate of the lab's CA, and a session that admits a list of certificate names
//! ([`LinkConfig::admit`]) runs zenoh's access control with every message denied by default and
//! allowed only to peers whose certificate's common name is on the list. A peer with another
//! name keeps its TLS link but nothing it sends is routed and nothing is sent to it; a peer
//! without a certificate of the CA never gets past the handshake. [`PeerWatch`] logs and counts
//! every refused peer. Plain `tcp/` endpoints authenticate nobody and are refused unless the
//! configuration says so explicitly ([`LinkConfig::insecure`]).

mod downlink;
mod error;
pub mod fuzz;
pub mod netns;
mod peers;
mod uplink;
pub mod wire;

pub use wire::LinkCompression;

pub use downlink::{Downlink, INBOX_BYTES, LinkFigures, LinkOutage, OUTAGE_GAP};
pub use error::LinkError;
pub use peers::{
    HandshakeRefusals, PeerLog, PeerWatch, RefusedPeer, handshake_refusals,
    handshake_refusals_layer,
};
pub use uplink::{Uplink, UplinkReport};
pub use zenoh;

use std::path::PathBuf;
use zenoh::Wait;

/// A topic a [`Downlink`] carries: its bus topic, the ROS 2 message type of its payloads
/// (`pkg/msg/Type`; a type outside flexrec's message set is forwarded unchecked) and the largest
/// payload it carries.
#[derive(Debug, Clone)]
pub struct LinkTopic {
    /// The bus topic the downlink publishes on.
    pub spec: flexrec_bus::TopicSpec,
    /// The message type every payload must decode as.
    pub type_name: String,
    /// The largest payload of the topic, in bytes, decompressed: the catalogue's largest
    /// message of its stream (the session's stream table). A sample whose payload is larger,
    /// or whose compressed payload claims to be, is refused before anything is allocated for
    /// it ([`wire::decode`]), counted as malformed and logged; [`wire::MAX_PAYLOAD_LEN`] bounds
    /// every topic whatever this says.
    pub max_bytes: usize,
}

/// `Result` with a [`LinkError`].
pub type Result<T, E = LinkError> = std::result::Result<T, E>;

/// The files of mutual TLS (`tls/` endpoints): both sides present a certificate signed by the
/// root CA, and a peer without one is refused in the TLS handshake. Which of the CA's
/// certificates a session admits is [`LinkConfig::admit`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The CA certificate (PEM) both sides' certificates must chain to.
    pub root_ca: PathBuf,
    /// This host's certificate (PEM).
    pub cert: PathBuf,
    /// This host's private key (PEM).
    pub key: PathBuf,
}

/// The default of [`LinkConfig::max_message_bytes`]: 64 MiB, about twenty times the wire form of
/// the catalogue's largest message (a 1280x800 RGB image, 3 MB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Where a host's zenoh session listens and what it connects to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkConfig {
    listen: Vec<String>,
    connect: Vec<String>,
    tls: Option<TlsFiles>,
    insecure: bool,
    admit: Option<Vec<String>>,
    outage: std::time::Duration,
    max_message_bytes: usize,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            listen: Vec::new(),
            connect: Vec::new(),
            tls: None,
            insecure: false,
            admit: None,
            outage: std::time::Duration::from_secs(10),
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

impl LinkConfig {
    /// A session that neither listens nor connects (only this host's own peers).
    pub fn new() -> Self {
        Self::default()
    }
    /// Listen on `endpoint` (`tls/ADDR:PORT`; `tcp/ADDR:PORT` only with
    /// [`LinkConfig::insecure`]). Default: nowhere.
    pub fn listen(mut self, endpoint: impl Into<String>) -> Self {
        self.listen.push(endpoint.into());
        self
    }
    /// Connect to `endpoint`, retrying until it answers. Default: nothing.
    pub fn connect(mut self, endpoint: impl Into<String>) -> Self {
        self.connect.push(endpoint.into());
        self
    }
    /// Mutual TLS for `tls/` endpoints. Default: none (a `tls/` endpoint is then refused,
    /// [`LinkError::NoTlsFiles`]).
    pub fn tls(mut self, files: Option<TlsFiles>) -> Self {
        self.tls = files;
        self
    }
    /// Allow plain `tcp/` endpoints: no peer is authenticated, so any host that reaches the
    /// port may publish into the session and read what it sends. Without it a `tcp/` endpoint
    /// is refused ([`LinkError::Insecure`]). With an access list ([`LinkConfig::admit`]) the
    /// plain TCP peers are admitted as well, TLS peers still by name. Default: off.
    pub fn insecure(mut self, on: bool) -> Self {
        self.insecure = on;
        self
    }
    /// Whether plain `tcp/` endpoints are allowed ([`LinkConfig::insecure`]).
    pub fn is_insecure(&self) -> bool {
        self.insecure
    }
    /// Admit only peers whose TLS certificate's common name is one of `names` (zenoh's access
    /// control, every message of any other peer denied both ways); plain TCP peers only with
    /// [`LinkConfig::insecure`]. An empty list admits no TLS peer. Default: no access list
    /// (every peer that passes the TLS handshake is admitted).
    pub fn admit(mut self, names: impl IntoIterator<Item = impl Into<String>>) -> Self {
        let mut names: Vec<String> = names.into_iter().map(Into::into).collect();
        names.sort();
        names.dedup();
        self.admit = Some(names);
        self
    }
    /// The certificate names admitted ([`LinkConfig::admit`]); `None` without an access list.
    pub fn admitted(&self) -> Option<&[String]> {
        self.admit.as_deref()
    }
    /// Whether a peer whose link came over `protocol` (`tls`, `tcp`) with the certificate name
    /// `name` is admitted: what the access list lets through.
    pub fn admits(&self, protocol: &str, name: Option<&str>) -> bool {
        match protocol {
            "tcp" => self.insecure,
            "tls" => match &self.admit {
                None => true,
                Some(names) => name.is_some_and(|n| names.iter().any(|a| a == n)),
            },
            _ => false,
        }
    }
    /// How long the link may be down without zenoh closing the session: the lease, and how
    /// long a blocked publication waits for the link before zenoh gives up on it. Default: 10 s.
    pub fn outage(mut self, outage: std::time::Duration) -> Self {
        self.outage = outage;
        self
    }
    /// The largest zenoh message this session reassembles from a peer
    /// (`transport/link/rx/max_message_size`; zenoh's own default is 1 GiB): a peer's larger
    /// message is dropped by zenoh before it is put together, so no peer makes this host buffer
    /// more for one message. Set it from the largest payload the session's topics carry,
    /// `max_message_bytes(wire::max_message_len(largest))` ([`wire::max_message_len`]: the
    /// sample header and compression's worst case, and zenoh's framing), for a bound of that
    /// session. Default: [`DEFAULT_MAX_MESSAGE_BYTES`] (64 MiB). At least 64 KiB (a smaller value
    /// is raised to it: zenoh's own batches are that size).
    pub fn max_message_bytes(mut self, bytes: usize) -> Self {
        self.max_message_bytes = bytes.max(1 << 16);
        self
    }
    /// The endpoints, for messages.
    pub fn endpoints(&self) -> String {
        let mut all: Vec<String> = self.listen.iter().map(|e| format!("listen {e}")).collect();
        all.extend(self.connect.iter().map(|e| format!("connect {e}")));
        if all.is_empty() {
            "no endpoint".into()
        } else {
            all.join(", ")
        }
    }

    /// Refuses a `tcp/` endpoint without [`LinkConfig::insecure`] and a `tls/` one without
    /// the TLS files, naming the endpoint.
    fn check_endpoints(&self) -> Result<()> {
        for endpoint in self.listen.iter().chain(&self.connect) {
            let scheme = endpoint.split('/').next().unwrap_or_default();
            if scheme == "tcp" && !self.insecure {
                return Err(LinkError::Insecure {
                    endpoint: endpoint.clone(),
                });
            }
            if scheme == "tls" && self.tls.is_none() {
                return Err(LinkError::NoTlsFiles {
                    endpoint: endpoint.clone(),
                });
            }
        }
        Ok(())
    }

    /// The access control of [`LinkConfig::admit`]: every message denied, both ways, except
    /// to and from the admitted certificate names (and plain TCP peers when insecure).
    fn access_control(&self) -> Option<serde_json::Value> {
        let names = self.admit.as_ref()?;
        let mut subjects = Vec::new();
        if !names.is_empty() {
            subjects.push(serde_json::json!({ "id": "invited", "cert_common_names": names }));
        }
        if self.insecure {
            subjects.push(serde_json::json!({ "id": "plain-tcp", "link_protocols": ["tcp"] }));
        }
        let ids: Vec<&str> = subjects.iter().filter_map(|s| s["id"].as_str()).collect();
        let mut acl = serde_json::json!({
            "enabled": true,
            "default_permission": "deny",
        });
        if !ids.is_empty() {
            acl["rules"] = serde_json::json!([{
                "id": "everything",
                "messages": [
                    "put", "delete", "declare_subscriber", "query", "declare_queryable",
                    "reply", "liveliness_token", "declare_liveliness_subscriber",
                    "liveliness_query"
                ],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["**"],
            }]);
            acl["policies"] = serde_json::json!([{ "rules": ["everything"], "subjects": ids }]);
            acl["subjects"] = serde_json::Value::Array(subjects);
        }
        Some(acl)
    }

    /// The zenoh configuration: a peer on the explicit endpoints, no multicast or gossip
    /// scouting, the access list as zenoh's access control.
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        self.check_endpoints()?;
        let mut config = zenoh::Config::default();
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| LinkError::Config {
                    key: key.to_string(),
                    reason: e.to_string(),
                })
        };
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
        set("mode", "\"peer\"".into())?;
        set("scouting/multicast/enabled", "false".into())?;
        // A peer's gossip would make this host connect to whatever locators it names.
        set("scouting/gossip/enabled", "false".into())?;
        set("listen/endpoints", list(&self.listen))?;
        set("connect/endpoints", list(&self.connect))?;
        // The peer's message is reassembled into at most this many bytes; larger ones are
        // dropped by zenoh (every sample length inside is checked again by `wire::decode`).
        set(
            "transport/link/rx/max_message_size",
            self.max_message_bytes.to_string(),
        )?;
        // A link that comes back within the outage keeps its session: nothing is re-sent,
        // what waited goes on. TCP backs off its retransmissions while the link is down (the
        // next try after a 10 s cut can be 6 s later), so the lease allows twice the outage
        // and 5 s more.
        let lease_ms = (2 * self.outage.as_millis() as u64 + 5_000).max(10_000);
        set("transport/link/tx/lease", lease_ms.to_string())?;
        set(
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            (lease_ms * 1_000).to_string(),
        )?;
        if let Some(tls) = &self.tls {
            let path = |p: &PathBuf| serde_json::to_string(&p.display().to_string()).expect("str");
            set("transport/link/tls/root_ca_certificate", path(&tls.root_ca))?;
            set("transport/link/tls/listen_certificate", path(&tls.cert))?;
            set("transport/link/tls/listen_private_key", path(&tls.key))?;
            set("transport/link/tls/connect_certificate", path(&tls.cert))?;
            set("transport/link/tls/connect_private_key", path(&tls.key))?;
            set("transport/link/tls/enable_mtls", "true".into())?;
            set("transport/link/tls/verify_name_on_connect", "false".into())?;
        }
        if let Some(acl) = self.access_control() {
            set("access_control", acl.to_string())?;
        }
        Ok(config)
    }

    /// The plain TCP endpoints (allowed by [`LinkConfig::insecure`]).
    pub fn plain_tcp_endpoints(&self) -> Vec<&str> {
        self.listen
            .iter()
            .chain(&self.connect)
            .filter(|e| e.starts_with("tcp/"))
            .map(String::as_str)
            .collect()
    }

    /// Opens this host's zenoh session; warns when it has plain TCP endpoints.
    pub fn open(&self) -> Result<zenoh::Session> {
        let config = self.zenoh_config()?;
        let plain = self.plain_tcp_endpoints();
        if !plain.is_empty() {
            tracing::warn!(
                "link: plain TCP on {} (--insecure): no peer is authenticated, any host that reaches it can publish into the session and read what it sends",
                plain.join(", ")
            );
        }
        zenoh::open(config).wait().map_err(|e| LinkError::Open {
            endpoints: self.endpoints(),
            reason: e.to_string(),
        })
    }
}

/// The key expression of ROS topic `topic` under `prefix`: `/kinect_0/rgb/image_raw` under
/// `flexrec/s1/data` is `flexrec/s1/data/kinect_0/rgb/image_raw`.
pub fn topic_key(prefix: &str, topic: &str) -> Result<String> {
    let name = topic.trim_start_matches('/');
    if let Some(c) = name.chars().find(|c| matches!(c, '*' | '$' | '?' | '#')) {
        return Err(LinkError::Topic {
            topic: topic.to_string(),
            reason: format!("`{c}` would make it a wildcard or a selector"),
        });
    }
    let key = format!("{prefix}/{name}");
    zenoh::key_expr::KeyExpr::try_from(key.as_str()).map_err(|e| LinkError::Topic {
        topic: topic.to_string(),
        reason: e.to_string(),
    })?;
    Ok(key)
}

/// The ROS topic a key expression under `prefix` carries, if it is one.
pub fn key_topic(prefix: &str, key: &str) -> Option<String> {
    key.strip_prefix(prefix)
        .and_then(|rest| rest.strip_prefix('/'))
        .map(|name| format!("/{name}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_map_onto_key_expressions_and_back() {
        let key = topic_key("flexrec/s1/data", "/kinect_0/rgb/image_raw/compressed").unwrap();
        assert_eq!(key, "flexrec/s1/data/kinect_0/rgb/image_raw/compressed");
        assert_eq!(
            key_topic("flexrec/s1/data", &key).as_deref(),
            Some("/kinect_0/rgb/image_raw/compressed")
        );
        assert_eq!(key_topic("flexrec/s2/data", &key), None);
        let err = topic_key("flexrec/s1/data", "/a/*/b")
            .unwrap_err()
            .to_string();
        assert!(err.contains("/a/*/b"), "{err}");
    }

    #[test]
    fn the_configuration_bounds_the_messages_zenoh_reassembles() {
        let size = |c: &LinkConfig| {
            let config = c.zenoh_config().unwrap();
            config
                .get_json("transport/link/rx/max_message_size")
                .unwrap()
        };
        assert_eq!(
            size(&LinkConfig::new()),
            DEFAULT_MAX_MESSAGE_BYTES.to_string()
        );
        let largest = 848 * 480 * 3 + 4096;
        let bound = wire::max_message_len(largest);
        assert!(bound > largest && bound < largest + (1 << 20), "{bound}");
        assert_eq!(
            size(&LinkConfig::new().max_message_bytes(bound)),
            bound.to_string()
        );
        assert_eq!(
            size(&LinkConfig::new().max_message_bytes(10)),
            (1 << 16).to_string()
        );
    }

    #[test]
    fn the_configuration_names_a_bad_endpoint() {
        let err = LinkConfig::new()
            .listen("nonsense")
            .zenoh_config()
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains("listen/endpoints"), "{err}");
    }
}
