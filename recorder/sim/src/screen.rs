//! The sync screen: a monitor showing the running LTC timecode (30 fps, non-drop) in large
//! seven-segment digits above a marker row of eight cells whose lit cell advances at every
//! refresh, on a display with a clock of its own, and the exposure arithmetic that says which
//! displayed values a camera frame integrates and with which weights.
//!
//! Why the marker: a 30 Hz camera looking at a 30 fps timecode sees the same phase of the display
//! frame after frame, so a short exposure rarely spans a change and the frame is placed only to
//! within a timecode frame. The marker changes at every refresh, so an exposure longer than a
//! refresh period always spans at least one change, and the cells' brightness fractions say
//! where in the exposure it fell.
//!
//! The display, as `flexrec screen` drives a real one: refresh `k` is presented at
//! `r_k = phase + k * T - latency` on the LTC timebase, with `T` the refresh period of the
//! display's own clock (nominal rate, `clock_ppm` off), and reaches the glass at
//! `r_k + latency + jitter_k`. It shows the value (timecode and marker index) of the instant
//! `r_k + predicted_latency`, the photon instant the program predicts. With the defaults
//! (240 Hz, exact clock, no prediction, no jitter) a refresh at glass time `g` shows the value of
//! `g - latency`: the locked 240 Hz panel of the first aligner.
//!
//! Clock: all times are LTC nanoseconds since timecode 00:00:00:00 (`ltc_time_ns`).

use crate::error::SimError;

/// The screen's layout is the lab's specification, shared with the aligner that reads it.
pub use flexrec_schemas::sync_screen::{
    DigitLayout, MARKER_CELLS, SEGMENTS, SUBFRAMES_PER_FRAME, ScreenParams, ShownValue,
    TIMECODE_FPS, segment_lit,
};

const NS_PER_S: i128 = 1_000_000_000;

/// The screen's timecode (SMPTE `HH:MM:SS:FF`, 30 fps non-drop: flexrec's one timecode type)
/// and the value it shows as frame `frame` counted from 00:00:00:00.
pub use flexrec_sync::timecode::{Timecode, screen_timecode};

/// Timecode frame number (unwrapped) running at `ltc_time_ns`.
pub fn frame_index_at(ltc_time_ns: i64) -> i64 {
    (i128::from(ltc_time_ns) * i128::from(TIMECODE_FPS)).div_euclid(NS_PER_S) as i64
}

/// One displayed value inside an exposure window and the fraction of the exposure it was shown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisplayedTimecode {
    /// Unwrapped marker index shown (its lit cell is the index modulo 8).
    pub marker_index: i64,
    /// Unwrapped timecode frame number shown.
    pub frame_index: i64,
    /// The timecode shown.
    pub timecode: Timecode,
    /// Fraction of the exposure window during which it was shown (weights sum to 1).
    pub weight: f64,
}

impl DisplayedTimecode {
    /// The value as the screen specification names it.
    pub fn shown(&self) -> ShownValue {
        ShownValue {
            frame_index: self.frame_index,
            marker_index: self.marker_index,
        }
    }
}

/// Timing of the sync screen's display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncScreenTiming {
    refresh_hz: f64,
    clock_ppm: f64,
    latency_ns: i64,
    predicted_latency_ns: i64,
    jitter_ns: f64,
    refresh_phase_ns: i64,
    /// Refresh period as the exact fraction `num / den` ns.
    period_num: i128,
    period_den: i128,
}

impl Default for SyncScreenTiming {
    fn default() -> Self {
        SyncScreenTiming::builder()
            .build()
            .expect("the default screen timing is valid")
    }
}

/// Builder for [`SyncScreenTiming`].
#[derive(Debug, Clone, Copy)]
pub struct SyncScreenTimingBuilder {
    refresh_hz: f64,
    clock_ppm: f64,
    latency_ns: i64,
    predicted_latency_ns: i64,
    jitter_ns: f64,
    refresh_phase_ns: i64,
}

impl Default for SyncScreenTimingBuilder {
    fn default() -> Self {
        SyncScreenTimingBuilder {
            refresh_hz: 240.0,
            clock_ppm: 0.0,
            latency_ns: 23_500_000,
            predicted_latency_ns: 0,
            jitter_ns: 0.0,
            refresh_phase_ns: 0,
        }
    }
}

impl SyncScreenTimingBuilder {
    /// Nominal display refresh rate, Hz (to the mHz). Default 240. The marker advances at every
    /// refresh up to 240 Hz ([`ScreenParams::marker_rate_for_refresh`]).
    pub fn refresh_hz(mut self, hz: impl Into<f64>) -> Self {
        self.refresh_hz = hz.into();
        self
    }

