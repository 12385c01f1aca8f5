//! The clock fit: Kinect PC clock against LTC from the decoded screen values.
//!
//! Model (the lab convention): `t_kinect = t_ltc + offset + drift * (t_ltc - t0)`, with `t0` the
//! session's first LTC instant. The screen's sub-frame marker switches to sub-frame `s` (eighths
//! of a timecode frame) at LTC `s / 240 s + D` (`D` the display-to-capture delay, calibrated from
//! the LTC-locked capture-system cameras). A frame of exposure `E` whose mid-exposure is `m` sees
//! value `s0 + i` replace `s0 + i - 1` after a fraction `c_i` of its exposure (the summed marker
//! weights before it), so `m = (s0 + i) / 240 s + D - E c_i + E / 2` for every change it spans.
//! `E` itself is measured where a frame spans two changes: the value between them shows for
//! `1/240 s / E` of the exposure. Without a readable marker, the digits alone give the same
//! relation on the 30 fps grid for frames that straddle a timecode change, and single-value
//! frames only say that the change was outside their exposure (the frame-level baseline).
//!
//! Fit: consensus on the integer frame grid (RANSAC over all readings, tolerant of whole-frame
//! and whole-second misreads), then least squares on the sub-frame inliers with MAD rejection, a
//! curvature test (quadratic term), and a bootstrap for the uncertainties.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::AlignError;
use super::screen::{
    DecodedTimecode, FRAMES_PER_DAY, SCREEN_FPS, SUBFRAMES_PER_DAY, SUBFRAMES_PER_FRAME,
    SubframeReading, marker_index,
};
use flexrec_schemas::sync_screen::DEFAULT_MARKER_RATE_HZ;

/// Blend fractions closer than this to 0 or 1 count as a single displayed value.
const BLEND_EDGE: f64 = 0.05;
/// Fewest blended inliers for a sub-frame fit.
const MIN_BLENDED: usize = 8;
/// Consensus tolerance, ns (more than half a timecode frame would admit whole-frame misreads).
const CONSENSUS_TOL_NS: f64 = 15e6;

/// One decoded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Index of the camera in the caller's list.
    pub camera: usize,
    /// The frame's timestamp: Kinect PC clock for Kinect frames, LTC for capture-system frames, ns.
    pub stamp_ns: i64,
    /// What the screen showed.
    pub decoded: DecodedTimecode,
}

/// Options of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    kinect_exposure_ns: f64,
    capture_exposure_ns: f64,
    use_blends: bool,
    bootstrap_rounds: usize,
    seed: u64,
    marker_rate_hz: Option<u32>,
    display_clock_tolerance_ppm: Option<f64>,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            kinect_exposure_ns: 8e6,
            capture_exposure_ns: 5e6,
            use_blends: true,
            bootstrap_rounds: 200,
            seed: 1,
            marker_rate_hz: None,
            display_clock_tolerance_ppm: None,
        }
    }
}

impl FitOptions {
    /// Kinect colour exposure time (the camera setting), ns, used when too few frames span two
    /// marker changes to measure it. Default 8 ms.
    pub fn kinect_exposure_ns(mut self, ns: f64) -> Self {
        self.kinect_exposure_ns = ns;
        self
    }
    /// Capture-system exposure time (the camera setting), ns, used when too few frames span two
    /// marker changes to measure it. Default 5 ms.
    pub fn capture_exposure_ns(mut self, ns: f64) -> Self {
        self.capture_exposure_ns = ns;
        self
    }
    /// Use blend fractions for sub-frame precision; `false` gives the frame-level baseline
    /// (every frame placed at the middle of the value it shows). Default `true`.
    pub fn use_blends(mut self, on: bool) -> Self {
        self.use_blends = on;
        self
    }
    /// Bootstrap resamples for the uncertainties. Default 200.
    pub fn bootstrap_rounds(mut self, n: usize) -> Self {
        self.bootstrap_rounds = n;
        self
    }
    /// Seed of the consensus and bootstrap sampling. Default 1.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// The screen's marker rate, Hz, over what the recording says. Default: the recording's
    /// (`calibration.json`, `sync_screen.marker_rate_hz`), 240 Hz where it says nothing.
    pub fn marker_rate_hz(mut self, hz: u32) -> Self {
        self.marker_rate_hz = Some(hz);
        self
    }
    /// The marker rate set by [`FitOptions::marker_rate_hz`], if any.
    pub fn marker_rate_override(&self) -> Option<u32> {
        self.marker_rate_hz
    }
    /// How far the display's clock may be from LTC, ppm, where the capture-system frames do not
    /// measure it (no change in their exposures): it widens the drift's uncertainty. Default:
    /// the recording's (`sync_screen.display_clock_tolerance_ppm`), 0 (locked) where it says
    /// nothing.
    pub fn display_clock_tolerance_ppm(mut self, ppm: f64) -> Self {
        self.display_clock_tolerance_ppm = Some(ppm);
        self
    }
    /// The tolerance set by [`FitOptions::display_clock_tolerance_ppm`], if any.
    pub fn display_clock_tolerance_override(&self) -> Option<f64> {
        self.display_clock_tolerance_ppm
    }
    fn rate(&self) -> u32 {
        self.marker_rate_hz.unwrap_or(DEFAULT_MARKER_RATE_HZ)
    }
}

/// The display-to-capture delay `D`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisplayDelay {
    /// Estimate, ns.
    pub delay_ns: f64,
    /// Standard uncertainty, ns.
    pub sigma_ns: f64,
    /// Capture-system frames used.
    pub frames_used: usize,
    /// `marker` (sub-frame marker), `blended` (digit blends) or `interval` (only single-value
    /// frames).
    pub method: String,
    /// Capture-system exposure used, ns (measured from the marker when possible).
    pub exposure_ns: f64,
    /// The display's refresh timeline (`method` `display-timeline`), when enough capture-system
    /// frames saw marker changes to fit it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeline: Option<DisplayTimeline>,
}

/// The display's own refresh timeline, fitted from the marker changes the LTC-locked
/// capture-system frames saw: a change reaches the glass only at a refresh, refreshes follow the
/// display's clock (`refresh_phase_ns + k * refresh_period_ns`), and a value first shows at the
/// first refresh at least `value_delay_ns` after its LTC start. A display locked to LTC has the
/// same timeline with the marker's own period.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisplayTimeline {
    /// Marker rate the values follow, Hz.
    pub marker_rate_hz: u32,
    /// Glass instant of the grid's refresh 0, ns since `t0`.
    pub refresh_phase_ns: f64,
    /// Interval between marker changes on the glass (the refresh period), ns.
    pub refresh_period_ns: f64,
    /// The display's clock against the marker rate, ppm (positive: it refreshes fast).
    pub refresh_ppm: f64,
    /// Standard uncertainty of `refresh_ppm` (of the grid's period), ppm.
    #[serde(default)]
    pub refresh_ppm_sigma: f64,
    /// Standard uncertainty of the grid's instants at `t0`, ns.
    #[serde(default)]
    pub refresh_phase_sigma_ns: f64,
    /// Delay from a value's LTC start to the earliest refresh that shows it, ns (middle of the
    /// range every observed change allows).
    pub value_delay_ns: f64,
    /// The range of value delays every observed change allows, ns.
    pub value_delay_range_ns: [f64; 2],
    /// Marker changes used.
    pub changes_used: usize,
    /// RMS of the changes about the refresh grid, ns.
    pub residual_rms_ns: f64,
}

impl DisplayTimeline {
    /// LTC instant (ns since `t0`) at which the value starting at `value_start_ns` (its LTC
    /// start, ns since `t0`) reaches the glass.
    pub fn appears_ns(&self, value_start_ns: f64) -> f64 {
        let k = ((value_start_ns + self.value_delay_ns - self.refresh_phase_ns)
            / self.refresh_period_ns)
            .ceil();
        self.refresh_phase_ns + k * self.refresh_period_ns
    }
}

