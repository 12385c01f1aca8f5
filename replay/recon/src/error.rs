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
}

/// Result with [`ReconError`].
pub type Result<T, E = ReconError> = std::result::Result<T, E>;