    /// Error of the display's refresh clock, ppm (positive: it refreshes faster than nominal).
    /// Default 0 (locked to LTC).
    pub fn clock_ppm(mut self, ppm: f64) -> Self {
        self.clock_ppm = ppm;
        self
    }

    /// Display latency from a refresh's present to its photons, ns. Default 23.5 ms.
    pub fn latency_ns(mut self, ns: i64) -> Self {
        self.latency_ns = ns;
        self
    }

    /// The latency the screen program adds to its present instants to show the LTC of the
    /// predicted photon instant, ns. Default 0 (it shows the LTC of the present).
    pub fn predicted_latency_ns(mut self, ns: i64) -> Self {
        self.predicted_latency_ns = ns;
        self
    }

    /// Standard deviation of the photon instant about its refresh, ns (bounded to a quarter of
    /// the period). Default 0.
    pub fn jitter_ns(mut self, ns: f64) -> Self {
        self.jitter_ns = ns;
        self
    }

    /// LTC time at which refresh number 0 reaches the glass (before jitter); refreshes follow
    /// every period of the display's clock. Default 0.
    pub fn refresh_phase_ns(mut self, ns: i64) -> Self {
        self.refresh_phase_ns = ns;
        self
    }

    /// Validates and returns the timing; errors name the `[screen]` key.
    pub fn build(self) -> Result<SyncScreenTiming, SimError> {
        let bad = |field: &'static str, value: String, message: &str| SimError::InvalidConfig {
            field,
            value,
            message: message.to_string(),
        };
        let t = self;
        if !(t.refresh_hz.is_finite() && (1.0..=1000.0).contains(&t.refresh_hz)) {
            return Err(bad(
                "screen refresh_hz",
                t.refresh_hz.to_string(),
                "must be 1..=1000 Hz",
            ));
        }
        if !(t.clock_ppm.is_finite() && t.clock_ppm.abs() <= 1000.0) {
            return Err(bad(
                "screen clock_ppm",
                t.clock_ppm.to_string(),
                "must be within +-1000 ppm",
            ));
        }
        if !(0..=1_000_000_000).contains(&t.latency_ns) {
            return Err(bad(
                "screen latency_ms",
                format!("{} ms", t.latency_ns as f64 * 1e-6),
                "must be 0..=1000 ms",
            ));
        }
        if !(0..=1_000_000_000).contains(&t.predicted_latency_ns) {
            return Err(bad(
                "screen predicted_latency_ms",
                format!("{} ms", t.predicted_latency_ns as f64 * 1e-6),
                "must be 0..=1000 ms",
            ));
        }
        if !(t.jitter_ns.is_finite() && (0.0..=1e7).contains(&t.jitter_ns)) {
            return Err(bad(
                "screen jitter_us",
                format!("{} us", t.jitter_ns * 1e-3),
                "must be 0..=10000 us",
            ));
        }
        // Period 1e9 / (R (1 + ppm 1e-6)) ns with R to the mHz and ppm to the milli-ppm, as an
        // exact fraction (the default gives 1e9 / 240 exactly).
        let r_milli = (t.refresh_hz * 1e3).round() as i128;
        let ppm_milli = (t.clock_ppm * 1e3).round() as i128;
        let (num, den) = (
            1_000_000_000i128 * 1_000 * 1_000_000_000,
            r_milli * (1_000_000_000 + ppm_milli),
        );
        Ok(SyncScreenTiming {
            refresh_hz: t.refresh_hz,
            clock_ppm: t.clock_ppm,
            latency_ns: t.latency_ns,
            predicted_latency_ns: t.predicted_latency_ns,
            jitter_ns: t.jitter_ns,
            refresh_phase_ns: t.refresh_phase_ns,
            period_num: num,
            period_den: den,
        })
    }
}

/// A deterministic standard normal draw per refresh (sum of four uniforms, scaled).
fn refresh_jitter_unit(k: i64) -> f64 {
    let mut x = (k as u64) ^ 0x5eed_5c4e_e11f_0000;
    let mut sum = 0.0;
    for _ in 0..4 {
        x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        sum += (z >> 11) as f64 / (1u64 << 53) as f64;
    }
    // Four uniforms: mean 2, variance 1/3.
    (sum - 2.0) * 3f64.sqrt()
}

