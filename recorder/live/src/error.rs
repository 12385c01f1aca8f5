//! The error type of `flexrec-live`.

use std::net::SocketAddr;

/// What can go wrong starting the live view.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The live address could not be bound (in use, not this host's, no permission).
    #[error("live view: binding {addr}: {source} (choose another with --live ADDR:PORT)")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The live address is not `ADDR:PORT`.
    #[error("live view: {value:?} is not ADDR:PORT (e.g. 127.0.0.1:8765)")]
    Address {
        /// The value given.
        value: String,
    },
    /// The tokio runtime or a thread could not be started.
    #[error("live view: starting {what}: {source}")]
    Start {
        /// What was started.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// Foxglove's SDK refused a channel or the server.
    #[error("live view: {what}: {source}")]
    Foxglove {
        /// What was being set up (the topic, or the server).
        what: String,
        /// The SDK's error.
        source: foxglove::FoxgloveError,
    },
    /// Recording the bench's sessions failed.
    #[error(transparent)]
    Recorder(#[from] flexrec_recorder::RecorderError),
    /// Encoding the static transforms failed.
    #[error(transparent)]
    Schemas(#[from] flexrec_schemas::Error),
    /// A recording's attachment (the template mesh, the calibration) does not read.
    #[error("live view: attachment {name}: {reason}")]
    Attachment {
        /// The attachment's name.
        name: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// `Result` with [`LiveError`].
pub type Result<T> = std::result::Result<T, LiveError>;
