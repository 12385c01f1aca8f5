//! Capture: the device stand-in processes, the MCAP writer and the `flexrec session` main job.
//!
//! - [`plan`]: what a session records, as the user sets it; [`document`]: the session resolved
//!   once (rig, clocks, streams, calibration) and handed to every device process.
//! - [`streams`]: the stream table (catalogue topics with rates, bus policy and sizes).
//! - [`device`]: the [`device::Device`] of each lab machine and the one loop that runs them.
//! - [`launcher`]: how a session starts its device processes.
//! - [`writer`]: the bus-to-MCAP writer with drop accounting.
//! - [`session`]: the main job tying them together.
//! - [`bench`]: `flexrec bench record` and `flexrec bench align`.

pub mod bench;
pub mod config;
pub mod convert;
pub mod device;
pub mod document;
mod error;
pub mod external;
pub mod fuzz;
pub mod launcher;
pub mod plan;
pub mod remote;
pub mod session;
pub mod streams;
pub mod writer;

pub use error::{RecorderError, Result};
pub use flexrec_sim as sim;

/// Removes the bus files (`/dev/shm`, iceoryx2's directory) of every flexrec bus domain whose
/// processes are all dead ([`flexrec_bus::remove_stale_domains`]), and the join records of
/// sessions that are gone ([`launcher::JoinRecord::running`]).
pub fn bus_cleanup() -> Result<flexrec_bus::DomainCleanup> {
    launcher::JoinRecord::running();
    Ok(flexrec_bus::remove_stale_domains()?)
}
