//! Replay: visual inspection in rerun, playback onto the bus at the recorded rate, and plugins.
//!
//! - [`inspect`]: logs a session to rerun (timelines, calibrated 3D scene, images, depth, point
//!   clouds, robot data, ground-truth meshes, a default blueprint).
//! - [`plugin`]: the plugin API (time-synchronised bundles with history in, outputs to rerun and
//!   MCAP out); [`stiffness`] is the built-in stiffness estimator.
//! - [`run`]: one pass over a file combining the above.
//! - [`play`]: republishing a file onto the iceoryx2 bus at the recorded timing.
//! - [`geometry`]: poses, the transform tree and depth deprojection.

pub mod bench;
mod clouds;
mod direct_file;
mod error;
pub mod fuzz;
pub mod geometry;
pub mod inspect;
mod jpeg_dc;
pub mod layout;
pub mod play;
pub mod plugin;
pub mod rrd_sink;
pub mod run;
mod rvl;
pub mod stiffness;
pub mod thread_cpu;
mod workers;

pub use error::{ReplayError, Result};
pub use inspect::{InspectOptions, Inspector, RerunTarget};
pub use run::{Progress, Replay, ReplaySummary};

/// The plugins built into flexrec, by name.
pub fn builtin_plugin(name: &str) -> Result<Box<dyn plugin::Plugin>> {
    match name {
        "stiffness" => Ok(Box::new(stiffness::StiffnessPlugin::default())),
        other => Err(ReplayError::Option {
            option: "--plugin",
            value: other.to_string(),
            reason: "unknown plugin (built in: stiffness)".to_string(),
        }),
    }
}
