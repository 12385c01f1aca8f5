//! The plan of a capture session: what the user asks to record, every setting optional.
//!
//! [`SessionPlan`] is the one place a session option lives. It is the `[session]` table of the
//! configuration file, the command line fills it, [`SessionPlan::filled`] gives every unset
//! setting its default, and the methods below derive from it everything the simulated lab needs
//! (the worlds of the sequences, the rig, the renderer and LTC settings), so a device process
//! rebuilds exactly the lab the session planned. The resolved plan travels inside the
//! [`crate::document::SessionDocument`].
//!
//! Adding an option: a field here (with its default and check), its use in one of the methods
//! below, and its command-line flag. The document, its hash, the devices and the recording's
//! metadata pick it up from there.

use crate::{RecorderError, Result};
use flexrec_sim::camera::{Camera, Intrinsics, default_rig};
use flexrec_sim::clock::ClockConfig;
use flexrec_sim::render::RenderConfig;
use flexrec_sim::screen::SyncScreenTiming;
use flexrec_sim::{Protocol, World, WorldConfig};
use flexrec_sync::sim::LtcSourceOptions;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Pause between two sequences of a session, ns.
pub const SEQUENCE_GAP_NS: i64 = 1_000_000_000;
/// The most sequences a session may have (an object's own count is 3 to 8): the worlds of every
/// sequence are built before a session starts.
pub const MAX_SEQUENCES: u32 = 1000;
/// The object recorded when none is named.
pub const DEFAULT_OBJECT: &str = "sponge";

/// What a session records. Every key is optional; [`SessionPlan::filled`] sets the defaults.
/// Field names are the configuration file's `[session]` keys.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionPlan {
    /// Object name from the PokeFlex table. Default: `sponge`.
    pub object: Option<String>,
    /// `poke` or `drop`. Default: poke.
    pub protocol: Option<Protocol>,
    /// Sequences to record. Default: the object's own count (4-8 pokes, 3 drops).
    pub sequences: Option<u32>,
    /// Seed of everything random: the same plan gives the same session. Default: 0.
    pub seed: Option<u64>,
    /// Record only this much lab time from the start, s. Default: every sequence to its end.
    pub duration_s: Option<f64>,
    /// Kinect PC clock minus LTC at the session start, s. Default: 3.25.
    pub kinect_clock_offset_s: Option<f64>,
    /// Kinect PC clock drift against LTC, ppm. Default: 390.
    pub kinect_clock_drift_ppm: Option<f64>,
    /// LTC instant of the session's first sequence, ns since the Unix epoch. Default: now, to
    /// the second.
    pub ltc_start_ns: Option<i64>,
    /// Delay from the sync screen's frame buffer to its photons, ms. Default: 23.5.
    pub screen_latency_ms: Option<f64>,
    /// Per-camera resolution and rate, by camera name (`[cameras.<name>]` of the file).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub cameras: BTreeMap<String, CameraSettings>,
    /// The simulated sync screen's display (`[screen]` of the file).
    #[serde(default, skip_serializing_if = "ScreenSettings::is_unset")]
    pub screen: ScreenSettings,
}

/// The simulated lab monitor that shows the sync screen (`[screen]` of the configuration file):
/// a display with its own refresh clock, as `flexrec screen` drives a real one. Every key is
/// optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScreenSettings {
    /// Nominal refresh rate, Hz. Default 240.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refresh_hz: Option<f64>,
    /// Error of the display's refresh clock, ppm. Default 0 (locked to LTC, as no real monitor
    /// is).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clock_ppm: Option<f64>,
    /// Where the refreshes fall: the first refresh after the session's LTC start comes this
    /// fraction of a period after it (0..1). Default 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phase: Option<f64>,
    /// Frame-buffer-to-photon latency, ms. Default: the session's `screen_latency_ms` (23.5).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_ms: Option<f64>,
    /// The latency the screen program adds to its present times (`flexrec screen
    /// --latency-ms`), ms. Default 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted_latency_ms: Option<f64>,
    /// Standard deviation of each refresh's photon instant, microseconds. Default 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub jitter_us: Option<f64>,
}

impl ScreenSettings {
    /// Whether no key is set.
    pub fn is_unset(&self) -> bool {
        *self == ScreenSettings::default()
    }

