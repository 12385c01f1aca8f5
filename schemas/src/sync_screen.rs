//! The sync screen's specification, shared by what draws it (`flexrec screen` on a lab monitor,
//! the simulated lab's monitor) and what reads it (`flexrec align`): the running timecode
//! `HH:MM:SS:FF` (30 fps, non-drop) in seven-segment digits above a row of eight marker cells,
//! all laid out on a texture of known size that the calibration places in the world
//! (`calibration.json`, `sync_screen.corners_world`).
//!
//! The marker counts at the display's refresh rate: at LTC time `t` the value shown is marker
//! index `floor(t * marker_rate_hz)` (since midnight), and the lit cell is that index modulo 8.
//! A display refreshing at `marker_rate_hz` thus changes the marker at every refresh. At 240 Hz
//! the eight cells are the eight 1/240 s eighths of a timecode frame; at 60 Hz a cell lasts
//! 16.7 ms and the row cycles every 4 timecode frames; at 144 Hz (4.8 values per timecode frame)
//! the row's cycle and the timecode frames do not line up, and the digits say which cycle it is.
//! Files recorded before the marker rate was recorded used 240 Hz ([`DEFAULT_MARKER_RATE_HZ`]).
//!
//! Rectangles are `(x0, y0, x1, y1)` in texels, ends exclusive.

use serde::{Deserialize, Serialize};

/// Timecode frames per second (non-drop) shown on the screen.
pub const TIMECODE_FPS: u32 = 30;
/// Marker cells in the row (at the default 240 Hz marker rate, one per eighth of a timecode
/// frame).
pub const MARKER_CELLS: u32 = 8;
/// Marker cells per timecode frame at the default marker rate (the cells of one frame at 240 Hz).
pub const SUBFRAMES_PER_FRAME: u32 = MARKER_CELLS;
/// Marker rate of recordings without screen parameters, Hz.
pub const DEFAULT_MARKER_RATE_HZ: u32 = 240;
/// Marker rates the screen supports, Hz: one value per refresh up to 240 Hz (more than eight
/// values per timecode frame would make the row ambiguous within a frame). A faster display
/// shows each value for two or more refreshes.
pub const MARKER_RATE_RANGE_HZ: std::ops::RangeInclusive<u32> = 24..=240;
const NS_PER_S: i128 = 1_000_000_000;

/// What the screen shows for one LTC instant: the timecode frame (its digits) and the marker
/// index (its lit cell is the index modulo [`MARKER_CELLS`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShownValue {
    /// Timecode frame number since 00:00:00:00 (unwrapped), `floor(t * 30)`.
    pub frame_index: i64,
    /// Marker index since 00:00:00:00 (unwrapped), `floor(t * marker_rate_hz)`.
    pub marker_index: i64,
}

impl ShownValue {
    /// The value for LTC time `ltc_time_ns` (ns since timecode 00:00:00:00) at `marker_rate_hz`.
    pub fn at(ltc_time_ns: i64, marker_rate_hz: u32) -> Self {
        let t = i128::from(ltc_time_ns);
        ShownValue {
            frame_index: (t * i128::from(TIMECODE_FPS)).div_euclid(NS_PER_S) as i64,
            marker_index: (t * i128::from(marker_rate_hz)).div_euclid(NS_PER_S) as i64,
        }
    }

    /// The lit marker cell, `0..MARKER_CELLS`.
    pub fn marker_cell(&self) -> usize {
        self.marker_index.rem_euclid(i64::from(MARKER_CELLS)) as usize
    }

    /// The eight timecode digits `HH MM SS FF` (the day wraps at 24 h).
    pub fn digits(&self) -> [u8; 8] {
        timecode_digits(self.frame_index)
    }
}

/// LTC start of marker index `marker_index` at `marker_rate_hz`, ns since 00:00:00:00 (rounded
/// up to the ns, so that [`ShownValue::at`] of the result gives the index back).
pub fn marker_start_ns(marker_index: i64, marker_rate_hz: u32) -> i64 {
    let num = i128::from(marker_index) * NS_PER_S;
    let r = i128::from(marker_rate_hz);
    (num + r - 1).div_euclid(r) as i64
}

/// The digits `HH MM SS FF` of timecode frame `frame_index` (30 fps non-drop, wrapped at 24 h).
pub fn timecode_digits(frame_index: i64) -> [u8; 8] {
    let f = frame_index.rem_euclid(24 * 3600 * i64::from(TIMECODE_FPS));
    let fps = i64::from(TIMECODE_FPS);
    let (h, m, s, ff) = (f / (3600 * fps), f / (60 * fps) % 60, f / fps % 60, f % fps);
    [
        h / 10,
        h % 10,
        m / 10,
        m % 10,
        s / 10,
        s % 10,
        ff / 10,
        ff % 10,
    ]
    .map(|d| d as u8)
}

