//! Mesh reconstruction: the training-set export, the paper's metrics, the template baseline and
//! the reconstruction model that runs as a replay plugin.
//!
//! - [`mesh`]: validated meshes and the unit-cube normalisation; [`sampling`]: surface sampling;
//!   [`spatial`]: closest-point and nearest-neighbour indexes.
//! - [`metrics`]: the paper's metrics (`J`, `CD_UL1`, `L_PFD`, `L_ROI`).
//! - [`recording`]: what a recording says about itself (calibration, template, alignment).
//! - [`input`]: the model's inputs from a replay bundle (shared by the export and the plugin).
//! - [`export`], [`dataset`]: `flexrec export dataset` and the exported layout; [`make`]:
//!   `flexrec dataset make`; [`simset`]: `flexrec dataset sim` (robot frames straight from the
//!   simulator, many contact places per object).
//! - [`eval`]: `flexrec eval` and the `eval` replay plugin.
//! - [`bench`]: `flexrec bench eval` and `flexrec bench recon`.
//! - [`model`]: the reconstruction network (training on the CPU, fast inference);
//!   [`training`]: training on an exported dataset; [`plugin`]: the model as a replay plugin;
//!   [`onnx`]: models from a lab's own code through ONNX Runtime.

pub mod bench;
pub mod dataset;
mod error;
pub mod eval;
pub mod export;
pub mod input;
pub mod make;
pub mod mesh;
pub mod metrics;
pub mod model;
pub mod onnx;
pub mod plugin;
pub mod recording;
pub mod sampling;
pub mod simkinect;
pub mod simset;
pub mod spatial;
pub mod training;

pub use error::{ReconError, Result};
pub use mesh::{Aabb, Mesh, UnitCube};
pub use metrics::{GroundTruth, MeshMetrics, MetricOptions, Normalisation, evaluate};
