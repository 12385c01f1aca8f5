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
    /// A mesh does not have the topology (vertex or triangle count) that something built for
    /// another mesh expects, e.g. surface samples re-evaluated on a mesh of other triangles.
    #[error("mesh {what}: expected {expected}, found {found}")]
    TopologyMismatch {
        /// Which mesh.
        what: String,
        /// What was expected (counts, and of which mesh).
        expected: String,
        /// What the mesh has.
        found: String,
    },
    /// An option or argument is out of its range.
    #[error("option {name} = {value}: {reason}")]
    InvalidOption {
        /// The option's name.
        name: &'static str,
        /// The value given.
        value: String,
        /// Which values are accepted.
        reason: String,
    },
    /// A spatial index could not be built.
    #[error("spatial index over {what}: {reason}")]
    Index {
        /// What the index was built over.
        what: String,
        /// Why it failed.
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
    /// A recording could not be read (the file layer's error names the file and offset).
    #[error(transparent)]
    File(#[from] flexrec_schemas::Error),
    /// A replay pass failed.
    #[error(transparent)]
    Replay(#[from] flexrec_replay::ReplayError),
    /// Recording a session failed.
    #[error(transparent)]
    Recorder(#[from] flexrec_recorder::RecorderError),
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
