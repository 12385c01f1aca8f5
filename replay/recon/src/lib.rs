//! Mesh reconstruction: the training-set export, the paper's metrics, the template baseline and
//! the reconstruction model that runs as a replay plugin.

mod error;
pub mod model;
pub mod onnx;

pub use error::{ReconError, Result};
