//! The clocks of the simulated lab and the true capture instants of every camera frame.
//!
//! The LTC reference (the Atomos UltraSync timecode) is the ground-truth time axis, in ns since
//! the Unix epoch. The robot PC and the Kinect PC run free clocks modelled as
//! `t_device = t_ltc + offset + drift_ppm * 1e-6 * (t_ltc - t0)` with `t0` the session's first
//! LTC instant; reported timestamps add Gaussian jitter. The capture-system cameras are
//! LTC-locked. The two Kinects are hardware-synced (kinect_1 subordinate with a configurable
//! delay, depth exposure delayed from colour).

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::noise::{Stream, normal_at};
use crate::scene::CameraId;

/// A free-running clock relative to LTC: `t_device = t_ltc + offset + drift_ppm·1e-6·(t_ltc − t0)`
/// (the shared model; the reference timeline here is LTC, the clock a host's).
pub use flexrec_base::LinearClock;

/// Clock and camera timing parameters of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClockConfig {
    /// Session start, LTC ns since epoch.
    pub session_start_ltc_ns: i64,
    /// Kinect PC clock offset, ns.
    pub kinect_offset_ns: i64,
    /// Kinect PC clock drift, ppm.
    pub kinect_drift_ppm: f64,
    /// Kinect timestamp jitter, standard deviation, ns.
    pub kinect_jitter_ns: f64,
    /// kinect_1 exposure delay after kinect_0, ns.
    pub kinect_subordinate_delay_ns: i64,
    /// Depth mid-exposure delay after colour, ns (at least 160 µs).
    pub kinect_depth_delay_ns: i64,
    /// Kinect colour exposure time, ns.
    pub kinect_color_exposure_ns: i64,
    /// Kinect depth (IR) exposure time, ns.
    pub kinect_depth_exposure_ns: i64,
    /// Robot PC clock offset, ns.
    pub robot_offset_ns: i64,
    /// Robot PC clock drift, ppm.
    pub robot_drift_ppm: f64,
    /// Robot-PC timestamp jitter of robot samples and D405 frames, standard deviation, ns.
    pub robot_jitter_ns: f64,
    /// D405 exposure time, ns.
    pub d405_exposure_ns: i64,
    /// Capture-system camera exposure time, ns.
    pub mvs_exposure_ns: i64,
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig {
            session_start_ltc_ns: 1_773_480_600_000_000_000,
            kinect_offset_ns: 3_250_000_000,
            kinect_drift_ppm: 390.0,
            kinect_jitter_ns: 20_000.0,
            kinect_subordinate_delay_ns: 160_000,
            kinect_depth_delay_ns: 160_000,
            kinect_color_exposure_ns: 8_000_000,
            kinect_depth_exposure_ns: 12_800_000,
            robot_offset_ns: 1_800_000,
            robot_drift_ppm: 12.0,
            robot_jitter_ns: 50_000.0,
            d405_exposure_ns: 4_000_000,
            mvs_exposure_ns: 5_000_000,
        }
    }
}