/// One Kinect frame's place in the fit (for the report).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitResidual {
    /// Camera index.
    pub camera: usize,
    /// LTC time since `t0` from the screen, s.
    pub ltc_since_t0_s: f64,
    /// Residual against the fitted line, ns (for single-value frames: distance outside the
    /// interval they allow, 0 when consistent).
    pub residual_ns: f64,
    /// For single-value frames: the range `[lo, hi]` of mid-exposure the frame allows,
    /// relative to the fitted mid-exposure, ns (`[0, 0]` for blended frames).
    pub allowed_ns: [f64; 2],
    /// Whether it is a blended frame.
    pub blended: bool,
    /// Whether the fit kept it.
    pub inlier: bool,
}

/// The fitted clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClockFit {
    /// LTC instant `t0` the offset refers to, ns.
    pub t0_ltc_ns: i64,
    /// Offset of the Kinect PC clock at `t0`, ns.
    pub offset_ns: f64,
    /// Drift, ppm.
    pub drift_ppm: f64,
    /// Standard uncertainty of the offset, ns.
    pub offset_sigma_ns: f64,
    /// Standard uncertainty of the drift, ppm.
    pub drift_sigma_ppm: f64,
    /// RMS of the inlier residuals, ns.
    pub residual_rms_ns: f64,
    /// Share of decoded Kinect frames kept.
    pub inlier_share: f64,
    /// Kinect frames the final fit used.
    pub frames_used: usize,
    /// Decoded Kinect frames offered.
    pub frames_decoded: usize,
    /// `sub-frame` (marker or blended frames) or `frame-interval` (single-value frames only).
    pub method: String,
    /// Kinect colour exposure used, ns (measured from the marker when possible).
    pub exposure_ns: f64,
    /// t statistic of a quadratic term (|t| > 5 indicates curvature the linear model misses).
    pub curvature_t: f64,
    /// The display delay used.
    pub display_delay: DisplayDelay,
    /// Per-frame residuals.
    pub residuals: Vec<FitResidual>,
}

impl ClockFit {
    /// LTC time of a Kinect PC clock reading, ns.
    pub fn ltc_time_ns(&self, kinect_time_ns: i64) -> i64 {
        self.clock().reference_time_ns(kinect_time_ns)
    }

    /// The fitted Kinect PC clock against LTC (offset rounded to the ns).
    pub fn clock(&self) -> flexrec_base::LinearClock {
        flexrec_base::LinearClock::new(
            self.offset_ns.round() as i64,
            self.drift_ppm,
            self.t0_ltc_ns,
        )
    }
}

/// Whole timecode frame nearest the clock reading, unwrapping the day.
fn unwrap_frame(frame_mod_day: i64, stamp_ns: i64) -> i64 {
    let approx = (i128::from(stamp_ns) * i128::from(SCREEN_FPS) / 1_000_000_000) as i64;
    let k = ((approx - frame_mod_day) as f64 / FRAMES_PER_DAY as f64).round() as i64;
    frame_mod_day + k * FRAMES_PER_DAY
}

/// LTC start of timecode frame `frame`, ns since `t0`.
fn frame_start_since(frame: i64, t0_ns: i64) -> f64 {
    let num = i128::from(frame) * 1_000_000_000 - i128::from(SCREEN_FPS) * i128::from(t0_ns);
    num as f64 / SCREEN_FPS as f64
}

const FRAME_NS: f64 = 1e9 / SCREEN_FPS as f64;
#[cfg(test)]
const SUBFRAME_NS: f64 = FRAME_NS / SUBFRAMES_PER_FRAME as f64;

/// Whole sub-frame nearest the clock reading, unwrapping the day.
fn unwrap_subframe(sub_mod_day: i64, stamp_ns: i64) -> i64 {
    let per_s = i128::from(SCREEN_FPS * SUBFRAMES_PER_FRAME);
    let approx = (i128::from(stamp_ns) * per_s / 1_000_000_000) as i64;
    let k = ((approx - sub_mod_day) as f64 / SUBFRAMES_PER_DAY as f64).round() as i64;
    sub_mod_day + k * SUBFRAMES_PER_DAY
}

/// LTC start of sub-frame `s`, ns since `t0`.
fn subframe_start_since(s: i64, t0_ns: i64) -> f64 {
    let per_s = i128::from(SCREEN_FPS * SUBFRAMES_PER_FRAME);
    let num = i128::from(s) * 1_000_000_000 - per_s * i128::from(t0_ns);
    num as f64 / per_s as f64
}

/// Duration of one marker value at `rate` Hz, ns.
fn marker_ns(rate: u32) -> f64 {
    1e9 / f64::from(rate)
}

/// Marker values per day at `rate` Hz.
fn markers_per_day(rate: u32) -> i64 {
    86_400 * i64::from(rate)
}

/// Whole marker index nearest the clock reading, unwrapping the day.
fn unwrap_marker(index_mod_day: i64, stamp_ns: i64, rate: u32) -> i64 {
    if rate == DEFAULT_MARKER_RATE_HZ {
        return unwrap_subframe(index_mod_day, stamp_ns);
    }
    let approx = (i128::from(stamp_ns) * i128::from(rate) / 1_000_000_000) as i64;
    let per_day = markers_per_day(rate);
    let k = ((approx - index_mod_day) as f64 / per_day as f64).round() as i64;
    index_mod_day + k * per_day
}

/// LTC start of marker value `g` at `rate` Hz, ns since `t0`.
fn marker_start_since(g: i64, t0_ns: i64, rate: u32) -> f64 {
    if rate == DEFAULT_MARKER_RATE_HZ {
        return subframe_start_since(g, t0_ns);
    }
    let r = i128::from(rate);
    let num = i128::from(g) * 1_000_000_000 - r * i128::from(t0_ns);
    num as f64 / r as f64
}

/// Frames whose marker reading spans two changes give the exposure: the value between them
/// shows for one marker period. The median over at least 10 such frames, else `default_ns`.
fn measured_exposure(obs: &[Observation], default_ns: f64, rate: u32) -> f64 {
    let e: Vec<f64> = obs
        .iter()
        .filter_map(|o| o.decoded.subframe)
        .filter(|sf| sf.count == 3 && (0.2..0.98).contains(&sf.weights[1]))
        .map(|sf| marker_ns(rate) / sf.weights[1])
        .collect();
    if e.len() >= 10 {
        median(&e)
    } else {
        default_ns
    }
}

/// The mid-exposure a marker reading implies, ns since `t0`, `None` unless the exposure spans a
/// change. With a display timeline: the exposure start fitted to the cells
/// ([`SubframeReading::exposure_start_ns`], one refresh period per value) before the change to
/// the second lit value, which reached the glass at the timeline's refresh for it. Without: the
/// first lit value appeared at its LTC start plus `D`.
fn marker_mid_exposure(
    o: &Observation,
    sf: &SubframeReading,
    t0_ns: i64,
    delay: &DisplayDelay,
    exposure_ns: f64,
    rate: u32,
) -> Option<f64> {
    if sf.count < 2 {
        return None;
    }
    let g0 = unwrap_marker(marker_index(sf, &o.decoded, rate), o.stamp_ns, rate);
    match &delay.timeline {
        Some(tl) => {
            let period = tl.refresh_period_ns;
            let change = tl.appears_ns(marker_start_since(g0 + 1, t0_ns, rate));
            Some(change - period + sf.exposure_start_ns(period, exposure_ns) + exposure_ns / 2.0)
        }
        None => Some(
            marker_start_since(g0, t0_ns, rate)
                + delay.delay_ns
                + sf.exposure_start_ns(marker_ns(rate), exposure_ns)
                + exposure_ns / 2.0,
        ),
    }
}

/// LTC instant (ns since `t0`) at which marker value `g` reached the glass: by the display
/// timeline, else at its LTC start plus the constant delay.
fn marker_appears(g: i64, t0_ns: i64, delay: &DisplayDelay, rate: u32) -> f64 {
    let start = marker_start_since(g, t0_ns, rate);
    match &delay.timeline {
        Some(tl) => tl.appears_ns(start),
        None => start + delay.delay_ns,
    }
}

