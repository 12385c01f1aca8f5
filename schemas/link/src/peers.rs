//! Who is on the link: every peer zenoh opens a link with is checked against the access list,
//! and each refused one is logged and counted; so are the peers refused in the TLS handshake.

use crate::{LinkConfig, LinkError, Result};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use zenoh::Wait;
use zenoh::sample::SampleKind;

/// A peer the access list refused: zenoh keeps its link, and routes nothing of it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RefusedPeer {
    /// The common name of its certificate (`None`: a link without one).
    pub name: Option<String>,
    /// Its address, as zenoh's locator of the far end (`tls/10.0.0.2:41234`).
    pub address: String,
}

impl std::fmt::Display for RefusedPeer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.name {
            Some(n) => write!(f, "{n}@{}", self.address),
            None => write!(f, "(no certificate name)@{}", self.address),
        }
    }
}

#[derive(Debug, Default)]
struct Seen {
    admitted: u64,
    refused: Vec<RefusedPeer>,
}

/// What a [`PeerWatch`] saw, shared: it grows while the watch lives.
#[derive(Debug, Clone, Default)]
pub struct PeerLog {
    seen: Arc<Mutex<Seen>>,
    handshakes_before: u64,
}

impl PeerLog {
    /// The peers refused so far, in the order they came.
    pub fn refused(&self) -> Vec<RefusedPeer> {
        self.seen
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .refused
            .clone()
    }

    /// How many links of admitted peers were opened so far.
    pub fn admitted(&self) -> u64 {
        self.seen.lock().unwrap_or_else(|e| e.into_inner()).admitted
    }

    /// How many connections this process's TLS listeners refused in the handshake since the
    /// watch started ([`handshake_refusals`]).
    pub fn handshake_refused(&self) -> u64 {
        handshake_refusals().saturating_sub(self.handshakes_before)
    }
}

/// Watches the links of a zenoh session: logs each peer admitted (its certificate name and
/// address) and warns of, and counts, each one the access list refuses. zenoh's access control
/// does the refusing ([`LinkConfig::admit`]); this only says who was refused.
#[derive(Debug)]
pub struct PeerWatch {
    log: PeerLog,
    _listener: zenoh::session::LinkEventsListener<()>,
}

impl PeerWatch {
    /// Starts watching `session`, opened from `config`, for the links it has and will have.
    pub fn start(session: &zenoh::Session, config: &LinkConfig) -> Result<Self> {
        let log = PeerLog {
            seen: Default::default(),
            handshakes_before: handshake_refusals(),
        };
        let listener = session
            .info()
            .link_events_listener()
            .history(true)
            .callback({
                let seen = log.seen.clone();
                let config = config.clone();
                move |event| {
                    if event.kind() != SampleKind::Put {
                        return;
                    }
                    let link = event.link();
                    let address = link.dst().to_string();
                    let protocol = link.dst().protocol().as_str().to_string();
                    let name = link.auth_identifier().map(str::to_string);
                    let mut seen = seen.lock().unwrap_or_else(|e| e.into_inner());
                    if config.admits(&protocol, name.as_deref()) {
                        seen.admitted += 1;
                        match (&name, protocol.as_str()) {
                            (_, "tcp") => tracing::warn!(
                                "link: peer at {address} over plain TCP, not authenticated (--insecure)"
                            ),
                            (Some(n), _) => {
                                tracing::info!("link: peer {n} at {address} admitted")
                            }
                            (None, _) => tracing::info!("link: peer at {address} admitted"),
                        }
                    } else {
                        let peer = RefusedPeer { name, address };
                        let invited = config
                            .admitted()
                            .map_or_else(|| "none".to_string(), |n| n.join(", "));
                        tracing::warn!(
                            "link: refused peer {peer}: its certificate name is not invited into this session (invited: {invited}); nothing it sends is accepted"
                        );
                        seen.refused.push(peer);
                    }
                }
            })
            .wait()
            .map_err(|e| LinkError::Zenoh {
                what: "link events listener",
                key: "(links)".into(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            log,
            _listener: listener,
        })
    }

    /// What the watch saw so far, and sees from now on.
    pub fn log(&self) -> PeerLog {
        self.log.clone()
    }

    /// The peers refused so far, in the order they came.
    pub fn refused(&self) -> Vec<RefusedPeer> {
        self.log.refused()
    }

    /// How many links of admitted peers were opened so far.
    pub fn admitted(&self) -> u64 {
        self.log.admitted()
    }
}

static HANDSHAKE_REFUSALS: AtomicU64 = AtomicU64::new(0);

/// How many connections this process's TLS listeners refused in the handshake so far (a peer
/// without a certificate, with one of another CA, or not speaking TLS), as counted by
/// [`HandshakeRefusals`]; 0 when that layer is not installed.
pub fn handshake_refusals() -> u64 {
    HANDSHAKE_REFUSALS.load(Ordering::Relaxed)
}

/// A `tracing` layer that counts the TLS handshakes zenoh's listeners refuse
/// ([`handshake_refusals`]), with its own filter: it sees zenoh's TLS warnings whatever the
/// log level the rest of the subscriber shows.
///
/// zenoh checks the peer's certificate inside its TLS listener and refuses the connection
/// before any link exists, so no zenoh API reports it: its only trace is the warning zenoh's
/// TLS link logs (target `zenoh_link_tls`, with rustls's reason, without the peer's address:
/// zenoh does not log it). This layer counts those warnings; add it to the process's
/// subscriber (`tracing_subscriber::registry().with(handshake_refusals_layer())`).
pub fn handshake_refusals_layer<S>() -> impl tracing_subscriber::Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    use tracing_subscriber::Layer;
    HandshakeRefusals.with_filter(
        tracing_subscriber::filter::Targets::new()
            .with_target("zenoh_link_tls", tracing::Level::WARN),
    )
}

/// The counter of [`handshake_refusals_layer`].
#[derive(Debug, Default, Clone, Copy)]
pub struct HandshakeRefusals;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for HandshakeRefusals {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        // One warning of the listener's accept task per refused handshake.
        if *event.metadata().level() == tracing::Level::WARN {
            HANDSHAKE_REFUSALS.fetch_add(1, Ordering::Relaxed);
        }
    }
}