impl ClockConfig {
    /// Session start, LTC ns since the Unix epoch. Default `1_773_480_600_000_000_000`
    /// (2026-03-14T09:30:00Z).
    pub fn session_start_ltc_ns(mut self, v: i64) -> Self {
        self.session_start_ltc_ns = v;
        self
    }
    /// Kinect PC clock offset from LTC at session start. Default 3.25 s.
    pub fn kinect_offset_ns(mut self, v: i64) -> Self {
        self.kinect_offset_ns = v;
        self
    }
    /// Kinect PC clock drift. Default 390 ppm.
    pub fn kinect_drift_ppm(mut self, v: f64) -> Self {
        self.kinect_drift_ppm = v;
        self
    }
    /// Kinect timestamp jitter (standard deviation). Default 20 µs.
    pub fn kinect_jitter_ns(mut self, v: f64) -> Self {
        self.kinect_jitter_ns = v;
        self
    }
    /// Exposure delay of the subordinate kinect_1 after kinect_0. Default 160 µs.
    pub fn kinect_subordinate_delay_ns(mut self, v: i64) -> Self {
        self.kinect_subordinate_delay_ns = v;
        self
    }
    /// Depth delay after colour. Default 160 µs (the minimum accepted).
    pub fn kinect_depth_delay_ns(mut self, v: i64) -> Self {
        self.kinect_depth_delay_ns = v;
        self
    }
    /// Kinect colour exposure. Default 8 ms.
    pub fn kinect_color_exposure_ns(mut self, v: i64) -> Self {
        self.kinect_color_exposure_ns = v;
        self
    }
    /// Kinect depth exposure. Default 12.8 ms.
    pub fn kinect_depth_exposure_ns(mut self, v: i64) -> Self {
        self.kinect_depth_exposure_ns = v;
        self
    }
    /// Robot PC clock offset from LTC at session start. Default 1.8 ms.
    pub fn robot_offset_ns(mut self, v: i64) -> Self {
        self.robot_offset_ns = v;
        self
    }
    /// Robot PC clock drift. Default 12 ppm.
    pub fn robot_drift_ppm(mut self, v: f64) -> Self {
        self.robot_drift_ppm = v;
        self
    }
    /// Robot PC timestamp jitter (standard deviation). Default 50 µs.
    pub fn robot_jitter_ns(mut self, v: f64) -> Self {
        self.robot_jitter_ns = v;
        self
    }
    /// D405 exposure. Default 4 ms.
    pub fn d405_exposure_ns(mut self, v: i64) -> Self {
        self.d405_exposure_ns = v;
        self
    }
    /// Capture-system exposure. Default 5 ms (longer than a 240 Hz refresh, so every frame spans a change of the sync screen's marker).
    pub fn mvs_exposure_ns(mut self, v: i64) -> Self {
        self.mvs_exposure_ns = v;
        self
    }

    /// Checks ranges: drifts within ±2000 ppm, jitters and delays non-negative, depth delay
    /// at least 160 µs, exposures positive and shorter than a 60 Hz frame.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, value: String, message: &str| {
            Err(SimError::InvalidConfig {
                field,
                value,
                message: message.to_string(),
            })
        };
        for (field, v) in [
            ("kinect_drift_ppm", self.kinect_drift_ppm),
            ("robot_drift_ppm", self.robot_drift_ppm),
        ] {
            if !(v.is_finite() && v.abs() <= MAX_DRIFT_PPM) {
                return bad(field, v.to_string(), "expected a drift within ±2000 ppm");
            }
        }
        for (field, v) in [
            ("kinect_jitter_ns", self.kinect_jitter_ns),
            ("robot_jitter_ns", self.robot_jitter_ns),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(
                    field,
                    v.to_string(),
                    "expected a non-negative standard deviation",
                );
            }
        }
        if self.kinect_subordinate_delay_ns < 0 {
            return bad(
                "kinect_subordinate_delay_ns",
                self.kinect_subordinate_delay_ns.to_string(),
                "must be >= 0",
            );
        }
        if self.kinect_depth_delay_ns < 160_000 {
            return bad(
                "kinect_depth_delay_ns",
                self.kinect_depth_delay_ns.to_string(),
                "must be >= 160000 (160 µs)",
            );
        }
        for (field, v) in [
            ("kinect_color_exposure_ns", self.kinect_color_exposure_ns),
            ("kinect_depth_exposure_ns", self.kinect_depth_exposure_ns),
            ("d405_exposure_ns", self.d405_exposure_ns),
            ("mvs_exposure_ns", self.mvs_exposure_ns),
        ] {
            if !(1..16_000_000).contains(&v) {
                return bad(
                    field,
                    v.to_string(),
                    "expected an exposure in 1 ns ..< 16 ms",
                );
            }
        }
        Ok(())
    }
}

/// A camera stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StreamKind {
    /// Colour images.
    Color,
    /// Depth images (Kinect, D405).
    Depth,
}

