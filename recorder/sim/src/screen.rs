//! The sync screen: a monitor showing the running LTC timecode (30 fps, non-drop) in large
//! seven-segment digits above a sub-frame marker (a row of eight cells, one lit per eighth of the
//! timecode frame), refreshed at 240 Hz with a display latency, and the exposure arithmetic that
//! says which displayed values a camera frame integrates and with which weights.
//!
//! Why the marker: a 30 Hz camera looking at a 30 fps timecode sees the same phase of the display
//! frame after frame, so a short exposure rarely spans a change and the frame is placed only to
//! within a timecode frame. The marker changes at every refresh of a 240 Hz panel, so an exposure
//! longer than 4.17 ms always spans at least one change, and the cells' brightness fractions say
//! where in the exposure it fell.
//!
//! Clock: all times are LTC nanoseconds since timecode 00:00:00:00 (`ltc_time_ns`).

use crate::error::SimError;

/// The screen's layout is the lab's specification, shared with the aligner that reads it.
pub use flexrec_schemas::sync_screen::{
    DigitLayout, SEGMENTS, SUBFRAMES_PER_FRAME, TIMECODE_FPS, segment_lit,
};

const NS_PER_S: i128 = 1_000_000_000;

/// The screen's timecode (SMPTE `HH:MM:SS:FF`, 30 fps non-drop: flexrec's one timecode type)
/// and the value it shows as frame `frame` counted from 00:00:00:00.
pub use flexrec_sync::timecode::{Timecode, screen_timecode};

/// Timecode frame number (unwrapped) running at `ltc_time_ns`.
pub fn frame_index_at(ltc_time_ns: i64) -> i64 {
    (i128::from(ltc_time_ns) * i128::from(TIMECODE_FPS)).div_euclid(NS_PER_S) as i64
}

/// Sub-frame number (unwrapped, `frame * 8 + marker cell`) running at `ltc_time_ns`.
pub fn subframe_index_at(ltc_time_ns: i64) -> i64 {
    (i128::from(ltc_time_ns) * i128::from(TIMECODE_FPS * SUBFRAMES_PER_FRAME)).div_euclid(NS_PER_S)
        as i64
}

/// One displayed value inside an exposure window and the fraction of the exposure it was shown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisplayedTimecode {
    /// Unwrapped sub-frame number shown (`frame_index * 8 + marker cell`).
    pub subframe_index: i64,
    /// Unwrapped timecode frame number shown.
    pub frame_index: i64,
    /// The timecode shown.
    pub timecode: Timecode,
    /// Fraction of the exposure window during which it was shown (weights sum to 1).
    pub weight: f64,
}

/// Timing of the sync screen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncScreenTiming {
    refresh_hz: u32,
    latency_ns: i64,
    refresh_phase_ns: i64,
}

impl Default for SyncScreenTiming {
    fn default() -> Self {
        SyncScreenTiming {
            refresh_hz: 240,
            latency_ns: 23_500_000,
            refresh_phase_ns: 0,
        }
    }
}

/// Builder for [`SyncScreenTiming`].
#[derive(Debug, Clone, Copy, Default)]
pub struct SyncScreenTimingBuilder {
    timing: SyncScreenTiming,
}

impl SyncScreenTimingBuilder {
    /// Display refresh rate, Hz. Default 240 (the marker advances at every refresh; at 60 Hz it
    /// would advance by two cells per refresh).
    pub fn refresh_hz(mut self, hz: u32) -> Self {
        self.timing.refresh_hz = hz;
        self
    }

    /// Display latency: a refresh at time `r` shows the timecode of `r - latency`. Default 23.5 ms (a new value first shows at the refresh after it is due).
    pub fn latency_ns(mut self, ns: i64) -> Self {
        self.timing.latency_ns = ns;
        self
    }

    /// LTC time of refresh number 0; refreshes happen at `phase + floor(k * 1e9 / refresh_hz)`.
    /// Default 0.
    pub fn refresh_phase_ns(mut self, ns: i64) -> Self {
        self.timing.refresh_phase_ns = ns;
        self
    }

    /// Validates and returns the timing.
    pub fn build(self) -> Result<SyncScreenTiming, SimError> {
        let t = self.timing;
        if t.refresh_hz == 0 || t.refresh_hz > 1000 {
            return Err(SimError::InvalidConfig {
                field: "sync screen refresh_hz",
                value: t.refresh_hz.to_string(),
                message: "must be 1..=1000 Hz".to_string(),
            });
        }
        if !(0..=1_000_000_000).contains(&t.latency_ns) {
            return Err(SimError::InvalidConfig {
                field: "sync screen latency_ns",
                value: t.latency_ns.to_string(),
                message: "must be 0..=1e9 ns".to_string(),
            });
        }
        Ok(t)
    }
}

