//! Clock mapping: the LTC timebase (ns since the Unix epoch) and the online, outlier-robust fit
//! of a host clock to it.
//!
//! The capture pipeline only sees the narrow [`ClockMapping`] trait. [`OnlineClockMapper`] is the
//! LTC-driven implementation: it is fed `(host_time_ns, ltc_time_ns)` pairs (one per decoded
//! frame, from [`crate::ltc::LtcReader`]) and fits `ltc = host + offset + drift * (host - ref)`
//! by least squares over a sliding window, after rejecting observations whose residual exceeds
//! `outlier_k` robust standard deviations (median absolute deviation).

use std::collections::VecDeque;

use chrono::NaiveDate;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SyncError};
use crate::timecode::{NS_PER_DAY, NS_PER_S, Timecode};

/// Maps host-clock instants onto the LTC timebase and back.
pub trait ClockMapping {
    /// LTC time (ns since the Unix epoch) at host time `host_time_ns`, or `None` while the
    /// mapping is not established.
    fn to_ltc_ns(&self, host_time_ns: i64) -> Option<i64>;
    /// Host time at LTC time `ltc_time_ns`, or `None` while the mapping is not established.
    fn to_host_ns(&self, ltc_time_ns: i64) -> Option<i64>;
    /// The current fit, or `None` while the mapping is not established.
    fn status(&self) -> Option<MappingStatus>;
}

/// The state of a clock fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MappingStatus {
    /// Host time the fit is referenced to.
    pub ref_host_ns: i64,
    /// `ltc - host` at `ref_host_ns`.
    pub offset_ns: i64,
    /// `d(ltc - host) / d(host)` in ppm: negative when the host clock runs fast against LTC.
    pub drift_ppm: f64,
    /// RMS residual of the inliers in the window, ns.
    pub residual_rms_ns: f64,
    /// Observations used by the fit.
    pub inliers: usize,
    /// Observations rejected as outliers since the start.
    pub rejected: u64,
    /// Times the fit restarted after a jump.
    pub resets: u64,
}

/// A fixed linear mapping `ltc = host + offset_ns + drift_ppm * 1e-6 * (host - ref_host_ns)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinearClockMapping {
    /// The fit state this mapping was taken from.
    pub status: MappingStatus,
}

impl LinearClockMapping {
    /// The mapping as the shared clock model, with the host as reference and LTC as the clock.
    pub fn clock(&self) -> flexrec_base::LinearClock {
        let s = &self.status;
        flexrec_base::LinearClock::new(s.offset_ns, s.drift_ppm, s.ref_host_ns)
    }
}

impl ClockMapping for LinearClockMapping {
    fn to_ltc_ns(&self, host_time_ns: i64) -> Option<i64> {
        Some(self.clock().clock_time_ns(host_time_ns))
    }
    fn to_host_ns(&self, ltc_time_ns: i64) -> Option<i64> {
        Some(self.clock().reference_time_ns(ltc_time_ns))
    }
    fn status(&self) -> Option<MappingStatus> {
        Some(self.status)
    }
}

/// The LTC timebase: turns time-of-day timecode into ns since the Unix epoch on a session date,
/// following midnight wraps (forwards and, for reverse play, backwards).
///
/// The time of day of a frame is its frame count since midnight times the frame duration, so
/// at 29.97 drop-frame the label 01:00:00;00 is 3599.9964 s after midnight, and a drop-frame
/// day is 86 399.9136 s long: at the wrap the LTC time jumps forward by 86.4 ms, which the
/// online mapper treats as a clock jump (it restarts after `reset_after` frames).
#[derive(Debug, Clone, PartialEq)]
pub struct LtcTimebase {
    midnight_ns: i64,
    day_offset: i64,
    last_tod_ns: Option<i64>,
}

impl LtcTimebase {
    /// Timecode 00:00:00:00 is midnight UTC of `session_date`.
    pub fn new(session_date: NaiveDate) -> Self {
        let midnight = session_date
            .and_hms_opt(0, 0, 0)
            .map(|t| t.and_utc().timestamp())
            .unwrap_or(0);
        Self {
            midnight_ns: midnight * NS_PER_S,
            day_offset: 0,
            last_tod_ns: None,
        }
    }