/// The timing of one camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameTiming {
    /// Which camera.
    pub camera: CameraId,
    /// Which stream.
    pub stream: StreamKind,
    /// Frame index within the session, from 0.
    pub index: u64,
    /// Exposure start, LTC ns.
    pub exposure_start_ltc_ns: i64,
    /// Mid-exposure, LTC ns (the instant the frame depicts).
    pub mid_exposure_ltc_ns: i64,
    /// Exposure end, LTC ns.
    pub exposure_end_ltc_ns: i64,
    /// The timestamp the device reports, in the device's clock (Kinect PC clock for Kinects,
    /// robot PC clock for D405s, LTC for the capture-system cameras), ns.
    pub device_timestamp_ns: i64,
}

/// Per-session timing model of all clocks and cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionClocks {
    /// The parameters.
    pub config: ClockConfig,
    /// The Kinect PC clock.
    pub kinect_clock: LinearClock,
    /// The robot PC clock.
    pub robot_clock: LinearClock,
    /// Session length, ns of LTC.
    pub session_duration_ns: i64,
    /// Capture-system frame rate (30 for poking, 60 for dropping).
    pub mvs_fps: u32,
    /// Kinect PC time of kinect_0's first colour mid-exposure, ns.
    pub kinect_first_mid_device_ns: i64,
    /// Robot PC time of each D405's first mid-exposure, ns.
    pub d405_first_mid_robot_ns: [i64; 2],
    /// Robot PC time of the first robot sample, ns.
    pub robot_first_sample_robot_ns: i64,
    /// Noise seed for timestamp jitter.
    pub jitter_seed: u64,
}

/// Largest clock drift accepted by [`ClockConfig::validate`], ppm.
pub const MAX_DRIFT_PPM: f64 = 2000.0;

/// Nominal Kinect and D405 frame period, ns of their own clock (30 Hz).
pub const PERIOD_30HZ_NS: f64 = 1e9 / 30.0;

impl SessionClocks {
    /// Builds the timing model. `phases01` are four values in `[0, 1)` setting the phase of the
    /// Kinect, the two D405 and the robot sampling grids relative to the session start.
    pub fn new(
        config: ClockConfig,
        session_duration_ns: i64,
        mvs_fps: u32,
        phases01: [f64; 4],
        jitter_seed: u64,
    ) -> Result<Self> {
        config.validate()?;
        if session_duration_ns <= 0 {
            return Err(SimError::InvalidConfig {
                field: "session_duration_ns",
                value: session_duration_ns.to_string(),
                message: "must be positive".into(),
            });
        }
        let t0 = config.session_start_ltc_ns;
        let kinect_clock = LinearClock::new(config.kinect_offset_ns, config.kinect_drift_ppm, t0);
        let robot_clock = LinearClock::new(config.robot_offset_ns, config.robot_drift_ppm, t0);
        let kinect_first_mid_device_ns =
            kinect_clock.clock_time_ns(t0) + (phases01[0] * PERIOD_30HZ_NS) as i64;
        let r0 = robot_clock.clock_time_ns(t0);
        let d405_first_mid_robot_ns = [
            r0 + (phases01[1] * PERIOD_30HZ_NS) as i64,
            r0 + (phases01[2] * PERIOD_30HZ_NS) as i64,
        ];
        let robot_first_sample_robot_ns =
            r0 + (phases01[3] * 1e9 / crate::robot::ROBOT_RATE_HZ) as i64;
        Ok(SessionClocks {
            config,
            kinect_clock,
            robot_clock,
            session_duration_ns,
            mvs_fps,
            kinect_first_mid_device_ns,
            d405_first_mid_robot_ns,
            robot_first_sample_robot_ns,
            jitter_seed,
        })
    }

    /// First LTC instant of the session.
    pub fn session_start_ltc_ns(&self) -> i64 {
        self.config.session_start_ltc_ns
    }