impl SyncScreenTiming {
    /// A builder starting from the defaults (240 Hz, 23.5 ms latency, phase 0).
    pub fn builder() -> SyncScreenTimingBuilder {
        SyncScreenTimingBuilder::default()
    }

    /// Refresh rate, Hz.
    pub fn refresh_hz(&self) -> u32 {
        self.refresh_hz
    }

    /// Display latency, ns.
    pub fn latency_ns(&self) -> i64 {
        self.latency_ns
    }

    /// LTC time of refresh number `k`.
    pub fn refresh_time_ns(&self, k: i64) -> i64 {
        self.refresh_phase_ns
            + (i128::from(k) * NS_PER_S).div_euclid(i128::from(self.refresh_hz)) as i64
    }

    /// Number of the last refresh at or before `ltc_time_ns`.
    pub fn last_refresh_index(&self, ltc_time_ns: i64) -> i64 {
        let d = i128::from(ltc_time_ns - self.refresh_phase_ns);
        let mut k = (d * i128::from(self.refresh_hz)).div_euclid(NS_PER_S) as i64;
        while self.refresh_time_ns(k + 1) <= ltc_time_ns {
            k += 1;
        }
        while self.refresh_time_ns(k) > ltc_time_ns {
            k -= 1;
        }
        k
    }

    /// Sub-frame number on the screen during refresh `k`.
    fn subframe_shown_by_refresh(&self, k: i64) -> i64 {
        subframe_index_at(self.refresh_time_ns(k) - self.latency_ns)
    }

    /// Sub-frame number (`frame * 8 + marker cell`) on the screen at `ltc_time_ns`.
    pub fn displayed_subframe_index(&self, ltc_time_ns: i64) -> i64 {
        self.subframe_shown_by_refresh(self.last_refresh_index(ltc_time_ns))
    }

    /// Timecode frame number on the screen at `ltc_time_ns`.
    pub fn displayed_frame_index(&self, ltc_time_ns: i64) -> i64 {
        self.displayed_subframe_index(ltc_time_ns)
            .div_euclid(i64::from(SUBFRAMES_PER_FRAME))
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
            let sub = self.subframe_shown_by_refresh(k);
            let frame = sub.div_euclid(i64::from(SUBFRAMES_PER_FRAME));
            let w = (seg_end - seg_start) as f64 / total;
            match out.last_mut() {
                Some(last) if last.subframe_index == sub => last.weight += w,
                _ => out.push(DisplayedTimecode {
                    subframe_index: sub,
                    frame_index: frame,
                    timecode: screen_timecode(frame),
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

    /// Draws `tc` and lights marker cell `subframe` (0..8) (clearing the texture first).
    pub fn draw(&mut self, tc: &Timecode, subframe: u8) {
        self.texels.fill(0);
        let layout = DigitLayout::for_texture(self.width, self.height);
        for (i, d) in tc.digits().iter().enumerate() {
            let bits = SEGMENTS[usize::from(*d)];
            for seg in 0..7 {
                if bits & (1 << seg) != 0 {
                    self.fill(layout.segment_rect(i, seg));
                }
            }
        }
        for k in 0..3 {
            self.fill(layout.colon_rect(k, false));
            self.fill(layout.colon_rect(k, true));
        }
        self.fill(layout.marker_rect(usize::from(subframe) % SUBFRAMES_PER_FRAME as usize));
    }

    fn fill(&mut self, (x0, y0, x1, y1): (usize, usize, usize, usize)) {
        for y in y0..y1.min(self.height) {
            let row = &mut self.texels[y * self.width..(y + 1) * self.width];
            for t in &mut row[x0.min(self.width)..x1.min(self.width)] {
                *t = 255;
            }
        }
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
        assert_eq!(t.refresh_hz(), 240);
        // 23.5 ms latency: refresh k (at k / 240 s) renders LTC k / 240 s - 23.5 ms, in sub-frame k - 6.
        for k in 1_000..1_050 {
            assert_eq!(t.displayed_subframe_index(t.refresh_time_ns(k)), k - 6);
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
                assert_eq!(pair[1].subframe_index, pair[0].subframe_index + 1);
            }
            let total: f64 = b.iter().map(|d| d.weight).sum();
            assert!((total - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn drawn_digits_light_exactly_their_segments() {
        let mut tex = ScreenTexture::new(384, 218);
        let tc = screen_timecode(((12 * 60 + 34) * 60 + 56) * 30 + 7);
        tex.draw(&tc, 5);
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