    /// Each key of `self`, else `other`'s.
    pub fn or(&self, other: &ScreenSettings) -> ScreenSettings {
        ScreenSettings {
            refresh_hz: self.refresh_hz.or(other.refresh_hz),
            clock_ppm: self.clock_ppm.or(other.clock_ppm),
            phase: self.phase.or(other.phase),
            latency_ms: self.latency_ms.or(other.latency_ms),
            predicted_latency_ms: self.predicted_latency_ms.or(other.predicted_latency_ms),
            jitter_us: self.jitter_us.or(other.jitter_us),
        }
    }
}

/// Resolution and rate of one camera (`[cameras.<name>]` of the configuration file). Every key
/// is optional; the rig's value stays where one is missing.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSettings {
    /// Colour width, pixels (the intrinsics are scaled with it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    /// Colour height, pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    /// Depth width, pixels (cameras with depth only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_width: Option<u32>,
    /// Depth height, pixels (cameras with depth only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_height: Option<u32>,
    /// Frame rate, Hz: the camera's native rate divided by a whole number (every k-th frame).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
}

fn config_err(field: &str, reason: impl Into<String>) -> RecorderError {
    RecorderError::Config {
        field: field.to_string(),
        reason: reason.into(),
    }
}

impl SessionPlan {
    /// A plan for `object` under `protocol`, every other setting at its default.
    pub fn new(object: &str, protocol: Protocol) -> Self {
        Self {
            object: Some(object.to_string()),
            protocol: Some(protocol),
            ..Self::default()
        }
    }

    /// Fills `self` with `other`'s settings where `self` has none (command line over file).
    pub fn or(mut self, other: &SessionPlan) -> Self {
        macro_rules! take {
            ($($f:ident),*) => { $( if self.$f.is_none() { self.$f = other.$f.clone(); } )* };
        }
        take!(
            object,
            protocol,
            sequences,
            seed,
            duration_s,
            kinect_clock_offset_s,
            kinect_clock_drift_ppm,
            ltc_start_ns,
            screen_latency_ms
        );
        for (name, settings) in &other.cameras {
            self.cameras
                .entry(name.clone())
                .or_insert_with(|| settings.clone());
        }
        self.screen = self.screen.or(&other.screen);
        self
    }

    /// The plan with every unset setting at its default (`now_ns`: the wall clock, ns since the
    /// Unix epoch, for the LTC start), checked.
    pub fn filled(&self, now_ns: i64) -> Result<Self> {
        let clocks = ClockConfig::default();
        let mut p = self.clone();
        let object = p
            .object
            .get_or_insert_with(|| DEFAULT_OBJECT.to_string())
            .clone();
        let protocol = *p.protocol.get_or_insert(Protocol::Poke);
        let seed = *p.seed.get_or_insert(0);
        p.sequences.get_or_insert_with(|| {
            flexrec_sim::world::sequences_per_object(seed, &object, protocol)
        });
        p.kinect_clock_offset_s
            .get_or_insert(clocks.kinect_offset_ns as f64 * 1e-9);
        p.kinect_clock_drift_ppm
            .get_or_insert(clocks.kinect_drift_ppm);
        p.ltc_start_ns
            .get_or_insert(now_ns.div_euclid(1_000_000_000) * 1_000_000_000);
        p.screen_latency_ms
            .get_or_insert(SyncScreenTiming::default().latency_ns() as f64 * 1e-6);
        p.check()?;
        Ok(p)
    }