    /// One past the last LTC instant of the session.
    pub fn session_end_ltc_ns(&self) -> i64 {
        self.config.session_start_ltc_ns + self.session_duration_ns
    }

    /// Nominal frame rate of a camera, Hz.
    pub fn fps(&self, camera: CameraId) -> u32 {
        if camera.is_mvs() { self.mvs_fps } else { 30 }
    }

    fn exposure_ns(&self, camera: CameraId, stream: StreamKind) -> i64 {
        match (camera, stream) {
            (c, StreamKind::Color) if c.is_kinect() => self.config.kinect_color_exposure_ns,
            (c, StreamKind::Depth) if c.is_kinect() => self.config.kinect_depth_exposure_ns,
            (c, _) if c.is_d405() => self.config.d405_exposure_ns,
            _ => self.config.mvs_exposure_ns,
        }
    }

    /// The unjittered mid-exposure in the camera's own clock and its LTC instant.
    fn mid_exposure(&self, camera: CameraId, stream: StreamKind, index: u64) -> (i64, i64) {
        let k = index as f64;
        match camera {
            CameraId::Kinect0 | CameraId::Kinect1 => {
                let mut dev = self.kinect_first_mid_device_ns + (k * PERIOD_30HZ_NS).round() as i64;
                if camera == CameraId::Kinect1 {
                    dev += self.config.kinect_subordinate_delay_ns;
                }
                if stream == StreamKind::Depth {
                    dev += self.config.kinect_depth_delay_ns;
                }
                (dev, self.kinect_clock.reference_time_ns(dev))
            }
            CameraId::D405_0 | CameraId::D405_1 => {
                let i = usize::from(camera == CameraId::D405_1);
                let dev = self.d405_first_mid_robot_ns[i] + (k * PERIOD_30HZ_NS).round() as i64;
                (dev, self.robot_clock.reference_time_ns(dev))
            }
            CameraId::Mvs0 | CameraId::Mvs1 => {
                // LTC-locked: mid-exposure on the LTC frame grid from the session start.
                let ltc = self.session_start_ltc_ns()
                    + ((i128::from(index) * 1_000_000_000 + i128::from(self.mvs_fps) / 2)
                        / i128::from(self.mvs_fps)) as i64;
                (ltc, ltc)
            }
        }
    }

    /// Number of frames of `camera` whose mid-exposure lies within the session.
    pub fn frame_count(&self, camera: CameraId) -> u64 {
        // Monotonic in index: count by stepping with the nominal period, then fix up the edge.
        let end = self.session_end_ltc_ns();
        // Upper bound: the nominal count sped up by the largest accepted drift, plus the edges.
        let nominal = self.session_duration_ns as f64 * 1e-9 * f64::from(self.fps(camera));
        let mut n = (nominal * (1.0 + MAX_DRIFT_PPM * 1e-6)).ceil() as u64 + 2;
        while n > 0 && self.mid_exposure(camera, StreamKind::Color, n - 1).1 >= end {
            n -= 1;
        }
        n
    }

