//! The error type of `flexrec-recon`.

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
}

/// Result with [`ReconError`].
pub type Result<T, E = ReconError> = std::result::Result<T, E>;