    /// Checks every setting that is set; errors name the configuration key.
    pub fn check(&self) -> Result<()> {
        if let Some(n) = self.sequences
            && n == 0
        {
            return Err(config_err("sequences", "must be at least 1, got 0"));
        }
        if let Some(n) = self.sequences
            && n > MAX_SEQUENCES
        {
            return Err(config_err(
                "sequences",
                format!("{n} is more than the {MAX_SEQUENCES} a session may have"),
            ));
        }
        if let Some(d) = self.duration_s
            && !(d.is_finite() && d > 0.0)
        {
            return Err(config_err(
                "duration_s",
                format!("must be a positive number of seconds, got {d}"),
            ));
        }
        if let Some(o) = self.kinect_clock_offset_s
            && !(o.is_finite() && o.abs() < 86_400.0)
        {
            return Err(config_err(
                "kinect_clock_offset_s",
                format!("{o} s is out of range (|offset| < 1 day)"),
            ));
        }
        if let Some(ppm) = self.kinect_clock_drift_ppm
            && !(ppm.is_finite() && ppm.abs() <= flexrec_sim::clock::MAX_DRIFT_PPM)
        {
            return Err(config_err(
                "kinect_clock_drift_ppm",
                format!(
                    "{ppm} ppm is out of range (|drift| <= {} ppm)",
                    flexrec_sim::clock::MAX_DRIFT_PPM
                ),
            ));
        }
        if let Some(ms) = self.screen_latency_ms
            && !(ms.is_finite() && (0.0..=500.0).contains(&ms))
        {
            return Err(config_err(
                "screen_latency_ms",
                format!("{ms} ms is out of range (0 to 500 ms)"),
            ));
        }
        if let Some(p) = self.screen.phase
            && !(p.is_finite() && (0.0..1.0).contains(&p))
        {
            return Err(config_err(
                "[screen] phase",
                format!("{p} is out of range (0 <= phase < 1 refresh period)"),
            ));
        }
        self.screen_timing()?;
        Ok(())
    }

    /// The object (default `sponge`).
    pub fn object(&self) -> &str {
        self.object.as_deref().unwrap_or(DEFAULT_OBJECT)
    }
    /// The protocol (default poke).
    pub fn protocol(&self) -> Protocol {
        self.protocol.unwrap_or(Protocol::Poke)
    }
    /// The seed (default 0).
    pub fn seed(&self) -> u64 {
        self.seed.unwrap_or(0)
    }
    /// The number of sequences (default: the object's own count).
    pub fn sequences(&self) -> u32 {
        self.sequences.unwrap_or_else(|| {
            flexrec_sim::world::sequences_per_object(self.seed(), self.object(), self.protocol())
        })
    }
    /// The LTC instant of the first sequence, ns (0 until [`SessionPlan::filled`] set it).
    pub fn ltc_start_ns(&self) -> i64 {
        self.ltc_start_ns.unwrap_or(0)
    }
    /// The lab time recorded from the start, ns (`None`: every sequence to its end).
    pub fn max_duration_ns(&self) -> Option<i64> {
        self.duration_s.map(|d| (d * 1e9).round() as i64)
    }

    fn kinect_offset_ns(&self) -> i64 {
        self.kinect_clock_offset_s
            .map(|s| (s * 1e9).round() as i64)
            .unwrap_or(ClockConfig::default().kinect_offset_ns)
    }
    fn kinect_drift_ppm(&self) -> f64 {
        self.kinect_clock_drift_ppm
            .unwrap_or(ClockConfig::default().kinect_drift_ppm)
    }

    /// The worlds of the sequences, back to back on one LTC timeline with continuous clocks.
    pub fn worlds(&self) -> Result<Vec<World>> {
        self.check()?;
        let base = ClockConfig::default();
        // The clocks run on across sequences: each world's offset is the session clock's value
        // at that world's start.
        let start = self.ltc_start_ns();
        let kinect =
            flexrec_base::LinearClock::new(self.kinect_offset_ns(), self.kinect_drift_ppm(), start);
        let robot =
            flexrec_base::LinearClock::new(base.robot_offset_ns, base.robot_drift_ppm, start);
        let mut worlds = Vec::new();
        let mut t = start;
        for k in 0..self.sequences() {
            let clocks = base
                .clone()
                .session_start_ltc_ns(t)
                .kinect_offset_ns(kinect.offset_at_ns(t))
                .kinect_drift_ppm(kinect.drift_ppm)
                .robot_offset_ns(robot.offset_at_ns(t));
            let config = WorldConfig::new(self.object().to_string())
                .seed(self.seed())
                .protocol(self.protocol())
                .sequence_index(k)
                .clocks(clocks);
            let world = World::new(config).map_err(|e| match e {
                flexrec_sim::SimError::UnknownObject { .. } => config_err("object", e.to_string()),
                e => e.into(),
            })?;
            t = world.session_end_ltc_ns() + SEQUENCE_GAP_NS;
            worlds.push(world);
        }
        Ok(worlds)
    }