impl SyncScreenTiming {
    /// A builder starting from the defaults (240 Hz locked to LTC, 23.5 ms latency, no
    /// prediction, no jitter, phase 0).
    pub fn builder() -> SyncScreenTimingBuilder {
        SyncScreenTimingBuilder::default()
    }

    /// Nominal refresh rate, Hz.
    pub fn refresh_hz(&self) -> f64 {
        self.refresh_hz
    }

    /// Error of the display's clock, ppm.
    pub fn clock_ppm(&self) -> f64 {
        self.clock_ppm
    }

    /// Display latency, ns.
    pub fn latency_ns(&self) -> i64 {
        self.latency_ns
    }

    /// The marker rate the screen program runs at for this display, Hz.
    pub fn marker_rate_hz(&self) -> u32 {
        ScreenParams::marker_rate_for_refresh(self.refresh_hz)
    }

    /// The parameters a recording of this screen carries (what the screen program knows:
    /// nominal rate, marker, predicted latency; not the display's true clock or latency).
    pub fn params(&self) -> ScreenParams {
        ScreenParams {
            marker_rate_hz: self.marker_rate_hz(),
            marker_cells: MARKER_CELLS,
            refresh_hz: self.refresh_hz,
            predicted_latency_ms: self.predicted_latency_ns as f64 * 1e-6,
            display_clock_tolerance_ppm: if self.clock_ppm == 0.0 && self.jitter_ns == 0.0 {
                0.0
            } else {
                flexrec_schemas::sync_screen::FREE_RUNNING_TOLERANCE_PPM
            },
        }
    }

    /// Glass instant of refresh `k` before jitter.
    fn nominal_refresh_ns(&self, k: i64) -> i64 {
        self.refresh_phase_ns + (i128::from(k) * self.period_num).div_euclid(self.period_den) as i64
    }

    /// LTC time at which refresh `k` reaches the glass.
    pub fn refresh_time_ns(&self, k: i64) -> i64 {
        let t = self.nominal_refresh_ns(k);
        if self.jitter_ns == 0.0 {
            return t;
        }
        let quarter = (self.period_num / self.period_den / 4) as f64;
        t + (refresh_jitter_unit(k) * self.jitter_ns)
            .clamp(-quarter, quarter)
            .round() as i64
    }

    /// Number of the last refresh on the glass at or before `ltc_time_ns`.
    pub fn last_refresh_index(&self, ltc_time_ns: i64) -> i64 {
        let d = i128::from(ltc_time_ns - self.refresh_phase_ns);
        let mut k = (d * self.period_den).div_euclid(self.period_num) as i64;
        while self.refresh_time_ns(k + 1) <= ltc_time_ns {
            k += 1;
        }
        while self.refresh_time_ns(k) > ltc_time_ns {
            k -= 1;
        }
        k
    }

    /// The value refresh `k` shows: that of its present instant plus the predicted latency.
    pub fn shown_by_refresh(&self, k: i64) -> ShownValue {
        let present = self.nominal_refresh_ns(k) - self.latency_ns;
        ShownValue::at(present + self.predicted_latency_ns, self.marker_rate_hz())
    }

    /// The value on the screen at `ltc_time_ns`.
    pub fn shown_at(&self, ltc_time_ns: i64) -> ShownValue {
        self.shown_by_refresh(self.last_refresh_index(ltc_time_ns))
    }

    /// Marker index on the screen at `ltc_time_ns` (at 240 Hz: `frame * 8 + marker cell`).
    pub fn displayed_marker_index(&self, ltc_time_ns: i64) -> i64 {
        self.shown_at(ltc_time_ns).marker_index
    }

    /// Timecode frame number on the screen at `ltc_time_ns`.
    pub fn displayed_frame_index(&self, ltc_time_ns: i64) -> i64 {
        self.shown_at(ltc_time_ns).frame_index
    }

    /// The timecode on the screen at `ltc_time_ns`.
    pub fn displayed_at(&self, ltc_time_ns: i64) -> Timecode {
        screen_timecode(self.displayed_frame_index(ltc_time_ns))
    }

    /// The distinct values shown during the exposure window `[t0, t1)` (LTC ns) with the fraction
    /// of the window each was shown, in display order. Errors if the window is empty.
    pub fn exposure_blend(
        &self,
        t0_ns: i64,
        t1_ns: i64,
    ) -> Result<Vec<DisplayedTimecode>, SimError> {
        let mut out = Vec::new();
        self.exposure_blend_into(t0_ns, t1_ns, &mut out)?;
        Ok(out)
    }