/// The screen's parameters as a recording carries them (`calibration.json`, `sync_screen`):
/// what `flexrec align` needs besides the corners to read the screen and place its changes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScreenParams {
    /// Marker rate, Hz (the display's nominal refresh rate, at most 240).
    pub marker_rate_hz: u32,
    /// Cells in the marker row (always [`MARKER_CELLS`] in this version of the screen).
    pub marker_cells: u32,
    /// The display's nominal refresh rate, Hz (measured by `flexrec screen`, or configured).
    pub refresh_hz: f64,
    /// The frame-buffer-to-photon latency the screen program added to its present times, ms
    /// (0 when it showed the LTC of the present instant).
    pub predicted_latency_ms: f64,
    /// How far the display's refresh clock may be from LTC, ppm: 0 for a display locked to LTC,
    /// a monitor's clock tolerance (100 ppm) for a free-running one. What the aligner assumes
    /// where it cannot measure the display's clock.
    #[serde(default)]
    pub display_clock_tolerance_ppm: f64,
}

/// Clock tolerance of a free-running monitor, ppm.
pub const FREE_RUNNING_TOLERANCE_PPM: f64 = 100.0;

impl Default for ScreenParams {
    /// The parameters recordings without them were made with: a 240 Hz panel, no prediction.
    fn default() -> Self {
        ScreenParams {
            marker_rate_hz: DEFAULT_MARKER_RATE_HZ,
            marker_cells: MARKER_CELLS,
            refresh_hz: f64::from(DEFAULT_MARKER_RATE_HZ),
            predicted_latency_ms: 0.0,
            display_clock_tolerance_ppm: 0.0,
        }
    }
}

impl ScreenParams {
    /// The marker rate for a display refreshing at `refresh_hz`: one value per refresh up to
    /// 240 Hz; a faster display advances the marker every second (third, ...) refresh.
    pub fn marker_rate_for_refresh(refresh_hz: f64) -> u32 {
        let mut per = 1.0;
        while refresh_hz / per > f64::from(*MARKER_RATE_RANGE_HZ.end()) + 0.5 {
            per += 1.0;
        }
        ((refresh_hz / per).round() as u32).clamp(*MARKER_RATE_RANGE_HZ.start(), 240)
    }

    /// Checks the parameters; the error names the field.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !MARKER_RATE_RANGE_HZ.contains(&self.marker_rate_hz) {
            return Err((
                "sync_screen.marker_rate_hz",
                format!(
                    "{} Hz is outside {}..={} Hz",
                    self.marker_rate_hz,
                    MARKER_RATE_RANGE_HZ.start(),
                    MARKER_RATE_RANGE_HZ.end()
                ),
            ));
        }
        if self.marker_cells != MARKER_CELLS {
            return Err((
                "sync_screen.marker_cells",
                format!(
                    "{} cells; this version reads {MARKER_CELLS}",
                    self.marker_cells
                ),
            ));
        }
        if !(self.refresh_hz.is_finite() && self.refresh_hz > 0.0) {
            return Err(("sync_screen.refresh_hz", format!("{} Hz", self.refresh_hz)));
        }
        if !(self.display_clock_tolerance_ppm.is_finite()
            && (0.0..=1e4).contains(&self.display_clock_tolerance_ppm))
        {
            return Err((
                "sync_screen.display_clock_tolerance_ppm",
                format!("{} ppm", self.display_clock_tolerance_ppm),
            ));
        }
        if !self.predicted_latency_ms.is_finite() {
            return Err((
                "sync_screen.predicted_latency_ms",
                format!("{}", self.predicted_latency_ms),
            ));
        }
        Ok(())
    }
}

/// Draws the screen showing `value` into a luminance texture (`width x height`, row-major, row 0
/// at the top): 255 where lit, 0 elsewhere (the texture is cleared first).
pub fn draw_luma(texels: &mut [u8], width: usize, height: usize, value: &ShownValue) {
    texels.fill(0);
    let layout = DigitLayout::for_texture(width, height);
    let mut fill = |(x0, y0, x1, y1): TexelRect| {
        for y in y0..y1.min(height) {
            let row = &mut texels[y * width..(y + 1) * width];
            for t in &mut row[x0.min(width)..x1.min(width)] {
                *t = 255;
            }
        }
    };
    for (i, d) in value.digits().iter().enumerate() {
        for seg in 0..7 {
            if segment_lit(*d, seg) {
                fill(layout.segment_rect(i, seg));
            }
        }
    }
    for k in 0..3 {
        fill(layout.colon_rect(k, false));
        fill(layout.colon_rect(k, true));
    }
    fill(layout.marker_rect(value.marker_cell()));
}
/// Width of the screen texture in texels (its height follows the screen's aspect ratio).
pub const TEXTURE_WIDTH: usize = 384;

