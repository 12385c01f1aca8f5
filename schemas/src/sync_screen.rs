//! The sync screen's specification, shared by what draws it (the simulated lab's monitor) and
//! what reads it (`flexrec align`): the running timecode `HH:MM:SS:FF` (30 fps, non-drop) in
//! seven-segment digits above a row of eight sub-frame marker cells, one lit per eighth of the
//! timecode frame, all laid out on a texture of known size that the calibration places in the
//! world (`calibration.json`, `sync_screen.corners_world`).
//!
//! Rectangles are `(x0, y0, x1, y1)` in texels, ends exclusive.

/// Timecode frames per second (non-drop) shown on the screen.
pub const TIMECODE_FPS: u32 = 30;
/// Marker cells per timecode frame: the screen's finest displayed time step is 1/240 s.
pub const SUBFRAMES_PER_FRAME: u32 = 8;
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
