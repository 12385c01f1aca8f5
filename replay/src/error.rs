//! The error type of the replay crate.

use std::path::PathBuf;

/// Everything replay, playback and plugins can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Reading or writing an MCAP file failed.
    #[error(transparent)]
    File(#[from] flexrec_schemas::Error),
    /// The input file stopped being readable part-way through; everything before was replayed.
    #[error(
        "{path}: replayed {messages} messages, then stopped at the last good message: {reason}"
    )]
    Truncated {
        /// The input file.
        path: PathBuf,
        /// Messages replayed before the damage.
        messages: u64,
        /// What the reader reported.
        reason: String,
    },
    /// A message could not be decoded as its channel's type.
    #[error("{path}: topic {topic} at log time {log_time_ns} ns: {reason}")]
    Message {
        /// The input file.
        path: PathBuf,
        /// The message's topic.
        topic: String,
        /// Its log time.
        log_time_ns: u64,
        /// What was wrong.
        reason: String,
    },
    /// The `calibration.json` attachment is malformed.
    #[error("calibration.json: {0}")]
    Calibration(String),
    /// The rerun SDK refused a stream or sink.
    #[error("rerun: {0}")]
    Rerun(String),
    /// A plugin failed or was configured wrongly.
    #[error("plugin {plugin}: {reason}")]
    Plugin {
        /// The plugin's name.
        plugin: String,
        /// What went wrong.
        reason: String,
    },
    /// A player's announcement on the bus cannot be read.
    #[error("play announcement on the bus: {reason}")]
    Announcement {
        /// What is wrong with it.
        reason: String,
    },
    /// A bus operation on a topic failed.
    #[error("bus topic {topic}: {source}")]
    Bus {
        /// The topic.
        topic: String,
        /// The bus error.
        source: flexrec_bus::BusError,
    },
    /// A command-line style option had an invalid value.
    #[error("invalid {option} `{value}`: {reason}")]
    Option {
        /// The option.
        option: &'static str,
        /// Its value.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// A file or directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Result alias of the replay crate.
pub type Result<T, E = ReplayError> = std::result::Result<T, E>;