/// For a frame whose marker shows one value through its exposure: the range of mid-exposure it
/// allows, ns since `t0` (the exposure lies between that value's arrival on the glass and the
/// next one's). `None` for other readings.
fn marker_single_range(
    o: &Observation,
    sf: &SubframeReading,
    t0_ns: i64,
    delay: &DisplayDelay,
    exposure_ns: f64,
    rate: u32,
) -> Option<(f64, f64)> {
    if sf.count != 1 {
        return None;
    }
    let g = unwrap_marker(marker_index(sf, &o.decoded, rate), o.stamp_ns, rate);
    let (a, b) = (
        marker_appears(g, t0_ns, delay, rate),
        marker_appears(g + 1, t0_ns, delay, rate),
    );
    let (lo, hi) = (a + exposure_ns / 2.0, b - exposure_ns / 2.0);
    Some(if lo <= hi {
        (lo, hi)
    } else {
        (0.5 * (lo + hi), 0.5 * (lo + hi))
    })
}

/// Fewest marker changes for a display timeline.
const MIN_TIMELINE_CHANGES: usize = 20;

/// Fits the refresh grid to the marker changes `(value, LTC instant since t0)` the
/// capture-system frames saw: refresh numbers assigned over a window that doubles from 2 s
/// (so a display clock off by hundreds of ppm is followed), least squares with MAD rejection,
/// then the value delay every change allows. `None` when the changes do not lie on one grid.
fn fit_timeline(changes: &[(i64, f64)], t0_ns: i64, rate: u32) -> Option<DisplayTimeline> {
    if changes.len() < MIN_TIMELINE_CHANGES {
        return None;
    }
    let mut c: Vec<(i64, f64)> = changes.to_vec();
    c.sort_by(|a, b| a.1.total_cmp(&b.1));
    let nominal = marker_ns(rate);
    let (first, last) = (c[0].1, c[c.len() - 1].1);
    let (mut phase, mut period) = (first, nominal);
    let mut window = 2e9;
    let mut keep: Vec<bool>;
    let mut ks: Vec<f64>;
    loop {
        let end = first + window;
        let sel: Vec<usize> = (0..c.len()).filter(|&i| c[i].1 <= end).collect();
        keep = vec![false; c.len()];
        ks = c.iter().map(|x| ((x.1 - phase) / period).round()).collect();
        for &i in &sel {
            keep[i] = true;
        }
        for _ in 0..4 {
            let x: Vec<f64> = (0..c.len()).filter(|&i| keep[i]).map(|i| ks[i]).collect();
            let y: Vec<f64> = (0..c.len()).filter(|&i| keep[i]).map(|i| c[i].1).collect();
            if x.len() < MIN_TIMELINE_CHANGES / 2 {
                return None;
            }
            let (a, b) = line_fit(&x, &y)?;
            (phase, period) = (a, b);
            let res: Vec<f64> = sel
                .iter()
                .map(|&i| (c[i].1 - a - b * ks[i]).abs())
                .collect();
            let tol = (4.0 * 1.4826 * median(&res)).max(30_000.0);
            for (&i, r) in sel.iter().zip(&res) {
                keep[i] = *r <= tol;
            }
        }
        if end >= last {
            break;
        }
        window *= 2.0;
    }
    if !(period > 0.5 * nominal && period < 2.0 * nominal) {
        return None;
    }
    // Re-express the grid on whole marker periods (a display faster than 240 Hz changes the
    // marker every n refreshes: the grid is that of the changes).
    let used: Vec<usize> = (0..c.len()).filter(|&i| keep[i]).collect();
    let res: Vec<f64> = used
        .iter()
        .map(|&i| c[i].1 - phase - period * ks[i])
        .collect();
    let rms = (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt();
    if used.len() < MIN_TIMELINE_CHANGES || rms > period / 6.0 {
        return None;
    }
    // Every change to value g at grid instant c says: c - period < start(g) + delay <= c.
    let ranges: Vec<(f64, f64)> = used
        .iter()
        .map(|&i| {
            let on_grid = phase + period * ks[i];
            let start = marker_start_since(c[i].0, t0_ns, rate);
            (on_grid - period - start, on_grid - start)
        })
        .collect();
    let (lo, hi) = robust_intersection(&ranges)?;
    // Least-squares standard errors of the grid's period and of its instant at t0 (k = -phase / T).
    let n = used.len() as f64;
    let k_mean = used.iter().map(|&i| ks[i]).sum::<f64>() / n;
    let sxx: f64 = used.iter().map(|&i| (ks[i] - k_mean).powi(2)).sum();
    let sigma = rms * (n / (n - 2.0).max(1.0)).sqrt();
    let period_sigma = sigma / sxx.max(1.0).sqrt();
    let k_t0 = -phase / period;
    let phase_sigma = sigma * (1.0 / n + (k_t0 - k_mean).powi(2) / sxx.max(1.0)).sqrt();
    Some(DisplayTimeline {
        marker_rate_hz: rate,
        refresh_phase_ns: phase,
        refresh_period_ns: period,
        refresh_ppm: (nominal / period - 1.0) * 1e6,
        refresh_ppm_sigma: period_sigma / period * 1e6,
        refresh_phase_sigma_ns: phase_sigma,
        value_delay_ns: 0.5 * (lo + hi),
        value_delay_range_ns: [lo, hi],
        changes_used: used.len(),
        residual_rms_ns: rms,
    })
}

/// The range most `ranges` agree on: the point inside the most of them, then the intersection
/// of those that contain it. `None` for no ranges.
fn robust_intersection(ranges: &[(f64, f64)]) -> Option<(f64, f64)> {
    if ranges.is_empty() {
        return None;
    }
    let (l, h) = robust_intersection_raw(ranges);
    Some((l, h.max(l)))
}

/// The point inside the most `ranges` and the (possibly crossed) bounds of the intersection of
/// those containing it.
fn robust_intersection_raw(ranges: &[(f64, f64)]) -> (f64, f64) {
    let mut events: Vec<(f64, i32)> = ranges
        .iter()
        .flat_map(|&(a, b)| [(a.min(b), 1), (a.max(b), -1)])
        .collect();
    events.sort_by(|x, y| x.0.total_cmp(&y.0).then(y.1.cmp(&x.1)));
    let (mut depth, mut best, mut at) = (0i32, 0i32, 0.0f64);
    for (x, d) in &events {
        depth += d;
        if depth > best {
            (best, at) = (depth, *x);
        }
    }
    intersection_at(ranges, at)
}

/// Bounds of the intersection of the `ranges` containing `at`.
fn intersection_at(ranges: &[(f64, f64)], at: f64) -> (f64, f64) {
    let agreeing: Vec<(f64, f64)> = ranges
        .iter()
        .map(|&(a, b)| (a.min(b), a.max(b)))
        .filter(|(a, b)| *a <= at && at <= *b)
        .collect();
    let l = agreeing.iter().map(|r| r.0).fold(f64::MIN, f64::max);
    let h = agreeing.iter().map(|r| r.1).fold(f64::MAX, f64::min);
    (l, h)
}

/// Calibrates `D` from capture-system frames (stamps are LTC).
pub fn display_delay(
    obs: &[Observation],
    t0_ns: i64,
    options: &FitOptions,
) -> Result<DisplayDelay, AlignError> {
    if obs.is_empty() {
        return Err(AlignError::NoCaptureSystemFrames);
    }
    let rate = options.rate();
    let e = if options.use_blends {
        measured_exposure(obs, options.capture_exposure_ns, rate)
    } else {
        options.capture_exposure_ns
    };
    if options.use_blends {
        // Sub-frame marker: each frame's exposure (its LTC stamp is mid-exposure) places the
        // change to its second lit value on the LTC timebase.
        let period = marker_ns(rate);
        let changes: Vec<(i64, f64)> = obs
            .iter()
            .filter_map(|o| {
                let sf = o.decoded.subframe?;
                if sf.count < 2 {
                    return None;
                }
                let g0 = unwrap_marker(marker_index(&sf, &o.decoded, rate), o.stamp_ns, rate);
                let start = (o.stamp_ns - t0_ns) as f64 - e / 2.0;
                Some((g0 + 1, start + period - sf.exposure_start_ns(period, e)))
            })
            .collect();
        if changes.len() >= 3 {
            let delays: Vec<f64> = changes
                .iter()
                .map(|&(g, c)| c - marker_start_since(g, t0_ns, rate))
                .collect();
            let (mean, sigma, n) = robust_mean(&delays);
            let timeline = fit_timeline(&changes, t0_ns, rate);
            return Ok(DisplayDelay {
                delay_ns: mean,
                // With a timeline, frames are placed on its grid: its uncertainty at t0 is what
                // moves them all.
                sigma_ns: timeline
                    .as_ref()
                    .map_or(sigma, |tl| tl.refresh_phase_sigma_ns),
                frames_used: n,
                method: if timeline.is_some() {
                    "display-timeline"
                } else {
                    "marker"
                }
                .into(),
                exposure_ns: e,
                timeline,
            });
        }
        // No exposure saw a change (a display whose refresh keeps one phase against the
        // capture cameras, with a period longer than their exposure): each frame that saw one
        // value through its exposure bounds the delay, start(g) + D <= exposure start and
        // exposure end <= start(g + 1) + D.
        let ranges: Vec<(f64, f64)> = obs
            .iter()
            .filter_map(|o| {
                let sf = o.decoded.subframe?;
                if sf.count != 1 {
                    return None;
                }
                let g = unwrap_marker(marker_index(&sf, &o.decoded, rate), o.stamp_ns, rate);
                let m = (o.stamp_ns - t0_ns) as f64;
                Some((
                    m + e / 2.0 - marker_start_since(g + 1, t0_ns, rate),
                    m - e / 2.0 - marker_start_since(g, t0_ns, rate),
                ))
            })
            .collect();
        if ranges.len() >= 3 {
            let (l, h) = robust_intersection_raw(&ranges);
            if l <= h + 1e6 {
                let (l, h) = (l.min(h), l.max(h));
                return Ok(DisplayDelay {
                    delay_ns: 0.5 * (l + h),
                    sigma_ns: (0.5 * (h - l)).max(0.5e6) / 3f64.sqrt(),
                    frames_used: ranges.len(),
                    method: "marker-interval".into(),
                    exposure_ns: e,
                    timeline: None,
                });
            }
        }
    }
    let mut blended = Vec::new();
    let mut lo = Vec::new();
    let mut hi = Vec::new();
    for o in obs {
        let frame = unwrap_frame(o.decoded.frame_index, o.stamp_ns);
        let m = (o.stamp_ns - t0_ns) as f64;
        // Treat a near-complete blend as the next value shown alone.
        let (a, w) = if o.decoded.blend >= 1.0 - BLEND_EDGE {
            (frame + 1, 0.0)
        } else {
            (frame, o.decoded.blend)
        };
        let start = frame_start_since(a, t0_ns);
        if w > BLEND_EDGE {
            blended.push(m - (start + FRAME_NS) - e * (w - 0.5));
        } else {
            // The value `a` was shown through the exposure: start + D <= m - E/2 and
            // m + E/2 <= start + 1 frame + D.
            lo.push(m + e / 2.0 - start - FRAME_NS);
            hi.push(m - e / 2.0 - start);
        }
    }
    if blended.len() >= 3 {
        let (mean, sigma, n) = robust_mean(&blended);
        return Ok(DisplayDelay {
            delay_ns: mean,
            sigma_ns: sigma,
            frames_used: n,
            method: "blended".into(),
            exposure_ns: e,
            timeline: None,
        });
    }
    if lo.len() < 3 {
        return Err(AlignError::TooFewFrames {
            what: "capture-system frames showing the screen".into(),
            needed: 3,
            found: lo.len() + blended.len(),
        });
    }
    // Robust intersection: the delay most frames' ranges agree on (misread frames give ranges
    // far away), then the intersection of the ranges that contain it.
    let ranges: Vec<(f64, f64)> = lo.iter().copied().zip(hi.iter().copied()).collect();
    let (l, h) = robust_intersection_raw(&ranges);
    // A change at the very edge of an exposure may be read on either side of it: bounds may
    // cross by up to one exposure; beyond that the frames contradict each other.
    if l > h + e + 1e6 {
        return Err(AlignError::Inconsistent {
            reason: format!(
                "capture-system frames disagree on the display delay ({:.2} ms > {:.2} ms)",
                l * 1e-6,
                h * 1e-6
            ),
        });
    }
    Ok(DisplayDelay {
        delay_ns: 0.5 * (l + h),
        sigma_ns: (0.5 * (h - l)).abs().max(0.5 * e) / 3f64.sqrt(),
        frames_used: lo.len(),
        method: "interval".into(),
        exposure_ns: e,
        timeline: None,
    })
}

/// Mean after 4-MAD rejection around the median: (mean, standard error, kept).
fn robust_mean(v: &[f64]) -> (f64, f64, usize) {
    let med = median(v);
    let mad = median(&v.iter().map(|x| (x - med).abs()).collect::<Vec<_>>());
    let tol = (4.0 * 1.4826 * mad).max(50_000.0);
    let kept: Vec<f64> = v
        .iter()
        .copied()
        .filter(|x| (x - med).abs() <= tol)
        .collect();
    let n = kept.len() as f64;
    let mean = kept.iter().sum::<f64>() / n;
    let var = kept.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt(), kept.len())
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    s[s.len() / 2]
}

