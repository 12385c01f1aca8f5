//! Capture: the device stand-in processes, the MCAP writer and the `flexrec session` main job.
//!
//! - [`plan`]: what a session records; every device rebuilds the same simulated worlds from it.
//! - [`streams`]: which device publishes which topic, with its bus policy.
//! - [`device`]: the device loops (robot PC, Kinect PC, LTC reader, capture system).
//! - [`ltc_source`]: LTC audio into a host and the online host-to-LTC clock mapping.
//! - [`writer`]: the bus-to-MCAP writer with drop accounting.
//! - [`session`]: the main job tying them together.

pub mod bench;
pub mod config;
pub mod convert;
pub mod device;
mod error;
pub mod ltc_source;
pub mod plan;
pub mod session;
pub mod streams;
pub mod writer;

pub use error::{RecorderError, Result};
pub use flexrec_sim as sim;
