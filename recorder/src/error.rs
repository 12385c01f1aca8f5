//! The error type of `flexrec-recorder`.

/// Everything that can go wrong capturing a session.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The simulated lab refused a configuration or a query.
    #[error("simulated lab: {0}")]
    Sim(#[from] flexrec_sim::SimError),
    /// The bus failed.
    #[error("bus: {0}")]
    Bus(#[from] flexrec_bus::BusError),
    /// The cross-host link failed.
    #[error(transparent)]
    Link(#[from] flexrec_link::LinkError),
    /// Encoding or writing the file failed.
    #[error("{0}")]
    Schemas(#[from] flexrec_schemas::Error),
    /// LTC or clock mapping failed.
    #[error("sync: {0}")]
    Sync(#[from] flexrec_sync::SyncError),
    /// A configuration value is out of range or inconsistent.
    #[error("configuration: {field}: {reason}")]
    Config {
        /// The option or TOML key.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A configuration file could not be read or parsed.
    #[error("{path}: {reason}")]
    ConfigFile {
        /// The file.
        path: std::path::PathBuf,
        /// Why it failed.
        reason: String,
    },
    /// A session document could not be read or does not fit this flexrec.
    #[error("session document from {source_name}: {reason}")]
    Document {
        /// Where the document came from (a file, `stdin`, a recording).
        source_name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A device process could not be started or failed.
    #[error("device {device}: {reason}")]
    Device {
        /// The device (`robot-pc`, `kinect-pc`, `ltc-reader`, `mvs`).
        device: String,
        /// What happened.
        reason: String,
    },
    /// An external device of the session did not join in time.
    #[error(
        "device {device} did not join the session within {timeout_s} s: no publisher on {missing} (the file holds what the other devices recorded until then)"
    )]
    DeviceJoin {
        /// The device's name (its `[[device]]` entry).
        device: String,
        /// How long the session waited, s.
        timeout_s: f64,
        /// Its topics that had no publisher, comma-separated.
        missing: String,
    },
    /// No running session (or more than one) to join.
    #[error("joining a running session ({dir}): {reason}")]
    Join {
        /// Where running sessions leave their join records.
        dir: std::path::PathBuf,
        /// What was found.
        reason: String,
    },
    /// Rendering a frame of a JPEG stream, or coding it, failed.
    #[error("rendering or JPEG encoding of {topic} failed: {reason}")]
    Jpeg {
        /// The topic.
        topic: String,
        /// The encoder's message.
        reason: String,
    },
    /// The recording would not fit on its filesystem.
    #[error(
        "{path}: the session needs about {needed_gb:.1} GB and the filesystem has {free_gb:.1} GB free; shrink it with --duration S, --sequences N or --config recorder/configs/small.toml (reduced cameras), or record elsewhere with -o"
    )]
    DiskSpace {
        /// The output file.
        path: std::path::PathBuf,
        /// The planned size, GB.
        needed_gb: f64,
        /// Free space where it goes, GB.
        free_gb: f64,
    },
    /// The file system filled up while recording: the file was cut back to its last complete
    /// record and finalized there (valid, indexed).
    #[error(
        "{path}: no space left on device; recording stopped and the file is finalized with the {kept_messages} messages written before the disk filled ({kept_mb:.1} MB, log times spanning {recorded_s:.1} s); {lost_messages} messages that did not fit are counted in its flexrec.stream_status"
    )]
    DiskFull {
        /// The recording.
        path: std::path::PathBuf,
        /// Messages in the finalized file.
        kept_messages: u64,
        /// Bytes of its data section, MB.
        kept_mb: f64,
        /// Log-time span the file holds, seconds.
        recorded_s: f64,
        /// Messages received but not written.
        lost_messages: u64,
    },
    /// An I/O error on a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Result with [`RecorderError`].
pub type Result<T, E = RecorderError> = std::result::Result<T, E>;