/// Least squares line `r = a + b x`: (a, b).
fn line_fit(x: &[f64], r: &[f64]) -> Option<(f64, f64)> {
    let n = x.len() as f64;
    if x.len() < 2 {
        return None;
    }
    let mx = x.iter().sum::<f64>() / n;
    let mr = r.iter().sum::<f64>() / n;
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return Some((mr, 0.0));
    }
    let sxr: f64 = x.iter().zip(r).map(|(a, b)| (a - mx) * (b - mr)).sum();
    let b = sxr / sxx;
    Some((mr - b * mx, b))
}

/// t statistic of the quadratic coefficient of `r = a + b x + c x^2`.
fn curvature_t(x: &[f64], r: &[f64]) -> f64 {
    let n = x.len();
    if n < 6 {
        return 0.0;
    }
    // Normal equations on scaled x.
    let s = x.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1.0);
    let mut a = [[0.0f64; 3]; 3];
    let mut y = [0.0f64; 3];
    for (xi, ri) in x.iter().zip(r) {
        let u = xi / s;
        let p = [1.0, u, u * u];
        for i in 0..3 {
            y[i] += p[i] * ri;
            for j in 0..3 {
                a[i][j] += p[i] * p[j];
            }
        }
    }
    let Some(inv) = invert3(a) else { return 0.0 };
    let c: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|j| inv[i][j] * y[j]).sum());
    let sse: f64 = x
        .iter()
        .zip(r)
        .map(|(xi, ri)| {
            let u = xi / s;
            (ri - c[0] - c[1] * u - c[2] * u * u).powi(2)
        })
        .sum();
    let sigma2 = sse / (n - 3) as f64;
    let se = (sigma2 * inv[2][2]).sqrt();
    if se > 0.0 { c[2] / se } else { 0.0 }
}

#[allow(clippy::needless_range_loop)]
fn invert3(m: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if det.abs() < 1e-300 {
        return None;
    }
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let (a, b) = ((j + 1) % 3, (j + 2) % 3);
            let (c, d) = ((i + 1) % 3, (i + 2) % 3);
            r[i][j] = (m[a][c] * m[b][d] - m[a][d] * m[b][c]) / det;
        }
    }
    Some(r)
}

struct Point {
    camera: usize,
    x: f64,
    r: f64,
    blended: bool,
    /// Placed by the sub-frame marker (not by a digit blend).
    marker: bool,
    /// Allowed range of y (single-value frames), ns since t0.
    y_lo: f64,
    y_hi: f64,
    tau: f64,
}

