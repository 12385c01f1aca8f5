//! The link's one error type.

/// What went wrong on the cross-host hop.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// zenoh refused the configuration (an endpoint, a TLS file).
    #[error("link configuration {key}: {reason}")]
    Config {
        /// The zenoh configuration key.
        key: String,
        /// zenoh's message.
        reason: String,
    },
    /// A plain TCP endpoint without the explicit choice of an unauthenticated link.
    #[error(
        "link endpoint {endpoint}: plain TCP authenticates no peer (any host that reaches the port could publish into the session); use a tls/ endpoint with the [zenoh] TLS files, or pass --insecure to choose plain TCP"
    )]
    Insecure {
        /// The endpoint.
        endpoint: String,
    },
    /// A TLS endpoint without the TLS files.
    #[error(
        "link endpoint {endpoint}: tls/ needs this host's TLS files (tls_root_ca, tls_cert and tls_key in the [zenoh] table of --config)"
    )]
    NoTlsFiles {
        /// The endpoint.
        endpoint: String,
    },
    /// The zenoh session could not be opened (endpoint in use, unreachable, bad certificate).
    #[error("opening the link ({endpoints}): {reason}")]
    Open {
        /// The endpoints asked for.
        endpoints: String,
        /// zenoh's message.
        reason: String,
    },
    /// A zenoh operation on key expression `key` failed.
    #[error("link {what} on {key}: {reason}")]
    Zenoh {
        /// What was being done: `publisher`, `subscriber`, `put`, `query`...
        what: &'static str,
        /// The key expression.
        key: String,
        /// zenoh's message.
        reason: String,
    },
    /// A topic name that maps onto no key expression.
    #[error("topic {topic}: not a key expression ({reason})")]
    Topic {
        /// The ROS topic.
        topic: String,
        /// Why not.
        reason: String,
    },
    /// The far side did not answer in time.
    #[error("{what}: no answer within {waited_s:.0} s")]
    Timeout {
        /// What was waited for, naming the host or topic.
        what: String,
        /// How long, s.
        waited_s: f64,
    },
    /// The local bus failed.
    #[error(transparent)]
    Bus(#[from] flexrec_bus::BusError),
}