    /// [`SyncScreenTiming::exposure_blend`] into a reusable vector (cleared first).
    pub fn exposure_blend_into(
        &self,
        t0_ns: i64,
        t1_ns: i64,
        out: &mut Vec<DisplayedTimecode>,
    ) -> Result<(), SimError> {
        out.clear();
        if t1_ns <= t0_ns {
            return Err(SimError::InvalidConfig {
                field: "exposure window",
                value: format!("[{t0_ns}, {t1_ns}) ns"),
                message: "the window must end after it starts".to_string(),
            });
        }
        let total = (t1_ns - t0_ns) as f64;
        let mut k = self.last_refresh_index(t0_ns);
        let mut seg_start = t0_ns;
        while seg_start < t1_ns {
            let seg_end = self.refresh_time_ns(k + 1).min(t1_ns);
            let v = self.shown_by_refresh(k);
            let w = (seg_end - seg_start) as f64 / total;
            match out.last_mut() {
                Some(last) if last.shown() == v => last.weight += w,
                _ => out.push(DisplayedTimecode {
                    marker_index: v.marker_index,
                    frame_index: v.frame_index,
                    timecode: screen_timecode(v.frame_index),
                    weight: w,
                }),
            }
            seg_start = seg_end;
            k += 1;
        }
        Ok(())
    }
}

/// Luminance texture of the screen's display area showing one timecode: 0 = dark, 255 = lit.
/// Row-major, `width x height`, row 0 at the top of the display.
#[derive(Debug, Clone, PartialEq)]
pub struct ScreenTexture {
    /// Texture width, texels.
    pub width: usize,
    /// Texture height, texels.
    pub height: usize,
    /// Luminance texels.
    pub texels: Vec<u8>,
}

impl ScreenTexture {
    /// A dark texture of the given size.
    pub fn new(width: usize, height: usize) -> Self {
        ScreenTexture {
            width,
            height,
            texels: vec![0; width * height],
        }
    }

