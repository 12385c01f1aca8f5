//! The alignment report: the `flexrec.alignment` metadata record, a terminal summary and a
//! residual plot (PNG, drawn directly into an RGB buffer).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{AlignError, Analysis, CameraCounts, METHOD_VERSION};

/// The outcome of an alignment, as printed and stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignmentReport {
    /// Kinect PC clock offset from LTC at `t0`, s (`t_kinect = t_ltc + offset + drift (t_ltc - t0)`).
    pub offset_s: f64,
    /// Standard uncertainty of the offset, s.
    pub offset_sigma_s: f64,
    /// 95% interval of the offset, s.
    pub offset_ci95_s: [f64; 2],
    /// Drift, ppm.
    pub drift_ppm: f64,
    /// Standard uncertainty of the drift, ppm.
    pub drift_sigma_ppm: f64,
    /// 95% interval of the drift, ppm.
    pub drift_ci95_ppm: [f64; 2],
    /// LTC instant the offset refers to (first capture-system frame), ns.
    pub t0_ltc_ns: i64,
    /// RMS of the fit residuals, ms.
    pub residual_rms_ms: f64,
    /// Share of decoded Kinect frames kept.
    pub inlier_share: f64,
    /// Kinect frames the fit used.
    pub frames_used: usize,
    /// Kinect frames decoded.
    pub frames_decoded: usize,
    /// Kinect colour frames read.
    pub kinect_frames: usize,
    /// `sub-frame` or `frame-interval`.
    pub method: String,
    /// Method version.
    pub method_version: String,
    /// Display-to-capture delay, ms.
    pub display_delay_ms: f64,
    /// Its standard uncertainty, ms.
    pub display_delay_sigma_ms: f64,
    /// How the delay was calibrated: `marker`, `blended` or `interval`.
    pub display_delay_method: String,
    /// Kinect colour exposure used (measured from the marker when possible), ms.
    pub kinect_exposure_ms: f64,
    /// t statistic of a quadratic term in the clock (|t| > 5: curvature).
    pub curvature_t: f64,
    /// Per-camera reading counts.
    pub cameras: BTreeMap<String, CameraCounts>,
    /// Screen reading speed, frames per second of wall time (decode + read).
    pub read_frames_per_s: f64,
}

impl AlignmentReport {
    /// The report of an analysis.
    pub fn from_analysis(a: &Analysis) -> Self {
        let f = &a.fit;
        let total: usize = a.counts.values().map(|c| c.frames).sum();
        AlignmentReport {
            offset_s: f.offset_ns * 1e-9,
            offset_sigma_s: f.offset_sigma_ns * 1e-9,
            offset_ci95_s: [
                (f.offset_ns - 1.96 * f.offset_sigma_ns) * 1e-9,
                (f.offset_ns + 1.96 * f.offset_sigma_ns) * 1e-9,
            ],
            drift_ppm: f.drift_ppm,
            drift_sigma_ppm: f.drift_sigma_ppm,
            drift_ci95_ppm: [
                f.drift_ppm - 1.96 * f.drift_sigma_ppm,
                f.drift_ppm + 1.96 * f.drift_sigma_ppm,
            ],
            t0_ltc_ns: f.t0_ltc_ns,
            residual_rms_ms: f.residual_rms_ns * 1e-6,
            inlier_share: f.inlier_share,
            frames_used: f.frames_used,
            frames_decoded: f.frames_decoded,
            kinect_frames: a.kinect_frames_read,
            method: f.method.clone(),
            method_version: METHOD_VERSION.into(),
            display_delay_ms: f.display_delay.delay_ns * 1e-6,
            display_delay_sigma_ms: f.display_delay.sigma_ns * 1e-6,
            display_delay_method: f.display_delay.method.clone(),
            kinect_exposure_ms: f.exposure_ns * 1e-6,
            curvature_t: f.curvature_t,
            cameras: a.counts.clone(),
            read_frames_per_s: total as f64 / a.read_seconds.max(1e-9),
        }
    }