    /// Parse the session date as `YYYY-MM-DD`.
    pub fn from_date_str(date: &str) -> Result<Self> {
        let d = NaiveDate::parse_from_str(date.trim(), "%Y-%m-%d").map_err(|e| {
            SyncError::InvalidOption {
                field: "session_date",
                value: date.to_string(),
                reason: format!("expected YYYY-MM-DD: {e}"),
            }
        })?;
        Ok(Self::new(d))
    }

    /// Unix ns of midnight of the session date.
    pub fn midnight_ns(&self) -> i64 {
        self.midnight_ns
    }

    /// LTC time of the start of `tc`, advancing the day when the timecode wraps past midnight
    /// (a jump of more than 12 h backwards) and stepping back for the reverse.
    pub fn ltc_time_ns(&mut self, tc: &Timecode) -> i64 {
        let tod = tc.to_ns_since_midnight();
        if let Some(last) = self.last_tod_ns {
            if tod < last - NS_PER_DAY / 2 {
                self.day_offset += 1;
            } else if tod > last + NS_PER_DAY / 2 {
                self.day_offset -= 1;
            }
        }
        self.last_tod_ns = Some(tod);
        self.midnight_ns + self.day_offset * NS_PER_DAY + tod
    }
}

/// Options of [`OnlineClockMapper`].
#[derive(Debug, Clone, PartialEq)]
pub struct MapperOptions {
    window_s: f64,
    min_points: usize,
    outlier_k: f64,
    outlier_floor_ns: f64,
    reset_after: usize,
}

impl Default for MapperOptions {
    fn default() -> Self {
        Self {
            window_s: 20.0,
            min_points: 8,
            outlier_k: 4.0,
            outlier_floor_ns: 100_000.0,
            reset_after: 30,
        }
    }
}

impl MapperOptions {
    /// Defaults as stated on each setter.
    pub fn new() -> Self {
        Self::default()
    }
    /// Length of the sliding fit window in host seconds. Default 20.
    pub fn window_s(mut self, window_s: f64) -> Self {
        self.window_s = window_s;
        self
    }
    /// Observations needed before the mapping is established. Default 8.
    pub fn min_points(mut self, min_points: usize) -> Self {
        self.min_points = min_points;
        self
    }
    /// Outlier gate in robust standard deviations. Default 4.
    pub fn outlier_k(mut self, k: f64) -> Self {
        self.outlier_k = k;
        self
    }
    /// Smallest outlier gate in ns, whatever the spread. Default 100 000 (100 us).
    pub fn outlier_floor_ns(mut self, floor_ns: f64) -> Self {
        self.outlier_floor_ns = floor_ns;
        self
    }
    /// Consecutive rejections after which the fit restarts from the rejected points (a clock
    /// jump). Default 30.
    pub fn reset_after(mut self, n: usize) -> Self {
        self.reset_after = n;
        self
    }
}

/// What happened to one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Observation {
    /// Used by the fit; residual against the fit before it was added, ns.
    Accepted { residual_ns: f64 },
    /// Rejected as an outlier; residual against the fit, ns.
    Rejected { residual_ns: f64 },
    /// Accepted while the fit is not yet established.
    Warmup,
    /// Too many consecutive rejections: the fit restarted.
    Reset,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Fit {
    intercept: f64,
    slope: f64,
    sigma: f64,
    rms: f64,
    inliers: usize,
}

/// Online LTC-driven clock mapping (see the module docs).
#[derive(Debug)]
pub struct OnlineClockMapper {
    opts: MapperOptions,
    /// `(host - host_ref, (ltc - host) - offset_ref)` as exact integers.
    points: VecDeque<(i64, i64)>,
    rejected_recent: Vec<(i64, i64)>,
    host_ref: i64,
    offset_ref: i64,
    fit: Option<Fit>,
    rejected: u64,
    resets: u64,
}

