//! Mesh reconstruction: the training-set export, the paper's metrics, the template baseline and
//! the reconstruction model that runs as a replay plugin.
//!
//! So far: validated meshes and the unit-cube normalisation ([`mesh`]), surface sampling
//! ([`sampling`]), closest-point and nearest-neighbour indexes ([`spatial`]) and the paper's
//! metrics ([`metrics`]).

mod error;
pub mod mesh;
pub mod metrics;
pub mod model;
pub mod sampling;
pub mod spatial;

pub use error::{ReconError, Result};
pub use mesh::{Aabb, Mesh, UnitCube};
pub use metrics::{GroundTruth, MeshMetrics, MetricOptions, Normalisation, evaluate};