/// Seven-segment bits per digit value (segments a b c d e f g = bits 0..6).
pub const SEGMENTS: [u8; 10] = [
    0b011_1111, // 0
    0b000_0110, // 1
    0b101_1011, // 2
    0b100_1111, // 3
    0b110_0110, // 4
    0b110_1101, // 5
    0b111_1101, // 6
    0b000_0111, // 7
    0b111_1111, // 8
    0b110_1111, // 9
];

/// Whether segment `seg` (0 = a .. 6 = g) of digit value `d` is lit.
pub fn segment_lit(d: u8, seg: usize) -> bool {
    SEGMENTS[usize::from(d % 10)] & (1 << seg) != 0
}

/// A rectangle `(x0, y0, x1, y1)` in texels, ends exclusive.
pub type TexelRect = (usize, usize, usize, usize);

/// Layout of the digits and the sub-frame marker on the texture, in texels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DigitLayout {
    /// Left edge of each of the 8 digit cells.
    pub digit_x: [usize; 8],
    /// Top edge of the digit cells.
    pub top: usize,
    /// Digit cell width.
    pub cell_w: usize,
    /// Digit cell height.
    pub cell_h: usize,
    /// Stroke thickness.
    pub stroke: usize,
    /// Top edge of the marker row.
    pub marker_top: usize,
    /// Height of the marker cells.
    pub marker_h: usize,
}

impl DigitLayout {
    /// The layout for a texture of the given size: `HH:MM:SS:FF` filling about 92% of the width,
    /// the marker row (as wide as the digits, 0.45 digit heights tall, 0.3 below them) under it,
    /// the two centred together.
    pub fn for_texture(width: usize, height: usize) -> Self {
        // Units: a digit cell is 1.0 wide, a colon cell 0.45, gaps 0.18 between cells.
        let gap = 0.18;
        let colon = 0.45;
        let units = 8.0 + 3.0 * colon + 10.0 * gap;
        let mut cell_w = (width as f64 * 0.92 / units).floor();
        let mut cell_h = (cell_w * 1.75).floor();
        if cell_h * 1.75 > height as f64 * 0.8 {
            cell_h = (height as f64 * 0.8 / 1.75).floor();
            cell_w = (cell_h / 1.75).floor();
        }
        let marker_gap = (cell_h * 0.3).floor();
        let marker_h = (cell_h * 0.45).floor().max(1.0);
        let total = cell_w * units;
        let mut x = (width as f64 - total) / 2.0;
        let mut digit_x = [0usize; 8];
        for (i, dx) in digit_x.iter_mut().enumerate() {
            *dx = x.round() as usize;
            x += cell_w + gap * cell_w;
            if i % 2 == 1 && i < 7 {
                x += (colon + gap) * cell_w;
            }
        }
        let top = ((height as f64 - (cell_h + marker_gap + marker_h)) / 2.0).round();
        DigitLayout {
            digit_x,
            top: top as usize,
            cell_w: cell_w as usize,
            cell_h: cell_h as usize,
            stroke: ((cell_w * 0.2).round() as usize).max(1),
            marker_top: (top + cell_h + marker_gap) as usize,
            marker_h: marker_h as usize,
        }
    }

    /// Marker cell `j` (0..8): eight equal cells spanning the digits, separated by gaps of 0.4
    /// of their pitch.
    pub fn marker_rect(&self, j: usize) -> TexelRect {
        let x0 = self.digit_x[0] as f64;
        let x1 = (self.digit_x[7] + self.cell_w) as f64;
        let pitch = (x1 - x0) / SUBFRAMES_PER_FRAME as f64;
        let gap = pitch * 0.4;
        let a = (x0 + j as f64 * pitch + gap / 2.0).round() as usize;
        let b = (x0 + (j + 1) as f64 * pitch - gap / 2.0).round() as usize;
        (a, self.marker_top, b, self.marker_top + self.marker_h)
    }

