//! The sync screen on a lab monitor: a window that draws the timecode and marker of
//! `flexrec_schemas::sync_screen` at the display's refresh, each refresh showing the LTC value
//! at its predicted photon instant, with the LTC taken from a recording, the bus or an input.
//!
//! - [`source`]: the time sources (an LTC WAV played against the host clock, the LTC reader on
//!   the bus, an audio input) feeding the online host-to-LTC clock mapping;
//! - [`render`]: the window's pixels (the screen texture scaled into its region, the status
//!   strip under it);
//! - [`pacing`]: the refresh schedule and its measured interval, phase and drops;
//! - [`window`]: the winit event loop that ties them together.
//!
//! The window and its pixels go through `winit` (X11) and `softbuffer`; neither gives a vsync
//! signal on X11, so the presents are paced on the host clock at the display's reported (or the
//! configured) refresh rate.

mod input;
pub mod pacing;
pub mod render;
pub mod source;
pub mod window;

pub use input::{CaptureSpec, DEFAULT_CAPTURE_COMMAND};
pub use render::ScreenRegion;
pub use source::{SourceSnapshot, SourceState, TimeSource, TimeSourceSpec};
pub use window::{ScreenOptions, ScreenStarted, run};

use std::path::PathBuf;

/// Errors of the screen program.
#[derive(Debug, thiserror::Error)]
pub enum ScreenError {
    /// An option is out of range.
    #[error("invalid {field}: {value} ({reason})")]
    InvalidOption {
        /// The option.
        field: &'static str,
        /// Its value.
        value: String,
        /// What is wrong.
        reason: String,
    },
    /// The LTC input could not be read (the WAV file, the decoder's options).
    #[error("LTC source {source_name}: {source}")]
    Ltc {
        /// The source (file name, topic or device).
        source_name: String,
        /// Cause.
        #[source]
        source: flexrec_sync::SyncError,
    },
    /// The LTC recording holds no decodable LTC.
    #[error("LTC recording {}: {reason}", path.display())]
    NoLtc {
        /// File.
        path: PathBuf,
        /// What the decoder saw.
        reason: String,
    },
    /// The window system failed (no display, window creation, presenting).
    #[error("window: {reason}")]
    Window {
        /// What failed.
        reason: String,
    },
    /// The audio input could not be opened.
    #[error("audio input {device}: {reason}")]
    Audio {
        /// The device asked for.
        device: String,
        /// What failed.
        reason: String,
    },
    /// The bus could not be joined.
    #[error("bus domain {domain}: {source}")]
    Bus {
        /// The domain.
        domain: String,
        /// Cause.
        #[source]
        source: flexrec_bus::BusError,
    },
    /// A time source's thread could not start.
    #[error("starting thread {name}: {source}")]
    Thread {
        /// Thread name.
        name: &'static str,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
}

/// Result of this crate.
pub type Result<T, E = ScreenError> = std::result::Result<T, E>;

/// Host time now: ns since the Unix epoch on the host's real-time clock, the clock flexrec's
/// devices stamp their samples with.
pub fn host_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}
