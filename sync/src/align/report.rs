//! The alignment report: the `flexrec.alignment` metadata record, a terminal summary and a
//! residual plot (PNG, drawn with `plotters`).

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
    /// How the delay was calibrated: `display-timeline` (the display's refresh grid fitted),
    /// `marker` (one constant delay), `blended` or `interval`.
    pub display_delay_method: String,
    /// The screen's marker rate the reading assumed, Hz.
    #[serde(default = "default_marker_rate")]
    pub marker_rate_hz: u32,
    /// The display's fitted refresh timeline, when the method is `display-timeline`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub display_timeline: Option<super::fit::DisplayTimeline>,
    /// Kinect colour exposure used (measured from the marker when possible), ms.
    pub kinect_exposure_ms: f64,
    /// t statistic of a quadratic term in the clock (|t| > 5: curvature).
    pub curvature_t: f64,
    /// Per-camera reading counts.
    pub cameras: BTreeMap<String, CameraCounts>,
    /// Screen reading speed, frames per second of wall time (decode + read).
    pub read_frames_per_s: f64,
}

fn default_marker_rate() -> u32 {
    flexrec_schemas::sync_screen::DEFAULT_MARKER_RATE_HZ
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
            marker_rate_hz: a.marker_rate_hz,
            display_timeline: f.display_delay.timeline.clone(),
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
        put("marker_rate_hz", self.marker_rate_hz.to_string());
        if let Some(tl) = &self.display_timeline {
            put(
                "display_refresh_period_ms",
                format!("{:.6}", tl.refresh_period_ns * 1e-6),
            );
            put("display_refresh_ppm", format!("{:.2}", tl.refresh_ppm));
        }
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
        if let Some(tl) = &self.display_timeline {
            let _ = writeln!(
                s,
                "  display: {} Hz marker, refresh every {:.4} ms ({:+.1} ppm, {} changes, RMS {:.3} ms about the grid), a value shows {:.3} ms (range {:.3} .. {:.3}) after its LTC start at the earliest",
                self.marker_rate_hz,
                tl.refresh_period_ns * 1e-6,
                tl.refresh_ppm,
                tl.changes_used,
                tl.residual_rms_ns * 1e-6,
                tl.value_delay_ns * 1e-6,
                tl.value_delay_range_ns[0] * 1e-6,
                tl.value_delay_range_ns[1] * 1e-6
            );
        }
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
const COLOURS: [(u8, u8, u8); 6] = [
    (31, 119, 180),
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (255, 127, 14),
    (23, 190, 207),
];

/// Size of the residual plot, pixels.
pub const RESIDUAL_PLOT_SIZE: (u32, u32) = (1400, 650);

/// Draws the residuals over time (plotters): one colour per camera with fitted frames
/// (kinect_0 blue, kinect_1 red), blended frames as filled dots, single-value frames as ticks with a light bar over the
/// range of mid-exposure they allow, rejected frames grey; a title, axes with units, a legend
/// and the fit's numbers in the upper right corner. The y range is the smallest of ±0.1, 0.2,
/// 0.5, 1 and 2 ms that holds six residual RMS for sub-frame fits, ±20 ms otherwise.
pub fn write_residual_png(path: &Path, analysis: &Analysis) -> Result<(), AlignError> {
    use plotters::prelude::*;
    crate::plot::register_font().map_err(|reason| AlignError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(reason),
    })?;
    let fail = |e: &dyn std::fmt::Display| AlignError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(format!("drawing the residual plot: {e}")),
    };
    let fit = &analysis.fit;
    let res = &fit.residuals;
    let tmax = res.iter().map(|p| p.ltc_since_t0_s).fold(1.0, f64::max);
    let tmin = res.iter().map(|p| p.ltc_since_t0_s).fold(0.0, f64::min);
    let rms_ms = fit.residual_rms_ns * 1e-6;
    let ymax_ms = if fit.method == "sub-frame" {
        [0.1, 0.2, 0.5, 1.0, 2.0]
            .into_iter()
            .find(|m| *m >= 6.0 * rms_ms)
            .unwrap_or(2.0)
    } else {
        20.0
    };
    tracing::info!(
        "residual plot {}: y full scale ±{ymax_ms} ms",
        path.display()
    );
    let root = BitMapBackend::new(path, RESIDUAL_PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Kinect clock alignment: residuals of the {} fit ({name})",
                fit.method
            ),
            ("sans-serif", 26),
        )
        .margin(20)
        .x_label_area_size(60)
        .y_label_area_size(90)
        .build_cartesian_2d(tmin..tmax * 1.001, -ymax_ms..ymax_ms)
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .x_desc("LTC time since the first capture-system frame (s)")
        .y_desc("residual: screen reading - fitted Kinect clock (ms)")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| fail(&e))?;
    chart
        .draw_series(LineSeries::new(
            [(tmin, 0.0), (tmax, 0.0)],
            RGBColor(90, 90, 90).stroke_width(1),
        ))
        .map_err(|e| fail(&e))?;
    let clamp = |ms: f64| ms.clamp(-ymax_ms, ymax_ms);
    let mut drawn = 0;
    for (k, camera) in analysis.cameras.iter().enumerate() {
        let (r, g, b) = COLOURS[drawn % COLOURS.len()];
        let colour = RGBColor(r, g, b);
        let light = RGBColor(r / 2 + 127, g / 2 + 127, b / 2 + 127);
        let mine: Vec<_> = res.iter().filter(|p| p.camera == k && p.inlier).collect();
        if mine.is_empty() {
            continue;
        }
        drawn += 1;
        // The range a single-value frame allows.
        chart
            .draw_series(mine.iter().filter(|p| !p.blended).map(|p| {
                PathElement::new(
                    [
                        (p.ltc_since_t0_s, clamp(p.allowed_ns[0] * 1e-6)),
                        (p.ltc_since_t0_s, clamp(p.allowed_ns[1] * 1e-6)),
                    ],
                    light.stroke_width(1),
                )
            }))
            .map_err(|e| fail(&e))?;
        let blended = mine.iter().filter(|p| p.blended).count();
        chart
            .draw_series(mine.iter().map(|p| {
                let at = (p.ltc_since_t0_s, clamp(p.residual_ns * 1e-6));
                if p.blended {
                    Circle::new(at, 3, colour.filled()).into_dyn()
                } else {
                    Cross::new(at, 3, colour.stroke_width(1)).into_dyn()
                }
            }))
            .map_err(|e| fail(&e))?
            .label(format!(
                "{camera}: {} frames ({blended} read at sub-frame precision)",
                mine.len()
            ))
            .legend(move |(x, y)| Circle::new((x, y), 5, colour.filled()));
    }
    let rejected: Vec<_> = res.iter().filter(|p| !p.inlier).collect();
    if !rejected.is_empty() {
        let grey = RGBColor(160, 160, 160);
        chart
            .draw_series(rejected.iter().map(|p| {
                Circle::new(
                    (p.ltc_since_t0_s, clamp(p.residual_ns * 1e-6)),
                    3,
                    grey.filled(),
                )
            }))
            .map_err(|e| fail(&e))?
            .label(format!("rejected as outliers: {} frames", rejected.len()))
            .legend(move |(x, y)| Circle::new((x, y), 5, grey.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::LowerLeft)
        .draw()
        .map_err(|e| fail(&e))?;
    // The fit's numbers, upper right.
    let lines = [
        format!(
            "offset {:+.6} s ± {:.3} ms",
            fit.offset_ns * 1e-9,
            fit.offset_sigma_ns * 1e-6
        ),
        format!(
            "drift {:+.2} ppm ± {:.2} ppm",
            fit.drift_ppm, fit.drift_sigma_ppm
        ),
        format!("residual RMS {:.3} ms", rms_ms),
        format!(
            "inliers {:.1} % ({} of {} frames)",
            fit.inlier_share * 100.0,
            fit.frames_used,
            fit.frames_decoded
        ),
    ];
    let (w, _) = RESIDUAL_PLOT_SIZE;
    let style = ("sans-serif", 16).into_font().color(&BLACK);
    let (x0, y0) = (w as i32 - 360, 80);
    root.draw(&Rectangle::new(
        [
            (x0 - 10, y0 - 8),
            (w as i32 - 30, y0 + 22 * lines.len() as i32),
        ],
        ShapeStyle::from(&WHITE.mix(0.9)).filled(),
    ))
    .map_err(|e| fail(&e))?;
    root.draw(&Rectangle::new(
        [
            (x0 - 10, y0 - 8),
            (w as i32 - 30, y0 + 22 * lines.len() as i32),
        ],
        BLACK.stroke_width(1),
    ))
    .map_err(|e| fail(&e))?;
    for (i, line) in lines.iter().enumerate() {
        root.draw(&Text::new(
            line.clone(),
            (x0, y0 + 22 * i as i32),
            style.clone(),
        ))
        .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