impl OnlineClockMapper {
    /// A new mapper; errors name an invalid option.
    pub fn new(opts: MapperOptions) -> Result<Self> {
        let bad = |field: &'static str, value: String, reason: &str| SyncError::InvalidOption {
            field,
            value,
            reason: reason.to_string(),
        };
        if !(opts.window_s.is_finite() && opts.window_s > 0.0) {
            return Err(bad("window_s", opts.window_s.to_string(), "must be > 0"));
        }
        if opts.min_points < 3 {
            return Err(bad(
                "min_points",
                opts.min_points.to_string(),
                "must be >= 3",
            ));
        }
        if !(opts.outlier_k.is_finite() && opts.outlier_k > 0.0) {
            return Err(bad("outlier_k", opts.outlier_k.to_string(), "must be > 0"));
        }
        if opts.reset_after == 0 {
            return Err(bad("reset_after", "0".into(), "must be >= 1"));
        }
        Ok(Self {
            opts,
            points: VecDeque::new(),
            rejected_recent: Vec::new(),
            host_ref: 0,
            offset_ref: 0,
            fit: None,
            rejected: 0,
            resets: 0,
        })
    }

    /// Feed one `(host time, LTC time)` pair of the same instant.
    pub fn observe(&mut self, host_time_ns: i64, ltc_time_ns: i64) -> Observation {
        if self.points.is_empty() && self.rejected_recent.is_empty() {
            self.host_ref = host_time_ns;
            self.offset_ref = ltc_time_ns.wrapping_sub(host_time_ns);
        }
        let p = (
            host_time_ns.wrapping_sub(self.host_ref),
            ltc_time_ns
                .wrapping_sub(host_time_ns)
                .wrapping_sub(self.offset_ref),
        );
        let Some(fit) = self.fit else {
            self.add(p);
            return Observation::Warmup;
        };
        let residual = p.1 as f64 - (fit.intercept + fit.slope * p.0 as f64);
        let gate = (self.opts.outlier_k * fit.sigma).max(self.opts.outlier_floor_ns);
        if residual.abs() > gate {
            self.rejected += 1;
            self.rejected_recent.push(p);
            if self.rejected_recent.len() >= self.opts.reset_after {
                tracing::warn!(
                    "clock mapping restarts: {} consecutive observations off the fit by up to {:.1} ms",
                    self.rejected_recent.len(),
                    residual.abs() / 1e6
                );
                self.restart();
                return Observation::Reset;
            }
            return Observation::Rejected {
                residual_ns: residual,
            };
        }
        self.rejected_recent.clear();
        self.add(p);
        Observation::Accepted {
            residual_ns: residual,
        }
    }

    fn restart(&mut self) {
        let recent = std::mem::take(&mut self.rejected_recent);
        self.points.clear();
        self.fit = None;
        self.resets += 1;
        // Re-reference on the newest rejected point and refill with the recent run.
        let raw: Vec<(i64, i64)> = recent
            .iter()
            .map(|&(x, y)| {
                let host = x.wrapping_add(self.host_ref);
                (host, y.wrapping_add(self.offset_ref).wrapping_add(host))
            })
            .collect();
        if let Some(&(h, l)) = raw.last() {
            self.host_ref = h;
            self.offset_ref = l.wrapping_sub(h);
        }
        for (h, l) in raw {
            let p = (
                h.wrapping_sub(self.host_ref),
                l.wrapping_sub(h).wrapping_sub(self.offset_ref),
            );
            self.add(p);
        }
    }

    fn add(&mut self, p: (i64, i64)) {
        self.points.push_back(p);
        let window_ns = (self.opts.window_s * NS_PER_S as f64) as i64;
        while let Some(&(x, _)) = self.points.front() {
            if p.0.wrapping_sub(x) > window_ns {
                self.points.pop_front();
            } else {
                break;
            }
        }
        if self.points.len() >= self.opts.min_points {
            self.fit = robust_fit(
                &self.points,
                self.opts.outlier_k,
                self.opts.outlier_floor_ns,
            );
        }
    }

    /// A snapshot of the current fit as a fixed mapping.
    pub fn snapshot(&self) -> Option<LinearClockMapping> {
        self.status().map(|status| LinearClockMapping { status })
    }
}

impl ClockMapping for OnlineClockMapper {
    fn to_ltc_ns(&self, host_time_ns: i64) -> Option<i64> {
        let fit = self.fit?;
        let x = host_time_ns.wrapping_sub(self.host_ref) as f64;
        let y = fit.intercept + fit.slope * x;
        Some(
            host_time_ns
                .wrapping_add(self.offset_ref)
                .wrapping_add(y.round() as i64),
        )
    }