    /// Key-value pairs of the `flexrec.alignment` metadata record.
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("clock", "kinect_pc".into());
        put(
            "model",
            "t_kinect = t_ltc + offset + drift_ppm*1e-6*(t_ltc - t0)".into(),
        );
        put("offset_s", format!("{:.9}", self.offset_s));
        put("offset_sigma_s", format!("{:.9}", self.offset_sigma_s));
        put("drift_ppm", format!("{:.4}", self.drift_ppm));
        put("drift_sigma_ppm", format!("{:.4}", self.drift_sigma_ppm));
        put("t0_ltc_ns", self.t0_ltc_ns.to_string());
        put("residual_rms_ms", format!("{:.4}", self.residual_rms_ms));
        put("inlier_share", format!("{:.4}", self.inlier_share));
        put("frames_used", self.frames_used.to_string());
        put("method", self.method.clone());
        put("method_version", self.method_version.clone());
        put("display_delay_ms", format!("{:.4}", self.display_delay_ms));
        put(
            "kinect_exposure_ms",
            format!("{:.4}", self.kinect_exposure_ms),
        );
        put("raw_kinect_time", "publish_time".into());
        put(
            "report_json",
            serde_json::to_string(self).unwrap_or_default(),
        );
        m
    }

    /// A human-readable summary.
    pub fn summary(&self) -> String {
        let mut s = String::new();
        use std::fmt::Write;
        let _ = writeln!(
            s,
            "Kinect clock vs LTC ({}):\n  offset  {:+.6} s  ± {:.3} ms (95%: {:+.6} .. {:+.6} s) at t0 = {} ns\n  drift   {:+.2} ppm ± {:.2} ppm (95%: {:+.2} .. {:+.2})",
            self.method,
            self.offset_s,
            1.96 * self.offset_sigma_s * 1e3,
            self.offset_ci95_s[0],
            self.offset_ci95_s[1],
            self.t0_ltc_ns,
            self.drift_ppm,
            1.96 * self.drift_sigma_ppm,
            self.drift_ci95_ppm[0],
            self.drift_ci95_ppm[1]
        );
        let _ = writeln!(
            s,
            "  residual RMS {:.3} ms, inliers {:.1}% ({} used of {} decoded, {} Kinect frames)\n  display delay {:.3} ± {:.3} ms ({}), Kinect exposure {:.3} ms, curvature t = {:.1}{}",
            self.residual_rms_ms,
            self.inlier_share * 100.0,
            self.frames_used,
            self.frames_decoded,
            self.kinect_frames,
            self.display_delay_ms,
            self.display_delay_sigma_ms,
            self.display_delay_method,
            self.kinect_exposure_ms,
            self.curvature_t,
            if self.curvature_t.abs() > 5.0 {
                " (curvature: the linear model may not hold)"
            } else {
                ""
            }
        );
        for (cam, c) in &self.cameras {
            let _ = writeln!(
                s,
                "  {cam:<9} {} frames, {} decoded ({} spanning a change), {} rejected",
                c.frames, c.decoded, c.blended, c.rejected
            );
        }
        let _ = write!(
            s,
            "  screen reading: {:.0} frames/s",
            self.read_frames_per_s
        );
        s
    }
}

/// Colours per camera index.
const COLOURS: [[u8; 3]; 6] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
    [255, 127, 14],
    [23, 190, 207],
];