    /// Segment `seg` (0 = a .. 6 = g) of digit cell `i`.
    pub fn segment_rect(&self, i: usize, seg: usize) -> TexelRect {
        let (x0, y0) = (self.digit_x[i], self.top);
        let (w, h, t) = (self.cell_w, self.cell_h, self.stroke);
        let mid = self.mid_y();
        match seg {
            0 => (x0 + t, y0, x0 + w - t, y0 + t),
            1 => (x0 + w - t, y0 + t, x0 + w, mid),
            2 => (x0 + w - t, mid + t, x0 + w, y0 + h - t),
            3 => (x0 + t, y0 + h - t, x0 + w - t, y0 + h),
            4 => (x0, mid + t, x0 + t, y0 + h - t),
            5 => (x0, y0 + t, x0 + t, mid),
            _ => (x0 + t, mid, x0 + w - t, mid + t),
        }
    }

    /// The two counters of digit cell `i`: the areas inside its upper and lower loops, never lit.
    pub fn counter_rects(&self, i: usize) -> [TexelRect; 2] {
        let (x0, y0) = (self.digit_x[i], self.top);
        let (w, h, t) = (self.cell_w, self.cell_h, self.stroke);
        let mid = self.mid_y();
        [
            (x0 + t, y0 + t, x0 + w - t, mid),
            (x0 + t, mid + t, x0 + w - t, y0 + h - t),
        ]
    }

    /// Colon dot between digit pairs `k` (0, 1, 2); `lower` selects the lower dot.
    pub fn colon_rect(&self, k: usize, lower: bool) -> TexelRect {
        let right_of = self.digit_x[2 * k + 1] + self.cell_w;
        let next = self.digit_x[2 * k + 2];
        let cx = (right_of + next) / 2;
        let t = self.stroke;
        let y = if lower {
            self.top + self.cell_h * 7 / 10
        } else {
            self.top + self.cell_h * 3 / 10 - t
        };
        (cx - t / 2, y, cx - t / 2 + t, y + t)
    }

    /// Top edge of the middle segments.
    fn mid_y(&self) -> usize {
        self.top + (self.cell_h - self.stroke) / 2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_marker_counts_at_its_rate_and_matches_the_240_hz_eighths() {
        // At 240 Hz the marker index is the sub-frame: frame * 8 + eighth.
        for t in (0..2_000_000_000i64).step_by(1_234_567) {
            let v = ShownValue::at(t, 240);
            let eighth = (i128::from(t) * 240 / 1_000_000_000) as i64 - v.frame_index * 8;
            assert!((0..8).contains(&eighth), "t {t}");
            assert_eq!(v.marker_index, v.frame_index * 8 + eighth);
        }
        for rate in [60, 120, 144, 240] {
            for g in [0i64, 1, 7, 143, 144, 1_000_001] {
                let t = marker_start_ns(g, rate);
                assert_eq!(
                    ShownValue::at(t, rate).marker_index,
                    g,
                    "{rate} Hz value {g}"
                );
                assert_eq!(ShownValue::at(t - 1, rate).marker_index, g - 1);
            }
        }
        let v = ShownValue::at(
            (((12 * 60 + 34) * 60 + 56) * 30 + 7) * 1_000_000_000 / 30 + 1,
            144,
        );
        assert_eq!(v.digits(), [1, 2, 3, 4, 5, 6, 0, 7]);
        assert_eq!(ScreenParams::marker_rate_for_refresh(59.94), 60);
        assert_eq!(ScreenParams::marker_rate_for_refresh(144.0), 144);
        assert_eq!(ScreenParams::marker_rate_for_refresh(360.0), 180);
        assert!(ScreenParams::default().validate().is_ok());
        let bad = ScreenParams {
            marker_rate_hz: 480,
            ..ScreenParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "sync_screen.marker_rate_hz");
    }

    #[test]
    fn the_layout_fits_the_texture_and_its_parts_do_not_overlap() {
        let l = DigitLayout::for_texture(TEXTURE_WIDTH, 218);
        let (x_end, y_end) = (l.digit_x[7] + l.cell_w, l.marker_top + l.marker_h);
        assert!(x_end <= TEXTURE_WIDTH && y_end <= 218, "{l:?}");
        assert!(
            l.digit_x.windows(2).all(|w| w[0] + l.cell_w < w[1]),
            "{l:?}"
        );
        for j in 0..SUBFRAMES_PER_FRAME as usize - 1 {
            assert!(
                l.marker_rect(j).2 < l.marker_rect(j + 1).0,
                "marker cells {j}"
            );
        }
        assert!(l.marker_top > l.top + l.cell_h, "marker below the digits");
        // Every digit value lights a different set of segments.
        for a in 0..10u8 {
            for b in a + 1..10 {
                assert!((0..7).any(|s| segment_lit(a, s) != segment_lit(b, s)));
            }
        }
    }
}