/// Fits the Kinect clock to the Kinect observations (stamps are Kinect PC clock).
pub fn fit_clock(
    kinect: &[Observation],
    delay: DisplayDelay,
    t0_ns: i64,
    options: &FitOptions,
) -> Result<ClockFit, AlignError> {
    if kinect.len() < MIN_BLENDED {
        return Err(AlignError::TooFewFrames {
            what: "Kinect colour frames with a readable screen".into(),
            needed: MIN_BLENDED,
            found: kinect.len(),
        });
    }
    let rate = options.rate();
    let e = if options.use_blends {
        measured_exposure(kinect, options.kinect_exposure_ns, rate)
    } else {
        options.kinect_exposure_ns
    };
    let d = delay.delay_ns;
    let pts: Vec<Point> = kinect
        .iter()
        .map(|o| {
            let frame = unwrap_frame(o.decoded.frame_index, o.stamp_ns);
            let tau = (o.stamp_ns - t0_ns) as f64;
            if options.use_blends
                && let Some(y) = o
                    .decoded
                    .subframe
                    .and_then(|sf| marker_mid_exposure(o, &sf, t0_ns, &delay, e, rate))
            {
                return Point {
                    camera: o.camera,
                    x: y,
                    r: tau - y,
                    blended: true,
                    marker: true,
                    y_lo: y,
                    y_hi: y,
                    tau,
                };
            }
            if options.use_blends
                && let Some((y_lo, y_hi)) = o
                    .decoded
                    .subframe
                    .and_then(|sf| marker_single_range(o, &sf, t0_ns, &delay, e, rate))
            {
                let y = 0.5 * (y_lo + y_hi);
                return Point {
                    camera: o.camera,
                    x: y,
                    r: tau - y,
                    blended: false,
                    marker: true,
                    y_lo,
                    y_hi,
                    tau,
                };
            }
            let (a, w) = if o.decoded.blend >= 1.0 - BLEND_EDGE {
                (frame + 1, 0.0)
            } else {
                (frame, o.decoded.blend)
            };
            let start = frame_start_since(a, t0_ns);
            let blended = options.use_blends && w > BLEND_EDGE;
            let (y_lo, y_hi) = (start + d + e / 2.0, start + FRAME_NS + d - e / 2.0);
            let y = if blended {
                start + FRAME_NS + d + e * (w - 0.5)
            } else {
                0.5 * (y_lo + y_hi)
            };
            Point {
                camera: o.camera,
                x: y,
                r: tau - y,
                blended,
                marker: false,
                y_lo,
                y_hi,
                tau,
            }
        })
        .collect();
    // Consensus: lines through random pairs, scored by inlier count.
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut best = (0usize, 0.0f64, 0.0f64);
    for _ in 0..300 {
        let i = rng.random_range(0..pts.len());
        let j = rng.random_range(0..pts.len());
        let (p, q) = (&pts[i], &pts[j]);
        let b = if (q.x - p.x).abs() > 0.5e9 {
            (q.r - p.r) / (q.x - p.x)
        } else {
            0.0
        };
        if b.abs() > 3e-3 {
            continue;
        }
        let a = p.r - b * p.x;
        let n = pts
            .iter()
            .filter(|s| (s.r - a - b * s.x).abs() < CONSENSUS_TOL_NS)
            .count();
        if n > best.0 {
            best = (n, a, b);
        }
    }
    let (_, a0, b0) = best;
    let mut inlier: Vec<bool> = pts
        .iter()
        .map(|s| (s.r - a0 - b0 * s.x).abs() < CONSENSUS_TOL_NS)
        .collect();
    let n_consensus = inlier.iter().filter(|v| **v).count();
    if n_consensus < MIN_BLENDED {
        return Err(AlignError::TooFewFrames {
            what: "Kinect frames agreeing on one clock line".into(),
            needed: MIN_BLENDED,
            found: n_consensus,
        });
    }
    let blended_idx: Vec<usize> = (0..pts.len())
        .filter(|&i| inlier[i] && pts[i].blended)
        .collect();
    let span_ns = {
        let xs: Vec<f64> = (0..pts.len())
            .filter(|&i| inlier[i])
            .map(|i| pts[i].x)
            .collect();
        xs.iter().copied().fold(f64::MIN, f64::max) - xs.iter().copied().fold(f64::MAX, f64::min)
    }
    .max(1e9);
    let (offset, drift, off_sigma, drift_sigma, method, used, curv);
    if blended_idx.len() >= MIN_BLENDED {
        // Sub-frame: least squares on blended inliers with MAD rejection.
        let mut keep = blended_idx.clone();
        let mut ab = (a0, b0);
        for _ in 0..4 {
            let x: Vec<f64> = keep.iter().map(|&i| pts[i].x).collect();
            let r: Vec<f64> = keep.iter().map(|&i| pts[i].r).collect();
            ab = line_fit(&x, &r).unwrap_or(ab);
            let res: Vec<f64> = blended_idx
                .iter()
                .map(|&i| (pts[i].r - ab.0 - ab.1 * pts[i].x).abs())
                .collect();
            let mad = median(&res);
            let tol = (4.0 * 1.4826 * mad).max(200_000.0);
            let next: Vec<usize> = blended_idx
                .iter()
                .zip(&res)
                .filter(|(_, r)| **r <= tol)
                .map(|(i, _)| *i)
                .collect();
            if next == keep || next.len() < MIN_BLENDED {
                break;
            }
            keep = next;
        }
        for (i, flag) in inlier.iter_mut().enumerate() {
            if pts[i].blended {
                *flag = keep.contains(&i);
            }
        }
        let x: Vec<f64> = keep.iter().map(|&i| pts[i].x).collect();
        let r: Vec<f64> = keep.iter().map(|&i| pts[i].r).collect();
        for (xi, ri) in x.iter().zip(&r) {
            tracing::trace!(
                "blended point: y {:.6} s since t0, tau - y {:.6} s",
                xi * 1e-9,
                ri * 1e-9
            );
        }
        // Bootstrap.
        let mut offs = Vec::with_capacity(options.bootstrap_rounds);
        let mut drs = Vec::with_capacity(options.bootstrap_rounds);
        let (mut bx, mut br) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        for _ in 0..options.bootstrap_rounds {
            for k in 0..x.len() {
                let j = rng.random_range(0..x.len());
                bx[k] = x[j];
                br[k] = r[j];
            }
            if let Some((a, b)) = line_fit(&bx, &br) {
                offs.push(a);
                drs.push(b);
            }
        }
        let sd = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len().max(2) - 1) as f64).sqrt()
        };
        offset = ab.0;
        drift = ab.1;
        // Beyond the bootstrap's random part: digit blend fractions carry a systematic error of
        // about 1.5% of the exposure (blur, JPEG, near-edge blends), marker readings about 0.2%
        // (measured by `flexrec bench align` against the simulator's truth: per-phase biases
        // within 10 us at 8 ms), which can vary across the span of the frames; the delay's
        // uncertainty moves every frame alike.
        let marker_share =
            keep.iter().filter(|&&i| pts[i].marker).count() as f64 / keep.len().max(1) as f64;
        let sys_ns = (0.002 * marker_share + 0.015 * (1.0 - marker_share)) * e;
        // The part of it that changes across the span (what tilts the line): with the marker,
        // the phase-dependent bias the bench measures, a quarter of the above.
        let sys_slope_ns = (0.0005 * marker_share + 0.015 * (1.0 - marker_share)) * e;
        let blended_span =
            x.iter().copied().fold(f64::MIN, f64::max) - x.iter().copied().fold(f64::MAX, f64::min);
        // With a display timeline, every frame is placed against the fitted refresh grid: its
        // period's error tilts them all (its phase's is the delay's uncertainty).
        // Without one, a free-running display's unmeasured clock error moves the marker's
        // changes against LTC at up to its tolerance.
        let unmeasured = if delay.timeline.is_none() && marker_share > 0.5 {
            options.display_clock_tolerance_ppm.unwrap_or(0.0) * 1e-6 / 3f64.sqrt()
        } else {
            0.0
        };
        let grid_slope = delay
            .timeline
            .as_ref()
            .map_or(unmeasured, |tl| tl.refresh_ppm_sigma * 1e-6);
        off_sigma = (sd(&offs).powi(2)
            + delay.sigma_ns.powi(2)
            + sys_ns.powi(2)
            + (unmeasured * 0.5 * blended_span).powi(2))
        .sqrt();
        drift_sigma = (sd(&drs).powi(2)
            + (2.0 * sys_slope_ns / blended_span.max(0.2e9)).powi(2)
            + grid_slope.powi(2))
        .sqrt();
        method = "sub-frame";
        used = keep.len();
        curv = curvature_t(&x, &r);
    } else {
        // Single-value frames only: the clock is known to within the part of the value the
        // exposure leaves free. Each frame bounds the offset for a given drift; the drift whose
        // bounds leave the widest common range (the centre of the lines every frame allows, as
        // the frames' phase against the display sweeps), and the offset in the middle of it.
        let idx: Vec<usize> = (0..pts.len()).filter(|&i| inlier[i]).collect();
        let k = idx.len() / 50;
        let bounds = |b: f64| -> (f64, f64) {
            // tau = y + off + b y  =>  off in [tau - (1+b) y_hi, tau - (1+b) y_lo].
            let mut lo: Vec<f64> = idx
                .iter()
                .map(|&i| pts[i].tau - (1.0 + b) * pts[i].y_hi)
                .collect();
            let mut hi: Vec<f64> = idx
                .iter()
                .map(|&i| pts[i].tau - (1.0 + b) * pts[i].y_lo)
                .collect();
            lo.sort_by(f64::total_cmp);
            hi.sort_by(f64::total_cmp);
            (lo[lo.len() - 1 - k], hi[k])
        };
        let b_centre = b0.clamp(-2e-3, 2e-3);
        let (b_min, b_max) = (b_centre - 1.5e-3, b_centre + 1.5e-3);
        let steps = 600;
        let scan: Vec<(f64, f64)> = (0..=steps)
            .map(|j| {
                let b = b_min + (b_max - b_min) * j as f64 / steps as f64;
                let (l, h) = bounds(b);
                (b, h - l)
            })
            .collect();
        let best = scan
            .iter()
            .copied()
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .unwrap_or((b_centre, 0.0));
        let step = (b_max - b_min) / steps as f64;
        let (mut ba, mut bb) = (best.0 - step, best.0 + step);
        for _ in 0..40 {
            let (m1, m2) = (ba + (bb - ba) / 3.0, bb - (bb - ba) / 3.0);
            let (s1, s2) = (bounds(m1), bounds(m2));
            if s1.1 - s1.0 >= s2.1 - s2.0 {
                bb = m2;
            } else {
                ba = m1;
            }
        }
        let b = 0.5 * (ba + bb);
        let (l, h) = bounds(b);
        let (l, h) = if l <= h { (l, h) } else { (h, l) };
        offset = 0.5 * (l + h);
        drift = b;
        off_sigma = ((0.5 * (h - l)).powi(2) / 3.0 + delay.sigma_ns.powi(2)).sqrt();
        // The drifts every frame allows (a common range left), else the spread the frames'
        // width allows over the span.
        let feasible: Vec<f64> = scan.iter().filter(|x| x.1 >= 0.0).map(|x| x.0).collect();
        let widths: Vec<f64> = (0..pts.len())
            .filter(|&i| inlier[i])
            .map(|i| pts[i].y_hi - pts[i].y_lo)
            .collect();
        let mut interval_drift_sigma = if feasible.len() >= 2 {
            let range = feasible[feasible.len() - 1] - feasible[0] + step;
            0.5 * range / 3f64.sqrt()
        } else {
            median(&widths).max(1e6) / span_ns / 3f64.sqrt()
        };
        let marker_share = (0..pts.len())
            .filter(|&i| inlier[i] && pts[i].marker)
            .count() as f64
            / widths.len().max(1) as f64;
        if delay.timeline.is_none() && marker_share > 0.5 {
            let tol = options.display_clock_tolerance_ppm.unwrap_or(0.0) * 1e-6 / 3f64.sqrt();
            interval_drift_sigma = interval_drift_sigma.hypot(tol);
        }
        drift_sigma = interval_drift_sigma;
        method = if marker_share > 0.5 {
            "marker-interval"
        } else {
            "frame-interval"
        };
        used = widths.len();
        curv = 0.0;
    }
    let residuals: Vec<FitResidual> = pts
        .iter()
        .zip(&inlier)
        .map(|(p, &inl)| {
            let fitted = offset + drift * p.x;
            let res = if p.blended {
                p.r - fitted
            } else {
                // Distance of the fitted mid-exposure outside the allowed range.
                let y_fit = (p.tau - offset) / (1.0 + drift);
                if y_fit < p.y_lo {
                    y_fit - p.y_lo
                } else if y_fit > p.y_hi {
                    y_fit - p.y_hi
                } else {
                    0.0
                }
            };
            let y_fit = (p.tau - offset) / (1.0 + drift);
            FitResidual {
                allowed_ns: if p.blended {
                    [0.0, 0.0]
                } else {
                    [p.y_lo - y_fit, p.y_hi - y_fit]
                },
                camera: p.camera,
                ltc_since_t0_s: p.x * 1e-9,
                residual_ns: res,
                blended: p.blended,
                inlier: inl,
            }
        })
        .collect();
    let fit_res: Vec<f64> = residuals
        .iter()
        .filter(|r| r.inlier && (r.blended || method == "frame-interval"))
        .map(|r| r.residual_ns)
        .collect();
    let rms = (fit_res.iter().map(|v| v * v).sum::<f64>() / fit_res.len().max(1) as f64).sqrt();
    let inliers = inlier.iter().filter(|v| **v).count();
    Ok(ClockFit {
        t0_ltc_ns: t0_ns,
        offset_ns: offset,
        drift_ppm: drift * 1e6,
        offset_sigma_ns: off_sigma,
        drift_sigma_ppm: drift_sigma * 1e6,
        residual_rms_ns: rms,
        inlier_share: inliers as f64 / pts.len() as f64,
        frames_used: used,
        frames_decoded: pts.len(),
        method: method.into(),
        exposure_ns: e,
        curvature_t: curv,
        display_delay: delay,
        residuals,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Synthetic observations from the model itself (no rendering).
    fn synth(
        offset_ns: f64,
        drift: f64,
        delay_ns: f64,
        phase_ns: f64,
    ) -> (Vec<Observation>, Vec<Observation>) {
        let t0: i64 = 1_750_000_000_000_000_000;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let observe = |m_ns: f64, exposure: f64| -> DecodedTimecode {
            // Value on screen at LTC t (since t0): frame floor((t - D) * 30).
            let shown = |t: f64| ((t - delay_ns) / FRAME_NS).floor() as i64;
            let (s, e) = (m_ns - exposure / 2.0, m_ns + exposure / 2.0);
            let (a, b) = (shown(s), shown(e));
            let w = if a == b {
                0.0
            } else {
                (e - ((b as f64) * FRAME_NS + delay_ns)) / exposure
            };
            let base = t0 / 1_000_000_000 * 30;
            DecodedTimecode {
                frame_index: (base + a).rem_euclid(FRAMES_PER_DAY),
                blend: w,
                residual_rms: 0.01,
                confidence: 1.0,
                subframe: None,
            }
        };
        let mvs = (0..120)
            .map(|k| {
                let m = k as f64 * FRAME_NS + 400_000.0;
                Observation {
                    camera: 2,
                    stamp_ns: t0 + m as i64,
                    decoded: observe(m, 5e6),
                }
            })
            .collect();
        let kin = (0..240)
            .map(|k| {
                // Kinect frames evenly spaced on its own clock.
                let tau = phase_ns + (k / 2) as f64 * FRAME_NS + (k % 2) as f64 * 160_000.0;
                let m = (tau - offset_ns) / (1.0 + drift);
                let mut decoded = observe(m, 8e6);
                if k % 17 == 3 {
                    decoded.frame_index += 30; // a misread second
                }
                let jitter: f64 = rng.random_range(-20_000.0..20_000.0);
                Observation {
                    camera: k % 2,
                    stamp_ns: t0 + (tau + jitter) as i64,
                    decoded,
                }
            })
            .collect();
        (kin, mvs)
    }

    #[test]
    fn recovers_offset_and_drift_from_blended_frames_despite_misreads() {
        // Phase chosen so the Kinect exposures straddle display changes.
        let (offset, drift) = (2.5e9, 350e-6);
        for phase in [36_000_000.0, 31_000_000.0] {
            let (kin, mvs) = synth(offset, drift, 33_333_333.0, offset + phase);
            let t0 = mvs[0].stamp_ns - 400_000;
            let opts = FitOptions::default();
            let delay = display_delay(&mvs, t0, &opts).unwrap();
            assert!(
                (delay.delay_ns - 33_333_333.0).abs() < 50_000.0,
                "{delay:?}"
            );
            let fit = fit_clock(&kin, delay, t0, &opts).unwrap();
            let nb = kin.iter().filter(|o| o.decoded.blend > 0.03).count();
            assert_eq!(
                fit.method,
                "sub-frame",
                "{nb} blended; {:?}",
                &fit.residuals[..4]
            );
            assert!(
                (fit.offset_ns - offset).abs() < 100_000.0,
                "offset {} vs {offset}",
                fit.offset_ns
            );
            assert!(
                (fit.drift_ppm - 350.0).abs() < 20.0,
                "drift {}",
                fit.drift_ppm
            );
            assert!(fit.inlier_share < 0.97, "misreads must be rejected");
        }
    }

    /// A marker reading from the model: overlaps of the exposure with each sub-frame's display
    /// interval `[s P + D, (s + 1) P + D)`, plus cell noise.
    fn marker_reading(
        m_ns: f64,
        exposure: f64,
        delay_ns: f64,
        t0: i64,
        noise: &mut impl FnMut() -> f64,
    ) -> SubframeReading {
        let start = m_ns - exposure / 2.0;
        let per_s = (SCREEN_FPS * SUBFRAMES_PER_FRAME) as f64;
        let abs_start_s = t0 as f64 * 1e-9 + (start - delay_ns) * 1e-9;
        let s_first = (abs_start_s * per_s).floor() as i64;
        let mut cells = [0.0f64; 8];
        let mut weights = [0.0f64; 8];
        let mut count = 0;
        for k in 0..4i64 {
            let s = s_first + k;
            let a = subframe_start_since(s, t0) + delay_ns;
            let b = a + SUBFRAME_NS;
            let w = ((b.min(start + exposure) - a.max(start)).max(0.0)) / exposure;
            if w > 0.0 {
                cells[s.rem_euclid(8) as usize] += w;
                weights[count] = w;
                count += 1;
            }
        }
        for c in &mut cells {
            *c += noise();
        }
        let first = s_first;
        SubframeReading {
            first_subframe_index: first.rem_euclid(SUBFRAMES_PER_DAY),
            first_cell: first.rem_euclid(8) as usize,
            weights,
            count,
            cells,
        }
    }

    #[test]
    fn the_marker_places_every_frame_to_tens_of_microseconds_and_measures_the_exposure() {
        let t0: i64 = 1_750_000_000_000_000_000;
        let (offset, drift, delay) = (-3.1e9, -220e-6, 27_300_000.0);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut noise = || rng.random_range(-0.004..0.004);
        let obs = |m: f64, e: f64, stamp: i64, cam: usize, noise: &mut dyn FnMut() -> f64| {
            let mut n = || noise();
            let sf = marker_reading(m, e, delay, t0, &mut n);
            let frame = sf.first_subframe_index.div_euclid(8);
            Observation {
                camera: cam,
                stamp_ns: stamp,
                decoded: DecodedTimecode {
                    frame_index: frame,
                    blend: 0.0,
                    residual_rms: 0.01,
                    confidence: 1.0,
                    subframe: Some(sf),
                },
            }
        };
        let mvs: Vec<Observation> = (0..240)
            .map(|k| {
                let m = k as f64 * FRAME_NS + 1_234_567.0;
                obs(m, 5e6, t0 + m as i64, 2, &mut noise)
            })
            .collect();
        let mut kin: Vec<Observation> = (0..480)
            .map(|k| {
                let tau = offset + 17e6 + (k / 2) as f64 * FRAME_NS + (k % 2) as f64 * 160_000.0;
                let m = (tau - offset) / (1.0 + drift);
                obs(m, 8e6, t0 + tau as i64, k % 2, &mut noise)
            })
            .collect();
        // Misread seconds.
        for o in kin.iter_mut().step_by(23) {
            if let Some(sf) = &mut o.decoded.subframe {
                sf.first_subframe_index += 30 * 8;
            }
        }
        let opts = FitOptions::default().kinect_exposure_ns(6e6);
        let d = display_delay(&mvs, t0, &opts).unwrap();
        assert_eq!(d.method, "display-timeline");
        assert!((d.delay_ns - delay).abs() < 10_000.0, "{d:?}");
        // A display locked to LTC: the grid has the marker's period, and every value shows at
        // its start plus the delay (anywhere in the one-period range the changes allow).
        let tl = d.timeline.clone().unwrap();
        assert!(tl.refresh_ppm.abs() < 5.0, "{tl:?}");
        let g = 1_750_000_000i64 * 240 + 600;
        let shown = tl.appears_ns(marker_start_since(g, t0, 240));
        assert!(
            (shown - marker_start_since(g, t0, 240) - delay).abs() < 10_000.0,
            "{tl:?}"
        );
        let fit = fit_clock(&kin, d.clone(), t0, &opts).unwrap();
        assert!(
            (fit.exposure_ns - 8e6).abs() < 0.01 * 8e6,
            "exposure {} measured, not the 6 ms option",
            fit.exposure_ns
        );
        assert!(
            (fit.offset_ns - offset).abs() < 20_000.0,
            "{}",
            fit.offset_ns
        );
        assert!((fit.drift_ppm + 220.0).abs() < 5.0, "{}", fit.drift_ppm);
        assert!((fit.offset_ns - offset).abs() < 2.0 * fit.offset_sigma_ns);
        assert!(fit.inlier_share < 0.97, "misreads rejected");
        let frame_level = fit_clock(&kin, d, t0, &opts.use_blends(false)).unwrap();
        assert!(
            (frame_level.offset_ns - offset).abs() > (fit.offset_ns - offset).abs(),
            "the marker beats the digits alone"
        );
    }

    /// A marker reading of a free-running display: refresh `k` reaches the glass at
    /// `phase + k T` (ns since `t0`) and shows the value of that instant minus `lag` at `rate`.
    fn free_running_reading(
        m_ns: f64,
        exposure: f64,
        display: (f64, f64, f64, u32),
        t0: i64,
        noise: &mut dyn FnMut() -> f64,
    ) -> (SubframeReading, DecodedTimecode) {
        let (phase, period, lag, rate) = display;
        let start = m_ns - exposure / 2.0;
        let value_of = |k: i64| {
            let t = t0 as f64 * 1e-9 + (phase + k as f64 * period - lag) * 1e-9;
            (
                (t * f64::from(rate)).floor() as i64,
                (t * 30.0).floor() as i64,
            )
        };
        let k0 = ((start - phase) / period).floor() as i64;
        let mut cells = [0.0f64; 8];
        let mut lit: Vec<(i64, i64, f64)> = Vec::new();
        for k in k0..k0 + 6 {
            let (a, b) = (phase + k as f64 * period, phase + (k + 1) as f64 * period);
            let w = ((b.min(start + exposure) - a.max(start)).max(0.0)) / exposure;
            if w > 0.0 {
                let (g, f) = value_of(k);
                cells[g.rem_euclid(8) as usize] += w;
                match lit.last_mut() {
                    Some(l) if l.0 == g => l.2 += w,
                    _ => lit.push((g, f, w)),
                }
            }
        }
        for c in &mut cells {
            *c += noise();
        }
        let mut weights = [0.0; 8];
        for (i, l) in lit.iter().enumerate().take(8) {
            weights[i] = l.2;
        }
        let f0 = lit[0].1;
        let blend: f64 = lit.iter().filter(|l| l.1 > f0).map(|l| l.2).sum();
        let sf = SubframeReading {
            first_subframe_index: -1, // only the 240 Hz reader fills this in
            first_cell: lit[0].0.rem_euclid(8) as usize,
            weights,
            count: lit.len(),
            cells,
        };
        let d = DecodedTimecode {
            frame_index: f0.rem_euclid(FRAMES_PER_DAY),
            blend,
            residual_rms: 0.01,
            confidence: 1.0,
            subframe: Some(sf),
        };
        (sf, d)
    }

    #[test]
    fn a_free_running_display_is_fitted_and_places_the_kinect_frames_at_every_refresh_rate() {
        let t0: i64 = 1_750_000_000_000_000_000;
        let (offset, drift) = (1.9e9, 260e-6);
        for (rate, ppm, lag) in [
            (144u32, 85.0, 14.2e6),
            (120, -60.0, 31.0e6),
            (60, 40.0, 9.0e6),
        ] {
            let period = 1e9 / (f64::from(rate) * (1.0 + ppm * 1e-6));
            let display = (1_111_111.0, period, lag, rate);
            let mut rng = ChaCha8Rng::seed_from_u64(u64::from(rate));
            let mut noise = || rng.random_range(-0.004..0.004);
            // Two LTC-locked capture cameras at 30 Hz, 5 ms exposures, over 20 s.
            let mvs: Vec<Observation> = (0..1200)
                .map(|k| {
                    let m = (k / 2) as f64 * FRAME_NS + 2_500_000.0;
                    let (_, d) = free_running_reading(m, 5e6, display, t0, &mut noise);
                    Observation {
                        camera: 2 + k % 2,
                        stamp_ns: t0 + m as i64,
                        decoded: d,
                    }
                })
                .collect();
            let mut truth = Vec::new();
            let kin: Vec<Observation> = (0..1200)
                .map(|k| {
                    let tau = offset
                        + 7_300_000.0
                        + (k / 2) as f64 * FRAME_NS
                        + (k % 2) as f64 * 160_000.0;
                    let m = (tau - offset) / (1.0 + drift);
                    truth.push((t0 + tau as i64, m));
                    let (_, d) = free_running_reading(m, 8e6, display, t0, &mut noise);
                    Observation {
                        camera: k % 2,
                        stamp_ns: t0 + tau as i64,
                        decoded: d,
                    }
                })
                .collect();
            let opts = FitOptions::default().marker_rate_hz(rate);
            let d = display_delay(&mvs, t0, &opts).unwrap();
            assert_eq!(d.method, "display-timeline", "{rate} Hz: {d:?}");
            let tl = d.timeline.clone().unwrap();
            assert!((tl.refresh_ppm - ppm).abs() < 2.0, "{rate} Hz: {tl:?}");
            let fit = fit_clock(&kin, d, t0, &opts).unwrap();
            assert_eq!(fit.method, "sub-frame", "{rate} Hz");
            let mut err: Vec<f64> = truth
                .iter()
                .map(|&(stamp, m)| ((fit.ltc_time_ns(stamp) - t0) as f64 - m).abs())
                .collect();
            err.sort_by(f64::total_cmp);
            let (med, p99) = (err[err.len() / 2], err[err.len() * 99 / 100]);
            eprintln!(
                "{rate} Hz: median {med:.0} ns, p99 {p99:.0} ns, {} sub-frame of {}",
                fit.frames_used,
                kin.len()
            );
            assert!(
                med < 50_000.0 && p99 < 200_000.0,
                "{rate} Hz: median {med} ns, p99 {p99} ns"
            );
        }
    }

    #[test]
    fn capture_frames_that_never_see_a_change_bound_the_delay_honestly() {
        // A 60 Hz display keeping one phase against the 30 Hz capture cameras, its changes
        // falling between their 5 ms exposures: the delay is known to within the 11.7 ms the
        // exposures leave free, and the Kinect fit says so.
        let t0: i64 = 1_750_000_000_000_000_000;
        let (offset, drift) = (-0.7e9, 90e-6);
        let period = 1e9 / (60.0 * (1.0 + 2e-6));
        let display = (9_000_000.0, period, 17.0e6, 60);
        let mut rng = ChaCha8Rng::seed_from_u64(60);
        let mut noise = || rng.random_range(-0.004..0.004);
        let mvs: Vec<Observation> = (0..600)
            .map(|k| {
                let m = k as f64 * FRAME_NS + 2_500_000.0;
                let (_, d) = free_running_reading(m, 5e6, display, t0, &mut noise);
                Observation {
                    camera: 2,
                    stamp_ns: t0 + m as i64,
                    decoded: d,
                }
            })
            .collect();
        assert!(mvs.iter().all(|o| o.decoded.subframe.unwrap().count == 1));
        let mut truth = Vec::new();
        let kin: Vec<Observation> = (0..600)
            .map(|k| {
                let tau = offset + 3_000_000.0 + k as f64 * FRAME_NS;
                let m = (tau - offset) / (1.0 + drift);
                truth.push((t0 + tau as i64, m));
                let (_, d) = free_running_reading(m, 8e6, display, t0, &mut noise);
                Observation {
                    camera: 0,
                    stamp_ns: t0 + tau as i64,
                    decoded: d,
                }
            })
            .collect();
        let opts = FitOptions::default().marker_rate_hz(60);
        let d = display_delay(&mvs, t0, &opts).unwrap();
        assert_eq!(d.method, "marker-interval", "{d:?}");
        assert!(d.sigma_ns > 2e6 && d.sigma_ns < 4e6, "{d:?}");
        let fit = fit_clock(&kin, d, t0, &opts).unwrap();
        let worst = truth
            .iter()
            .map(|&(stamp, m)| ((fit.ltc_time_ns(stamp) - t0) as f64 - m).abs())
            .fold(0.0, f64::max);
        assert!(worst < 6.5e6, "worst {worst} ns");
        let true_offset = offset;
        assert!(
            (fit.offset_ns - true_offset).abs() < 1.96 * fit.offset_sigma_ns,
            "offset {} vs {true_offset} +- {}",
            fit.offset_ns,
            1.96 * fit.offset_sigma_ns
        );
    }

    #[test]
    fn old_calibrations_without_screen_parameters_read_as_the_240_hz_screen() {
        let old = br#"{"cameras": {}, "sync_screen": {"corners_world": [[0,0,0],[1,0,0],[1,1,0],[0,1,0]]}}"#;
        let p = super::super::parse_screen_params(old).unwrap();
        assert_eq!(p, flexrec_schemas::sync_screen::ScreenParams::default());
        let new = br#"{"sync_screen": {"marker_rate_hz": 144, "marker_cells": 8, "refresh_hz": 143.9, "predicted_latency_ms": 12.0}}"#;
        let p = super::super::parse_screen_params(new).unwrap();
        assert_eq!((p.marker_rate_hz, p.refresh_hz), (144, 143.9));
        let bad = br#"{"sync_screen": {"marker_rate_hz": 500}}"#;
        let e = super::super::parse_screen_params(bad).unwrap_err();
        assert!(e.to_string().contains("sync_screen.marker_rate_hz"), "{e}");
        let bad = br#"{"sync_screen": {"marker_rate_hz": "fast"}}"#;
        let e = super::super::parse_screen_params(bad).unwrap_err();
        assert!(e.to_string().contains("not a whole number"), "{e}");
    }

    #[test]
    fn single_value_frames_give_a_wide_honest_interval() {
        let (offset, drift) = (-1.2e9, -100e-6);
        let (kin, mvs) = synth(offset, drift, 33_333_333.0, offset + 50_000_000.0);
        let t0 = mvs[0].stamp_ns - 400_000;
        let opts = FitOptions::default();
        let delay = display_delay(&mvs, t0, &opts).unwrap();
        let fit = fit_clock(&kin, delay, t0, &opts).unwrap();
        assert_eq!(fit.method, "frame-interval");
        assert!((fit.offset_ns - offset).abs() < 1.96 * fit.offset_sigma_ns * 1.8);
        assert!(fit.offset_sigma_ns > 1e6);
    }

    #[test]
    fn too_few_frames_is_an_error() {
        let (kin, mvs) = synth(0.0, 0.0, 33_333_333.0, 0.0);
        let t0 = mvs[0].stamp_ns;
        let opts = FitOptions::default();
        let delay = display_delay(&mvs, t0, &opts).unwrap();
        let err = fit_clock(&kin[..3], delay, t0, &opts).unwrap_err();
        assert!(err.to_string().contains("found 3"), "{err}");
        assert!(display_delay(&[], t0, &opts).is_err());
    }
}
