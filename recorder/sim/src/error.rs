//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while building or sampling the simulated lab.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A line of the embedded object table could not be parsed.
    #[error("object table line {line}: field `{field}`: {message} (value {value:?})")]
    ObjectTable {
        /// 1-based line number in `pokeflex_objects.csv`.
        line: usize,
        /// Column name.
        field: &'static str,
        /// The offending text.
        value: String,
        /// What is wrong with it.
        message: String,
    },
    /// The requested object is not one of the 18 PokeFlex objects.
    #[error("unknown object {name:?}; known objects: {known}")]
    UnknownObject {
        /// The name asked for.
        name: String,
        /// Comma-separated list of valid names.
        known: String,
    },
    /// A configuration value is out of its valid range.
    #[error("invalid {field} = {value}: {message}")]
    InvalidConfig {
        /// The configuration field.
        field: &'static str,
        /// The value given, rendered as text.
        value: String,
        /// The valid range or the reason.
        message: String,
    },
    /// A camera id string is not one of the six simulated cameras.
    #[error(
        "unknown camera id {0:?}; expected one of kinect_0, kinect_1, d405_0, d405_1, mvs_0, mvs_1"
    )]
    UnknownCamera(String),
    /// A frame index beyond the session was requested.
    #[error("camera {camera} frame {index} is outside the session ({count} frames)")]
    FrameOutOfRange {
        /// Camera id.
        camera: &'static str,
        /// Requested frame index.
        index: u64,
        /// Number of frames the camera captures in the session.
        count: u64,
    },
    /// A robot sample beyond the session was requested.
    #[error("robot sample {index} is outside the session ({count} samples)")]
    SampleOutOfRange {
        /// Requested sample index.
        index: u64,
        /// Number of robot samples in the session (0 in drop sessions).
        count: u64,
    },
    /// Input to a fit does not have the required shape.
    #[error("stiffness fit: {0}")]
    Fit(String),
    /// A mesh failed a structural check.
    #[error("mesh {name}: {message}")]
    Mesh {
        /// Which mesh.
        name: String,
        /// What is wrong.
        message: String,
    },
    /// Writing the ground-truth sidecar failed.
    #[error("ground-truth sidecar {path}: {message}")]
    Sidecar {
        /// Target path.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Result alias for this crate.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