    /// The last LTC instant the session records, ns: the end of the last sequence, or the start
    /// plus the duration when that comes first.
    pub fn end_ltc_ns(&self, worlds: &[World]) -> i64 {
        let end = worlds
            .last()
            .map(|w| w.session_end_ltc_ns())
            .unwrap_or(self.ltc_start_ns());
        match self.max_duration_ns() {
            Some(d) => end.min(self.ltc_start_ns() + d),
            None => end,
        }
    }

    /// The rig of the session: the simulated lab's cameras with the plan's resolution and rate
    /// settings applied; errors name the `[cameras.<name>]` key.
    pub fn rig(&self, worlds: &[World]) -> Result<Vec<Camera>> {
        let first = worlds
            .first()
            .ok_or_else(|| config_err("sequences", "the session has no sequence"))?;
        let mut cameras = default_rig(first.layout())?;
        for name in self.cameras.keys() {
            if !cameras.iter().any(|c| c.id.as_str() == name) {
                let known: Vec<&str> = cameras.iter().map(|c| c.id.as_str()).collect();
                return Err(config_err(
                    &format!("[cameras.{name}]"),
                    format!("no such camera (the rig has {})", known.join(", ")),
                ));
            }
        }
        for cam in &mut cameras {
            let Some(set) = self.cameras.get(cam.id.as_str()) else {
                continue;
            };
            let key = |k: &str| format!("[cameras.{}] {k}", cam.id.as_str());
            for (k, v) in [
                ("width", set.width),
                ("height", set.height),
                ("depth_width", set.depth_width),
                ("depth_height", set.depth_height),
            ] {
                if let Some(v) = v
                    && !(16..=4096).contains(&v)
                {
                    return Err(config_err(
                        &key(k),
                        format!("{v} pixels: must be 16 to 4096"),
                    ));
                }
            }
            cam.color = scaled(&cam.color, set.width, set.height);
            if set.depth_width.is_some() || set.depth_height.is_some() {
                let Some(depth) = cam.depth.as_mut() else {
                    let k = if set.depth_width.is_some() {
                        "depth_width"
                    } else {
                        "depth_height"
                    };
                    return Err(config_err(&key(k), "this camera has no depth stream"));
                };
                depth.intrinsics = scaled(&depth.intrinsics, set.depth_width, set.depth_height);
            }
            let native = f64::from(first.clocks().fps(cam.id));
            if let Some(rate) = set.rate_hz {
                let k = (native / rate).round();
                if !(rate.is_finite() && rate > 0.0 && k >= 1.0 && (native / k - rate).abs() < 1e-6)
                {
                    return Err(config_err(
                        &key("rate_hz"),
                        format!(
                            "{rate} Hz: must be the camera's native {native} Hz divided by a whole number (e.g. {native}, {}, {})",
                            native / 2.0,
                            native / 3.0
                        ),
                    ));
                }
                cam.frame_rate_hz = native / k;
            }
            cam.validate()?;
        }
        Ok(cameras)
    }

    /// Every k-th frame of the native schedule `camera` publishes (1 unless its rate is set).
    pub fn frame_step(&self, world: &World, camera: &Camera) -> u64 {
        if self
            .cameras
            .get(camera.id.as_str())
            .and_then(|s| s.rate_hz)
            .is_none()
        {
            return 1;
        }
        let native = f64::from(world.clocks().fps(camera.id));
        ((native / camera.frame_rate_hz).round() as u64).max(1)
    }

