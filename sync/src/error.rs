//! The error type of flexrec-sync.

use std::path::PathBuf;

/// Everything that can go wrong in flexrec-sync. Variants carry the offending values.
#[derive(Debug, thiserror::Error)]
pub enum SyncError {
    /// A timecode field is out of range for its frame rate.
    #[error("invalid timecode {label} at {rate}: {reason}")]
    InvalidTimecode {
        /// The label as given, `HH:MM:SS:FF`.
        label: String,
        rate: String,
        reason: String,
    },
    /// A timecode string could not be parsed.
    #[error("cannot parse timecode {text:?}: expected HH:MM:SS:FF (or HH:MM:SS;FF for drop-frame)")]
    TimecodeSyntax { text: String },
    /// A frame-rate name could not be parsed.
    #[error("unknown frame rate {text:?}: expected one of 24, 25, 29.97 (drop-frame) or 30")]
    UnknownFrameRate { text: String },
    /// A configuration value is out of its allowed range.
    #[error("invalid {field}: {value} ({reason})")]
    InvalidOption {
        field: &'static str,
        value: String,
        reason: String,
    },
    /// The audio holds no decodable LTC; the reason says what the decoder saw.
    #[error("no LTC found in {samples} samples: {reason}")]
    NoLtc { samples: u64, reason: String },
    /// A WAV file could not be read or written.
    #[error("WAV file {}", path.display())]
    Wav {
        path: PathBuf,
        #[source]
        source: hound::Error,
    },
    /// A WAV file has a sample format this crate does not decode.
    #[error("WAV file {}: unsupported sample format {format} ({reason})", path.display())]
    WavFormat {
        path: PathBuf,
        format: String,
        reason: String,
    },
    /// A WAV file lacks the requested channel.
    #[error("WAV file {}: channel {channel} requested but the file has {channels} channel(s)", path.display())]
    WavChannel {
        path: PathBuf,
        channel: u16,
        channels: u16,
    },
    /// An I/O error on a named file or tool.
    #[error("{what}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// The libltc reference harness failed to build or run.
    #[error("libltc harness: {0}")]
    Harness(String),
}

/// Result alias of flexrec-sync.
pub type Result<T, E = SyncError> = std::result::Result<T, E>;
