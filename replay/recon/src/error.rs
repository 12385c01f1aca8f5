//! The error type of `flexrec-recon`.

use std::path::PathBuf;

/// Everything that can go wrong exporting, scoring or reconstructing meshes.
#[derive(Debug, thiserror::Error)]
pub enum ReconError {
    /// A mesh is unusable (empty, an index out of range, a non-finite vertex).
    #[error("mesh {what}: {reason}")]
    Mesh {
        /// Which mesh (a topic, a file, `prediction`, `ground truth`).
        what: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A model input (an example, a history, a point cloud) is unusable.
    #[error("model input {what}: {reason}")]
    Input {
        /// Which input (`example 12`, `robot history`, `cloud 3`).
        what: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A model or training option is out of range.
    #[error("model option {option}: {reason}")]
    Config {
        /// The option's name, as its builder setter spells it.
        option: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// A checkpoint file does not fit what was asked for (wrong input kind, version, shapes) or
    /// cannot be parsed.
    #[error("checkpoint {}: expected {expected}, found {found}", path.display())]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What the loader expected.
        expected: String,
        /// What the file holds instead.
        found: String,
    },
    /// An ONNX model file does not follow flexrec's I/O contract (see [`crate::onnx`]) or cannot
    /// be parsed.
    #[error("ONNX model {}: expected {expected}, found {found}", path.display())]
    OnnxModel {
        /// The model file.
        path: PathBuf,
        /// What the contract expects.
        expected: String,
        /// What the file holds instead.
        found: String,
    },
    /// The ONNX Runtime library cannot be found or loaded.
    #[error("ONNX Runtime: {reason}")]
    OnnxRuntime {
        /// What was tried and how to fix it.
        reason: String,
    },
    /// Running an ONNX model failed.
    #[error("ONNX model {}: {reason}", path.display())]
    OnnxRun {
        /// The model file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A tensor operation of the model failed (a shape mismatch is a bug in the model code).
    #[error("tensor computation: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Training diverged: the loss or a parameter became non-finite.
    #[error("training diverged at epoch {epoch}, step {step}: {reason}")]
    Diverged {
        /// Epoch (0-based) where it happened.
        epoch: usize,
        /// Optimiser step (0-based, counted over the whole run).
        step: usize,
        /// What was non-finite.
        reason: String,
    },
}

/// Result with [`ReconError`].
pub type Result<T, E = ReconError> = std::result::Result<T, E>;