    /// The sync screen's display: `[screen]`, with `screen_latency_ms` as its latency unless
    /// `[screen] latency_ms` is set. Errors name the key.
    pub fn screen_timing(&self) -> Result<SyncScreenTiming> {
        let s = &self.screen;
        let mut b = SyncScreenTiming::builder();
        if let Some(hz) = s.refresh_hz {
            b = b.refresh_hz(hz);
        }
        if let Some(ppm) = s.clock_ppm {
            b = b.clock_ppm(ppm);
        }
        if let Some(ms) = s.latency_ms.or(self.screen_latency_ms) {
            if !ms.is_finite() {
                return Err(config_err("[screen] latency_ms", format!("{ms} ms")));
            }
            b = b.latency_ns((ms * 1e6).round() as i64);
        }
        if let Some(ms) = s.predicted_latency_ms {
            if !ms.is_finite() {
                return Err(config_err(
                    "[screen] predicted_latency_ms",
                    format!("{ms} ms"),
                ));
            }
            b = b.predicted_latency_ns((ms * 1e6).round() as i64);
        }
        if let Some(us) = s.jitter_us {
            b = b.jitter_ns(us * 1e3);
        }
        // Unset: refresh 0 at LTC 0 (the locked panel). Set: refresh 0 comes `phase` periods
        // after the start.
        if let (Some(p), Some(start)) = (s.phase, self.ltc_start_ns) {
            let nominal = b.build()?;
            let period = nominal.refresh_time_ns(1) - nominal.refresh_time_ns(0);
            b = b.refresh_phase_ns(start + (p * period as f64).round() as i64);
        }
        Ok(b.build()?)
    }

    /// The renderer's settings: the seed and the sync screen.
    pub fn render_config(&self) -> Result<RenderConfig> {
        Ok(RenderConfig::builder()
            .seed(self.seed())
            .screen_timing(self.screen_timing()?)
            .build()?)
    }

    /// How the sync box's LTC reaches the LTC-reading hosts (robot PC, LTC reader).
    pub fn ltc_source_options(&self) -> LtcSourceOptions {
        LtcSourceOptions::new().seed(self.seed())
    }
}

/// Scales `intr` to `width` x `height` (principal point on pixel centres, distortion unchanged).
fn scaled(intr: &Intrinsics, width: Option<u32>, height: Option<u32>) -> Intrinsics {
    let (w, h) = (width.unwrap_or(intr.width), height.unwrap_or(intr.height));
    let (sx, sy) = (
        f64::from(w) / f64::from(intr.width),
        f64::from(h) / f64::from(intr.height),
    );
    Intrinsics {
        width: w,
        height: h,
        fx: intr.fx * sx,
        fy: intr.fy * sy,
        cx: (intr.cx + 0.5) * sx - 0.5,
        cy: (intr.cy + 0.5) * sy - 0.5,
        distortion: intr.distortion,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filled_sets_every_default_and_keeps_what_is_set() {
        let p = SessionPlan {
            seed: Some(3),
            duration_s: Some(2.0),
            ..SessionPlan::default()
        }
        .filled(1_773_480_600_123_456_789)
        .expect("valid");
        assert_eq!(p.object(), "sponge");
        assert_eq!(p.seed, Some(3));
        assert_eq!(p.ltc_start_ns, Some(1_773_480_600_000_000_000));
        assert!(p.sequences.is_some() && p.kinect_clock_drift_ppm == Some(390.0));
        assert_eq!(p.max_duration_ns(), Some(2_000_000_000));
        // Filling again changes nothing.
        assert_eq!(p.filled(0).expect("valid"), p);
    }

    #[test]
    fn command_line_wins_over_the_file() {
        let file = SessionPlan {
            object: Some("foam_dice".into()),
            seed: Some(7),
            ..SessionPlan::default()
        };
        let cli = SessionPlan {
            seed: Some(1),
            ..SessionPlan::default()
        };
        let p = cli.or(&file);
        assert_eq!((p.object(), p.seed()), ("foam_dice", 1));
    }

    #[test]
    fn bad_settings_name_their_key() {
        for (plan, key) in [
            (
                SessionPlan {
                    sequences: Some(0),
                    ..SessionPlan::default()
                },
                "sequences",
            ),
            (
                SessionPlan {
                    duration_s: Some(-1.0),
                    ..SessionPlan::default()
                },
                "duration_s",
            ),
            (
                SessionPlan {
                    screen_latency_ms: Some(f64::NAN),
                    ..SessionPlan::default()
                },
                "screen_latency_ms",
            ),
            (
                SessionPlan {
                    object: Some("teapot".into()),
                    ..SessionPlan::default()
                },
                "object",
            ),
        ] {
            let e = plan
                .filled(0)
                .and_then(|p| p.worlds().map(|_| ()))
                .expect_err("refused")
                .to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
    }
}