    /// Draws `value` (its timecode and lit marker cell), clearing the texture first.
    pub fn draw(&mut self, value: &ShownValue) {
        flexrec_schemas::sync_screen::draw_luma(&mut self.texels, self.width, self.height, value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timecode_formats_and_wraps_at_midnight() {
        let tc = screen_timecode(frame_index_at(
            ((13 * 60 + 7) * 60 + 9) * 1_000_000_000 + 500_000_000,
        ));
        assert_eq!(tc.to_string(), "13:07:09:15");
        assert_eq!(screen_timecode(tc.frame_count()), tc);
        assert_eq!(screen_timecode(24 * 3600 * 30).to_string(), "00:00:00:00");
        assert_eq!(screen_timecode(-1).to_string(), "23:59:59:29");
        // Frame boundaries are exact: 1/30 s is not a whole number of ns.
        assert_eq!(frame_index_at(33_333_333), 0);
        assert_eq!(frame_index_at(33_333_334), 1);
    }

    #[test]
    fn display_lags_by_the_latency_and_holds_between_refreshes() {
        let t = SyncScreenTiming::builder()
            .refresh_hz(60)
            .latency_ns(25_000_000)
            .build()
            .unwrap();
        // Refresh 6 at 100 ms shows the timecode of 75 ms (frame 2) until refresh 7 at 116.67 ms.
        assert_eq!(t.refresh_time_ns(6), 100_000_000);
        assert_eq!(t.last_refresh_index(116_666_665), 6);
        assert_eq!(t.last_refresh_index(116_666_666), 7);
        assert_eq!(t.displayed_frame_index(110_000_000), 2);
        let zero_latency = SyncScreenTiming::builder()
            .refresh_hz(60)
            .latency_ns(0)
            .build()
            .unwrap();
        assert_eq!(zero_latency.displayed_frame_index(110_000_000), 3);
        assert!(SyncScreenTiming::builder().latency_ns(-1).build().is_err());
    }

    #[test]
    fn the_marker_advances_at_every_240_hz_refresh_and_every_kinect_exposure_spans_a_change() {
        let t = SyncScreenTiming::default();
        assert_eq!(t.refresh_hz(), 240.0);
        // 23.5 ms latency: refresh k (at k / 240 s) renders LTC k / 240 s - 23.5 ms, in sub-frame k - 6.
        for k in 1_000..1_050 {
            assert_eq!(t.displayed_marker_index(t.refresh_time_ns(k)), k - 6);
            assert_eq!(
                t.displayed_frame_index(t.refresh_time_ns(k)),
                (k - 6).div_euclid(8)
            );
        }
        // Any 8 ms window holds two or three values, consecutive sub-frames, weights adding to one.
        for start in (4_000_000_000i64..4_034_000_000).step_by(370_001) {
            let b = t.exposure_blend(start, start + 8_000_000).unwrap();
            assert!((2..=3).contains(&b.len()), "{b:?}");
            for pair in b.windows(2) {
                assert_eq!(pair[1].marker_index, pair[0].marker_index + 1);
            }
            let total: f64 = b.iter().map(|d| d.weight).sum();
            assert!((total - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn a_free_running_display_changes_the_marker_at_every_refresh_of_its_own_clock() {
        for (hz, ppm) in [(144.0, 80.0), (60.0, -95.0), (120.0, 33.0), (240.0, -100.0)] {
            let t = SyncScreenTiming::builder()
                .refresh_hz(hz)
                .clock_ppm(ppm)
                .refresh_phase_ns(1_234_567)
                .latency_ns(20_000_000)
                .predicted_latency_ns(20_000_000)
                .build()
                .unwrap();
            let period = 1e9 / (hz * (1.0 + ppm * 1e-6));
            let k0 = t.last_refresh_index(3_600_000_000_000);
            let span = t.refresh_time_ns(k0 + 100_000) - t.refresh_time_ns(k0);
            assert!(
                (span as f64 - 100_000.0 * period).abs() <= 1.0,
                "{hz} Hz {ppm} ppm: {span} ns per 1e5 refreshes"
            );
            // Predicting the whole latency, the glass shows the LTC of its own instant (to within
            // a refresh), and the marker steps by one per refresh but where the display's clock
            // gains or loses a value on the marker's.
            let mut steps = [0usize; 3];
            for k in k0..k0 + 20_000 {
                let g = t.refresh_time_ns(k);
                let v = t.shown_at(g);
                let value_start = flexrec_schemas::sync_screen::marker_start_ns(
                    v.marker_index,
                    t.marker_rate_hz(),
                );
                let value_ns = 1_000_000_000 / i64::from(t.marker_rate_hz());
                assert!(
                    (0..=value_ns).contains(&(g - value_start)),
                    "{hz} Hz refresh {k}"
                );
                let step = t.shown_by_refresh(k + 1).marker_index - v.marker_index;
                steps[step as usize] += 1;
            }
            assert!(steps[1] >= 19_990, "{hz} Hz {ppm} ppm: steps {steps:?}");
        }
        let jittery = SyncScreenTiming::builder()
            .jitter_ns(300_000.0)
            .build()
            .unwrap();
        let d: Vec<i64> = (0..1000)
            .map(|k| jittery.refresh_time_ns(k) - SyncScreenTiming::default().refresh_time_ns(k))
            .collect();
        let rms = (d.iter().map(|&x| (x * x) as f64).sum::<f64>() / 1000.0).sqrt();
        assert!((200_000.0..400_000.0).contains(&rms), "jitter rms {rms} ns");
        assert!(d.iter().all(|x| x.abs() <= 1_041_667));
        assert!(
            SyncScreenTiming::builder()
                .clock_ppm(2000.0)
                .build()
                .is_err()
        );
    }

    #[test]
    fn drawn_digits_light_exactly_their_segments() {
        let mut tex = ScreenTexture::new(384, 218);
        let frame = ((12 * 60 + 34) * 60 + 56) * 30 + 7;
        let tc = screen_timecode(frame);
        tex.draw(&ShownValue {
            frame_index: frame,
            marker_index: frame * 8 + 5,
        });
        let layout = DigitLayout::for_texture(384, 218);
        for j in 0..8 {
            let (x0, y0, x1, y1) = layout.marker_rect(j);
            assert!(y0 >= layout.top + layout.cell_h && y1 <= 218 && x1 > x0 + 10);
            let v = tex.texels[((y0 + y1) / 2) * tex.width + (x0 + x1) / 2];
            assert_eq!(v == 255, j == 5, "marker cell {j}");
        }
        for (i, d) in tc.digits().iter().enumerate() {
            for seg in 0..7 {
                let (x0, y0, x1, y1) = layout.segment_rect(i, seg);
                let v = tex.texels[((y0 + y1) / 2) * tex.width + (x0 + x1) / 2];
                assert_eq!(
                    v == 255,
                    segment_lit(*d, seg),
                    "digit {i} ({d}) segment {seg}"
                );
            }
        }
        let lit = tex.texels.iter().filter(|&&v| v == 255).count();
        assert!(lit > 2000 && lit < tex.texels.len() / 3, "{lit} lit texels");
    }
}
