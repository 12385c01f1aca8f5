//! Capture: the device stand-in processes, the MCAP writer and the `flexrec session` main job.

pub use flexrec_sim as sim;