    /// The timing of frame `index` of a camera stream. Capture-system cameras have only colour.
    pub fn frame_timing(
        &self,
        camera: CameraId,
        stream: StreamKind,
        index: u64,
    ) -> Result<FrameTiming> {
        let count = self.frame_count(camera);
        if index >= count {
            return Err(SimError::FrameOutOfRange {
                camera: camera.as_str(),
                index,
                count,
            });
        }
        if stream == StreamKind::Depth && !camera.has_depth() {
            return Err(SimError::InvalidConfig {
                field: "stream",
                value: format!("{camera} depth"),
                message: "capture-system cameras have no depth stream".into(),
            });
        }
        let (dev_mid, ltc_mid) = self.mid_exposure(camera, stream, index);
        let exp = self.exposure_ns(camera, stream);
        // Exposure in the device's clock; convert both ends to LTC.
        let to_ltc = |dev: i64| match camera {
            c if c.is_kinect() => self.kinect_clock.reference_time_ns(dev),
            c if c.is_d405() => self.robot_clock.reference_time_ns(dev),
            _ => dev,
        };
        let (start, end) = (to_ltc(dev_mid - exp / 2), to_ltc(dev_mid - exp / 2 + exp));
        let jitter = match camera {
            c if c.is_kinect() => {
                let s = Stream::KinectStamp as u64
                    + CameraId::ALL.iter().position(|&x| x == c).unwrap_or(0) as u64;
                let stream_off = u64::from(stream == StreamKind::Depth) * 1_000_000_000;
                (self.config.kinect_jitter_ns * normal_at(self.jitter_seed, s, index + stream_off))
                    .round() as i64
            }
            c if c.is_d405() => {
                let s = Stream::D405Stamp as u64 + u64::from(c == CameraId::D405_1);
                let stream_off = u64::from(stream == StreamKind::Depth) * 1_000_000_000;
                (self.config.robot_jitter_ns * normal_at(self.jitter_seed, s, index + stream_off))
                    .round() as i64
            }
            _ => 0,
        };
        Ok(FrameTiming {
            camera,
            stream,
            index,
            exposure_start_ltc_ns: start,
            mid_exposure_ltc_ns: ltc_mid,
            exposure_end_ltc_ns: end,
            device_timestamp_ns: dev_mid + jitter,
        })
    }

    /// Robot PC time (unjittered) and LTC instant of robot sample `index` (120 Hz on the robot
    /// PC clock).
    pub fn robot_sample_instant(&self, index: u64) -> (i64, i64) {
        let dev = self.robot_first_sample_robot_ns
            + (index as f64 * 1e9 / crate::robot::ROBOT_RATE_HZ).round() as i64;
        (dev, self.robot_clock.reference_time_ns(dev))
    }

    /// Number of robot samples within the session.
    pub fn robot_sample_count(&self) -> u64 {
        let end = self.session_end_ltc_ns();
        let nominal = self.session_duration_ns as f64 * 1e-9 * crate::robot::ROBOT_RATE_HZ;
        let mut n = (nominal * (1.0 + MAX_DRIFT_PPM * 1e-6)).ceil() as u64 + 2;
        while n > 0 && self.robot_sample_instant(n - 1).1 >= end {
            n -= 1;
        }
        n
    }