    fn to_host_ns(&self, ltc_time_ns: i64) -> Option<i64> {
        let fit = self.fit?;
        // ltc - offset_ref - host_ref = x + intercept + slope * x
        let u = ltc_time_ns
            .wrapping_sub(self.offset_ref)
            .wrapping_sub(self.host_ref) as f64;
        let x = (u - fit.intercept) / (1.0 + fit.slope);
        Some(self.host_ref.wrapping_add(x.round() as i64))
    }

    fn status(&self) -> Option<MappingStatus> {
        let fit = self.fit?;
        // Re-reference to the newest point so offset_ns is current.
        let newest = self.points.back().map_or(0, |p| p.0);
        let y_newest = fit.intercept + fit.slope * newest as f64;
        Some(MappingStatus {
            ref_host_ns: self.host_ref.wrapping_add(newest),
            offset_ns: self.offset_ref.wrapping_add(y_newest.round() as i64),
            drift_ppm: fit.slope * 1e6,
            residual_rms_ns: fit.rms,
            inliers: fit.inliers,
            rejected: self.rejected,
            resets: self.resets,
        })
    }
}

fn least_squares(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    Some((my - slope * mx, slope))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Least squares, then two passes of dropping points beyond `k` robust sigmas and refitting.
fn robust_fit(points: &VecDeque<(i64, i64)>, k: f64, floor_ns: f64) -> Option<Fit> {
    let all: Vec<(f64, f64)> = points.iter().map(|&(x, y)| (x as f64, y as f64)).collect();
    let (mut a, mut b) = least_squares(&all)?;
    let mut kept = all.clone();
    let mut sigma = 0.0;
    for _ in 0..2 {
        let mut abs_res: Vec<f64> = all.iter().map(|p| (p.1 - a - b * p.0).abs()).collect();
        sigma = 1.4826 * median(&mut abs_res);
        let gate = (k * sigma).max(floor_ns);
        kept = all
            .iter()
            .copied()
            .filter(|p| (p.1 - a - b * p.0).abs() <= gate)
            .collect();
        if let Some((na, nb)) = least_squares(&kept) {
            a = na;
            b = nb;
        }
    }
    let rms = (kept
        .iter()
        .map(|p| (p.1 - a - b * p.0).powi(2))
        .sum::<f64>()
        / kept.len().max(1) as f64)
        .sqrt();
    Some(Fit {
        intercept: a,
        slope: b,
        sigma,
        rms,
        inliers: kept.len(),
    })
}

/// The LTC reader and the online mapper together: push stamped audio, read the mapping.
#[derive(Debug)]
pub struct LtcClock {
    reader: crate::ltc::LtcReader,
    mapper: OnlineClockMapper,
}

impl LtcClock {
    /// Combine a reader and a mapper.
    pub fn new(reader: crate::ltc::LtcReader, mapper: OnlineClockMapper) -> Self {
        Self { reader, mapper }
    }
    /// Decode one buffer (first sample at `host_time_ns`), feed its frames to the mapper and
    /// return them.
    pub fn push(
        &mut self,
        host_time_ns: i64,
        buffer: crate::ltc::AudioBuffer<'_>,
    ) -> Vec<crate::ltc::TimecodeSample> {
        let frames = self.reader.push(host_time_ns, buffer);
        for f in &frames {
            self.mapper.observe(f.host_time_ns, f.ltc_time_ns);
        }
        frames
    }
    /// The reader.
    pub fn reader(&self) -> &crate::ltc::LtcReader {
        &self.reader
    }
    /// The mapper.
    pub fn mapper(&self) -> &OnlineClockMapper {
        &self.mapper
    }
}

impl ClockMapping for LtcClock {
    fn to_ltc_ns(&self, host_time_ns: i64) -> Option<i64> {
        self.mapper.to_ltc_ns(host_time_ns)
    }
    fn to_host_ns(&self, ltc_time_ns: i64) -> Option<i64> {
        self.mapper.to_host_ns(ltc_time_ns)
    }
    fn status(&self) -> Option<MappingStatus> {
        self.mapper.status()
    }
}