/// Draws the residuals over time, one colour per camera (kinect_0 blue, kinect_1 red), blended
/// frames as filled dots, single-value frames as small ticks with a light bar over the range of
/// mid-exposure they allow, rejected frames grey. Grid: 1 s vertical, a quarter of the y range
/// horizontal (the zero line darker). The y range is the smallest of ±0.1, 0.2, 0.5, 1 and
/// 2 ms that holds six residual RMS for sub-frame fits, ±20 ms otherwise (logged at info).
pub fn write_residual_png(path: &Path, analysis: &Analysis) -> Result<(), AlignError> {
    let (w, h) = (1200usize, 500usize);
    let (l, r, t, b) = (40usize, 20usize, 20usize, 30usize);
    let mut px = vec![255u8; w * h * 3];
    let put = |px: &mut Vec<u8>, x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            let i = (y as usize * w + x as usize) * 3;
            px[i..i + 3].copy_from_slice(&c);
        }
    };
    let res = &analysis.fit.residuals;
    let tmax = res.iter().map(|p| p.ltc_since_t0_s).fold(1.0, f64::max);
    let tmin = res.iter().map(|p| p.ltc_since_t0_s).fold(0.0, f64::min);
    // Sub-frame fits: the smallest of ±0.1, 0.2, 0.5, 1, 2 ms that holds six residual RMS;
    // frame-interval fits: ±20 ms, where the allowed ranges matter.
    let rms_ms = analysis.fit.residual_rms_ns * 1e-6;
    let ymax_ms = if analysis.fit.method == "sub-frame" {
        [0.1, 0.2, 0.5, 1.0, 2.0]
            .into_iter()
            .find(|m| *m >= 6.0 * rms_ms)
            .unwrap_or(2.0)
    } else {
        20.0
    };
    tracing::info!(
        "residual plot {}: y full scale ±{ymax_ms} ms, grid {} ms and 1 s",
        path.display(),
        ymax_ms / 4.0
    );
    let sx = |tv: f64| l as f64 + (tv - tmin) / (tmax - tmin) * (w - l - r) as f64;
    let sy = |ms: f64| {
        t as f64 + (ymax_ms - ms.clamp(-ymax_ms, ymax_ms)) / (2.0 * ymax_ms) * (h - t - b) as f64
    };
    // Grid.
    let step = ymax_ms / 4.0;
    let mut k = -4;
    while f64::from(k) * step <= ymax_ms {
        let y = sy(f64::from(k) * step) as i64;
        let c = if k == 0 {
            [90, 90, 90]
        } else {
            [225, 225, 225]
        };
        for x in l..w - r {
            put(&mut px, x as i64, y, c);
        }
        k += 1;
    }
    let mut s = tmin.ceil();
    while s <= tmax {
        let x = sx(s) as i64;
        for y in t..h - b {
            put(&mut px, x, y as i64, [225, 225, 225]);
        }
        s += 1.0;
    }
    for x in l..w - r {
        put(&mut px, x as i64, (h - b) as i64, [0, 0, 0]);
    }
    for y in t..h - b {
        put(&mut px, l as i64, y as i64, [0, 0, 0]);
    }
    for p in res {
        let (x, y) = (sx(p.ltc_since_t0_s) as i64, sy(p.residual_ns * 1e-6) as i64);
        let c = if p.inlier {
            COLOURS[p.camera % COLOURS.len()]
        } else {
            [160, 160, 160]
        };
        if p.blended {
            for dy in -2..=2i64 {
                for dx in -2..=2i64 {
                    if dx * dx + dy * dy <= 5 {
                        put(&mut px, x + dx, y + dy, c);
                    }
                }
            }
        } else {
            // The range this frame allows, as a light vertical bar, and the residual tick.
            let light = [c[0] / 2 + 127, c[1] / 2 + 127, c[2] / 2 + 127];
            let (ya, yb) = (
                sy(p.allowed_ns[1] * 1e-6) as i64,
                sy(p.allowed_ns[0] * 1e-6) as i64,
            );
            for yy in ya..=yb {
                put(&mut px, x, yy, light);
            }
            for d in -3..=3 {
                put(&mut px, x + d, y, c);
            }
        }
    }
    let file = std::fs::File::create(path).map_err(|source| AlignError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let io = |e: png::EncodingError| AlignError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };
    let mut wr = enc.write_header().map_err(io)?;
    wr.write_image_data(&px).map_err(io)?;
    wr.finish().map_err(io)?;
    Ok(())
}