    /// Jitter added to robot sample `index`'s reported robot PC timestamp, ns.
    pub fn robot_stamp_jitter_ns(&self, index: u64) -> i64 {
        (self.config.robot_jitter_ns
            * normal_at(self.jitter_seed, Stream::RobotStamp as u64, index))
        .round() as i64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clocks() -> SessionClocks {
        SessionClocks::new(
            ClockConfig::default(),
            6_000_000_000,
            30,
            [0.3, 0.1, 0.7, 0.5],
            42,
        )
        .unwrap()
    }

    #[test]
    fn kinect_frames_follow_the_drifting_clock_and_hardware_sync() {
        let s = clocks();
        let n = s.frame_count(CameraId::Kinect0);
        assert!((179..=181).contains(&n), "{n}");
        let f0 = s
            .frame_timing(CameraId::Kinect0, StreamKind::Color, 0)
            .unwrap();
        let f1 = s
            .frame_timing(CameraId::Kinect0, StreamKind::Color, 150)
            .unwrap();
        // 150 periods of the Kinect clock are 5 s / (1 + 390e-6) of LTC.
        let ltc_span = (f1.mid_exposure_ltc_ns - f0.mid_exposure_ltc_ns) as f64;
        assert!((ltc_span - 5e9 / (1.0 + 390e-6)).abs() < 2.0, "{ltc_span}");
        // Subordinate and depth delays.
        let sub = s
            .frame_timing(CameraId::Kinect1, StreamKind::Color, 150)
            .unwrap();
        let depth = s
            .frame_timing(CameraId::Kinect0, StreamKind::Depth, 150)
            .unwrap();
        // The delays are counted by the Kinect clock, so in LTC they shrink by the drift.
        let delay_ltc = 160_000.0 / (1.0 + 390e-6);
        assert!(
            ((sub.mid_exposure_ltc_ns - f1.mid_exposure_ltc_ns) as f64 - delay_ltc).abs() <= 2.0
        );
        assert!(
            ((depth.mid_exposure_ltc_ns - f1.mid_exposure_ltc_ns) as f64 - delay_ltc).abs() <= 2.0
        );
        // Device timestamp = Kinect clock at mid-exposure + jitter (20 µs sd, so within 150 µs).
        let j = f1.device_timestamp_ns - s.kinect_clock.clock_time_ns(f1.mid_exposure_ltc_ns);
        assert!(j.abs() < 150_000 && j != 0, "{j}");
        assert!(
            f1.exposure_start_ltc_ns < f1.mid_exposure_ltc_ns
                && f1.mid_exposure_ltc_ns < f1.exposure_end_ltc_ns
        );
        assert!(
            ((f1.exposure_end_ltc_ns - f1.exposure_start_ltc_ns) as f64 - 8e6 / (1.0 + 390e-6))
                .abs()
                < 2.0
        );
        assert!(
            s.frame_timing(CameraId::Kinect0, StreamKind::Color, n)
                .is_err()
        );
    }

    #[test]
    fn frame_counts_hold_for_long_sessions_with_fast_clocks() {
        let cfg = ClockConfig::default()
            .kinect_drift_ppm(2000.0)
            .robot_drift_ppm(-2000.0);
        let s = SessionClocks::new(cfg, 60_000_000_000, 30, [0.5; 4], 3).unwrap();
        for cam in [CameraId::Kinect0, CameraId::D405_1, CameraId::Mvs0] {
            let n = s.frame_count(cam);
            let last = s.frame_timing(cam, StreamKind::Color, n - 1).unwrap();
            assert!(last.mid_exposure_ltc_ns < s.session_end_ltc_ns());
            let (_, next_ltc) = s.mid_exposure(cam, StreamKind::Color, n);
            assert!(
                next_ltc >= s.session_end_ltc_ns(),
                "{cam}: frame {n} is still inside"
            );
        }
        // 60 s at 30 Hz on a clock running 2000 ppm fast: 1803 or 1804 frames.
        assert!((1803..=1804).contains(&s.frame_count(CameraId::Kinect0)));
        let n = s.robot_sample_count();
        assert!(s.robot_sample_instant(n - 1).1 < s.session_end_ltc_ns());
        assert!(s.robot_sample_instant(n).1 >= s.session_end_ltc_ns());
    }

    #[test]
    fn mvs_frames_are_ltc_locked() {
        let s = SessionClocks::new(ClockConfig::default(), 1_000_000_000, 60, [0.0; 4], 1).unwrap();
        assert_eq!(s.frame_count(CameraId::Mvs0), 60);
        let f = s
            .frame_timing(CameraId::Mvs1, StreamKind::Color, 3)
            .unwrap();
        assert_eq!(f.mid_exposure_ltc_ns, s.session_start_ltc_ns() + 50_000_000);
        assert_eq!(f.device_timestamp_ns, f.mid_exposure_ltc_ns);
        assert!(
            s.frame_timing(CameraId::Mvs1, StreamKind::Depth, 3)
                .is_err()
        );
    }

    #[test]
    fn invalid_configs_are_rejected_with_the_field() {
        let e = SessionClocks::new(
            ClockConfig::default().kinect_depth_delay_ns(100_000),
            1,
            30,
            [0.0; 4],
            1,
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("kinect_depth_delay_ns = 100000"),
            "{e}"
        );
        let e = SessionClocks::new(
            ClockConfig::default().robot_drift_ppm(f64::NAN),
            1,
            30,
            [0.0; 4],
            1,
        )
        .unwrap_err();
        assert!(e.to_string().contains("robot_drift_ppm"), "{e}");
    }
}
