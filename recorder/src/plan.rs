//! The plan of a capture session: which object, which protocol, how many sequences, and the
//! simulated worlds every device process rebuilds identically from the same options.

use crate::{RecorderError, Result};
use flexrec_sim::clock::ClockConfig;
use flexrec_sim::{Protocol, World, WorldConfig};
use serde::{Deserialize, Serialize};

/// Pause between two sequences of a session, ns.
pub const SEQUENCE_GAP_NS: i64 = 1_000_000_000;

/// What a session records. Every device process receives these options and rebuilds the same
/// worlds from them, so all sensors observe one consistent scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionPlan {
    /// Object name from the PokeFlex table.
    pub object: String,
    /// Poke or drop.
    pub protocol: Protocol,
    /// Sequences to record.
    pub sequences: u32,
    /// Seed of everything random.
    pub seed: u64,
    /// LTC instant of the session's first sequence, ns since the Unix epoch.
    pub ltc_start_ns: i64,
    /// Kinect PC clock offset at the session start, ns.
    pub kinect_offset_ns: i64,
    /// Kinect PC clock drift, ppm.
    pub kinect_drift_ppm: f64,
    /// Record only this much lab time from the start, ns (`None`: every sequence to its end).
    pub max_duration_ns: Option<i64>,
    /// Per-camera resolution and rate overrides, by camera name (`kinect_0`, `d405_1`, ...).
    #[serde(default)]
    pub cameras: std::collections::BTreeMap<String, CameraSettings>,
}

/// Resolution and rate of one camera (`[cameras.<name>]` of the configuration file). Every key
/// is optional; the rig's value stays where one is missing.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSettings {
    /// Colour width, pixels (the intrinsics are scaled with it).
    pub width: Option<u32>,
    /// Colour height, pixels.
    pub height: Option<u32>,
    /// Depth width, pixels (cameras with depth only).
    pub depth_width: Option<u32>,
    /// Depth height, pixels (cameras with depth only).
    pub depth_height: Option<u32>,
    /// Frame rate, Hz: the camera's native rate divided by a whole number (every k-th frame).
    pub rate_hz: Option<f64>,
}

impl SessionPlan {
    /// A plan with the simulated lab's defaults for `object`: its own sequence count for the
    /// protocol, seed 0, the default Kinect clock error, starting at `ltc_start_ns`.
    pub fn new(object: &str, protocol: Protocol, ltc_start_ns: i64) -> Self {
        let clocks = ClockConfig::default();
        Self {
            object: object.to_string(),
            protocol,
            sequences: flexrec_sim::world::sequences_per_object(0, object, protocol),
            seed: 0,
            ltc_start_ns,
            kinect_offset_ns: clocks.kinect_offset_ns,
            kinect_drift_ppm: clocks.kinect_drift_ppm,
            max_duration_ns: None,
            cameras: std::collections::BTreeMap::new(),
        }
    }

    /// The last LTC instant the session records, ns: the end of the last sequence, or the start
    /// plus `max_duration_ns` when that comes first.
    pub fn end_ltc_ns(&self, worlds: &[World]) -> i64 {
        let end = worlds
            .last()
            .map(|w| w.session_end_ltc_ns())
            .unwrap_or(self.ltc_start_ns);
        match self.max_duration_ns {
            Some(d) => end.min(self.ltc_start_ns + d),
            None => end,
        }
    }

    /// The worlds of the sequences, back to back on one LTC timeline with continuous clocks.
    pub fn worlds(&self) -> Result<Vec<World>> {
        if let Some(d) = self.max_duration_ns
            && d <= 0
        {
            return Err(RecorderError::Config {
                field: "--duration".into(),
                reason: format!("must be positive, got {} s", d as f64 * 1e-9),
            });
        }
        if self.sequences == 0 {
            return Err(RecorderError::Config {
                field: "--sequences".into(),
                reason: "must be at least 1".into(),
            });
        }
        let base = ClockConfig::default();
        let mut worlds = Vec::with_capacity(self.sequences as usize);
        let mut start = self.ltc_start_ns;
        for k in 0..self.sequences {
            let since_t0 = (start - self.ltc_start_ns) as f64;
            // The clocks run on across sequences: each world's offset is the session clock's
            // value at that world's start.
            let kinect_offset =
                self.kinect_offset_ns + (self.kinect_drift_ppm * 1e-6 * since_t0).round() as i64;
            let robot_offset =
                base.robot_offset_ns + (base.robot_drift_ppm * 1e-6 * since_t0).round() as i64;
            let clocks = base
                .clone()
                .session_start_ltc_ns(start)
                .kinect_offset_ns(kinect_offset)
                .kinect_drift_ppm(self.kinect_drift_ppm)
                .robot_offset_ns(robot_offset);
            let config = WorldConfig::new(self.object.clone())
                .seed(self.seed)
                .protocol(self.protocol)
                .sequence_index(k)
                .clocks(clocks);
            let world = World::new(config)?;
            start = world.session_end_ltc_ns() + SEQUENCE_GAP_NS;
            worlds.push(world);
        }
        Ok(worlds)
    }
}
