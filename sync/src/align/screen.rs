//! Reading the sync screen: where its digits and its sub-frame marker fall in a camera image
//! (from the calibration), a seven-segment reader that decodes `HH:MM:SS:FF`, including frames
//! whose exposure straddles a display change (two values blended in proportion), and the marker
//! reader: eight cells under the digits, one lit per eighth of the timecode frame (the screen's
//! 240 Hz refresh), whose brightness fractions say how long each sub-frame was shown during the
//! exposure.
//!
//! The reader is hand-written: the lab's screen has a fixed, known seven-segment layout, so the
//! segment positions are projected from the calibration and each segment's brightness is measured
//! directly. That is exact, needs no training data, and costs a few hundred pixel reads per frame,
//! where a general OCR engine would cost milliseconds and could not report blend fractions.

use super::AlignError;
pub use crate::timecode::screen_timecode;
use flexrec_schemas::sync_screen::{self, DigitLayout, SEGMENTS, TexelRect};

/// Width of the screen texture in texels (the lab screen's layout unit).
pub const SCREEN_TEXTURE_WIDTH: usize = sync_screen::TEXTURE_WIDTH;
/// Timecode frames per second (non-drop) shown on the screen.
pub const SCREEN_FPS: i64 = sync_screen::TIMECODE_FPS as i64;
/// Timecode frames in a day.
pub const FRAMES_PER_DAY: i64 = 24 * 3600 * SCREEN_FPS;
/// Marker cells (sub-frames) per timecode frame.
pub const SUBFRAMES_PER_FRAME: i64 = sync_screen::SUBFRAMES_PER_FRAME as i64;
/// Sub-frames in a day.
pub const SUBFRAMES_PER_DAY: i64 = FRAMES_PER_DAY * SUBFRAMES_PER_FRAME;

/// Segments read per frame: 8 digits x 7 segments.
pub const SEGMENT_COUNT: usize = 56;

/// The segment pattern (1 = lit) of the timecode `frame_index` (frames since midnight, wrapped).
pub fn segment_pattern(frame_index: i64) -> [f32; SEGMENT_COUNT] {
    let digits = timecode_digits(frame_index);
    let mut out = [0.0; SEGMENT_COUNT];
    for (i, d) in digits.iter().enumerate() {
        for s in 0..7 {
            if SEGMENTS[usize::from(*d)] & (1 << s) != 0 {
                out[i * 7 + s] = 1.0;
            }
        }
    }
    out
}

/// The eight displayed digits of `frame_index` (frames since midnight, wrapped at 24 h).
pub fn timecode_digits(frame_index: i64) -> [u8; 8] {
    sync_screen::timecode_digits(frame_index)
}

fn frame_index_of(h: i64, m: i64, s: i64, f: i64) -> i64 {
    ((h * 60 + m) * 60 + s) * SCREEN_FPS + f
}

/// A texel rectangle of the shared layout as `[x0, y0, x1, y1]`.
fn rect_f64((x0, y0, x1, y1): TexelRect) -> [f64; 4] {
    [x0 as f64, y0 as f64, x1 as f64, y1 as f64]
}

/// A pinhole camera with OpenCV lens distortion and its pose in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Intrinsics `[fx, fy, cx, cy]`, pixels.
    pub fx_fy_cx_cy: [f64; 4],
    /// Distortion coefficients (OpenCV order; `plumb_bob` 5 or `rational_polynomial` 8).
    pub distortion: Vec<f64>,
    /// `world_from_camera` translation, metres.
    pub translation_m: [f64; 3],
    /// `world_from_camera` rotation quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
}

impl CameraModel {
    /// Pixel `(u, v)` of a world point, or `None` behind the camera.
    pub fn project_world(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let [qx, qy, qz, qw] = self.rotation_xyzw;
        let n = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        let (x, y, z, w) = (qx / n, qy / n, qz / n, qw / n);
        // Rows of R (world_from_camera); camera point = R^T (p - t).
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        let d = [
            p[0] - self.translation_m[0],
            p[1] - self.translation_m[1],
            p[2] - self.translation_m[2],
        ];
        let c = [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2]);
        if c[2] <= 1e-3 {
            return None;
        }
        let (xn, yn) = (c[0] / c[2], c[1] / c[2]);
        let k = |i: usize| self.distortion.get(i).copied().unwrap_or(0.0);
        let r2 = xn * xn + yn * yn;
        let radial = (1.0 + k(0) * r2 + k(1) * r2 * r2 + k(4) * r2 * r2 * r2)
            / (1.0 + k(5) * r2 + k(6) * r2 * r2 + k(7) * r2 * r2 * r2);
        let xd = xn * radial + 2.0 * k(2) * xn * yn + k(3) * (r2 + 2.0 * xn * xn);
        let yd = yn * radial + k(2) * (r2 + 2.0 * yn * yn) + 2.0 * k(3) * xn * yn;
        let [fx, fy, cx, cy] = self.fx_fy_cx_cy;
        Some([fx * xd + cx, fy * yd + cy])
    }
}

/// The screen's display area in the world: corners top-left, top-right, bottom-right,
/// bottom-left as seen by a viewer, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenCorners {
    /// The four corners.
    pub corners_world_m: [[f64; 3]; 4],
}

/// Pixel positions (already in the decoded image's scale) at which one camera reads the screen.
#[derive(Debug, Clone)]
pub struct ScreenProbe {
    /// Sample positions per segment (digit-major), `(x, y)` in decoded pixels.
    segments: Vec<Vec<[f32; 2]>>,
    /// Sample positions of the always-dark counters.
    dark: Vec<Vec<[f32; 2]>>,
    /// Sample positions of the always-lit colon dots.
    bright: Vec<Vec<[f32; 2]>>,
    /// Sample positions of the eight marker cells.
    marker: Vec<Vec<[f32; 2]>>,
    /// Decoded image size the positions refer to.
    width: usize,
    height: usize,
    /// Screen width in decoded pixels (for choosing a decode scale).
    pub screen_width_px: f64,
    /// Stroke width in full-resolution pixels.
    pub stroke_px: f64,
}

impl ScreenProbe {
    /// Projects the screen layout into `camera`, for images decoded at `1 / scale_denom` of the
    /// camera resolution. Errors when the screen is not fully inside the image.
    pub fn new(
        camera_name: &str,
        camera: &CameraModel,
        screen: &ScreenCorners,
        scale_denom: u32,
    ) -> Result<Self, AlignError> {
        let [tl, tr, _br, bl] = screen.corners_world_m;
        let dist = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let (w_m, h_m) = (dist(tl, tr), dist(tl, bl));
        if !(w_m > 1e-3 && h_m > 1e-3) {
            return Err(AlignError::Calibration {
                field: "sync_screen.corners_world".into(),
                reason: format!("degenerate screen {w_m:.4} x {h_m:.4} m"),
            });
        }
        let tex_w = SCREEN_TEXTURE_WIDTH;
        let tex_h = ((tex_w as f64 * h_m / w_m).round() as usize).clamp(16, 2048);
        let s = f64::from(scale_denom.max(1));
        let (width, height) = (
            (camera.width as usize).div_ceil(scale_denom.max(1) as usize),
            (camera.height as usize).div_ceil(scale_denom.max(1) as usize),
        );
        let to_px = |u: f64, v: f64| -> Option<[f64; 2]> {
            let (a, b) = (u / tex_w as f64, v / tex_h as f64);
            let p = [0, 1, 2].map(|i| tl[i] + a * (tr[i] - tl[i]) + b * (bl[i] - tl[i]));
            let px = camera.project_world(p)?;
            Some([(px[0] + 0.5) / s - 0.5, (px[1] + 0.5) / s - 0.5])
        };
        let outside = || AlignError::ScreenNotVisible {
            camera: camera_name.to_string(),
            reason: "the screen's display area projects outside the image".into(),
        };
        let a = camera.project_world(tl).ok_or_else(outside)?;
        let b = camera.project_world(tr).ok_or_else(outside)?;
        let screen_width_px = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        Self::build(
            (width, height),
            tex_h,
            to_px,
            screen_width_px,
            screen_width_px,
            outside,
        )
    }

    /// The probe for a picture of the screen whose texture corners are at `corners_px`
    /// (top-left, top-right, bottom-right, bottom-left as a viewer sees the screen) in an image
    /// of `width x height` pixels. Coordinates are pixel edges: `(0, 0)` is the top-left corner
    /// of the top-left pixel, so a screen filling the image has corners `(0, 0)`, `(width, 0)`,
    /// `(width, height)`, `(0, height)`. The texture maps onto the quadrilateral by the
    /// homography of a camera looking at a flat screen. `image_name` names the picture in
    /// errors.
    pub fn from_image_corners(
        image_name: &str,
        (width, height): (usize, usize),
        corners_px: [[f64; 2]; 4],
    ) -> Result<Self, AlignError> {
        let not_visible = |reason: String| AlignError::ScreenNotVisible {
            camera: image_name.to_string(),
            reason,
        };
        let [tl, tr, br, bl] = corners_px;
        let len = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let (w_px, h_px) = (
            0.5 * (len(tl, tr) + len(bl, br)),
            0.5 * (len(tl, bl) + len(tr, br)),
        );
        if !(w_px >= 32.0 && h_px >= 8.0) {
            return Err(not_visible(format!(
                "the screen's corners span {w_px:.1} x {h_px:.1} pixels; the reader needs at                  least 32 x 8"
            )));
        }
        let homography = square_to_quad(corners_px).ok_or_else(|| {
            not_visible(format!(
                "the corners {corners_px:?} do not form a convex quadrilateral"
            ))
        })?;
        let tex_w = SCREEN_TEXTURE_WIDTH;
        let tex_h = ((tex_w as f64 * h_px / w_px).round() as usize).clamp(16, 2048);
        let to_px = |u: f64, v: f64| -> Option<[f64; 2]> {
            let [x, y] = apply_homography(&homography, u / tex_w as f64, v / tex_h as f64)?;
            // Pixel edges to pixel-centre indices.
            Some([x - 0.5, y - 0.5])
        };
        Self::build((width, height), tex_h, to_px, len(tl, tr), w_px, || {
            not_visible("the screen's corners fall outside the image".into())
        })
    }

    /// The probe for a texture of `SCREEN_TEXTURE_WIDTH x tex_h` texels that `to_px` maps to
    /// decoded-image pixel positions (pixel centres at integers), in an image of `size`.
    fn build(
        (width, height): (usize, usize),
        tex_h: usize,
        to_px: impl Fn(f64, f64) -> Option<[f64; 2]>,
        screen_width_px: f64,
        stroke_scale_px: f64,
        outside: impl Fn() -> AlignError,
    ) -> Result<Self, AlignError> {
        let tex_w = SCREEN_TEXTURE_WIDTH;
        let layout = DigitLayout::for_texture(tex_w, tex_h);
        let to_px = |u: f64, v: f64| -> Option<[f32; 2]> {
            let [x, y] = to_px(u, v)?;
            (x >= 0.0
                && y >= 0.0
                && x < width.saturating_sub(1) as f64
                && y < height.saturating_sub(1) as f64)
                .then_some([x as f32, y as f32])
        };
        // Samples on a grid inside the rectangle, away from its anti-aliased edges.
        let samples = |r: [f64; 4], inset: f64, n_long: usize| -> Option<Vec<[f32; 2]>> {
            let (w, h) = (r[2] - r[0], r[3] - r[1]);
            let n_short = if w.min(h) >= 20.0 { 3 } else { 2 };
            let (nx, ny) = if w >= h {
                (n_long, n_short)
            } else {
                (n_short, n_long)
            };
            let mut out = Vec::with_capacity(nx * ny);
            for iy in 0..ny {
                for ix in 0..nx {
                    let fx = inset + (1.0 - 2.0 * inset) * (ix as f64 + 0.5) / nx as f64;
                    let fy = inset + (1.0 - 2.0 * inset) * (iy as f64 + 0.5) / ny as f64;
                    out.push(to_px(r[0] + fx * w, r[1] + fy * h)?);
                }
            }
            Some(out)
        };
        let mut segments = Vec::with_capacity(SEGMENT_COUNT);
        let mut dark = Vec::new();
        let mut bright = Vec::new();
        for i in 0..8 {
            for seg in 0..7 {
                segments.push(
                    samples(rect_f64(layout.segment_rect(i, seg)), 0.3, 4).ok_or_else(&outside)?,
                );
            }
            for r in layout.counter_rects(i) {
                dark.push(samples(rect_f64(r), 0.3, 2).ok_or_else(&outside)?);
            }
        }
        for k in 0..3 {
            for lower in [false, true] {
                bright.push(
                    samples(rect_f64(layout.colon_rect(k, lower)), 0.35, 2).ok_or_else(&outside)?,
                );
            }
        }
        let marker = (0..SUBFRAMES_PER_FRAME as usize)
            .map(|j| samples(rect_f64(layout.marker_rect(j)), 0.25, 4).ok_or_else(&outside))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ScreenProbe {
            segments,
            dark,
            bright,
            marker,
            width,
            height,
            screen_width_px,
            stroke_px: stroke_scale_px * layout.stroke as f64 / tex_w as f64,
        })
    }

    /// Size `(width, height)` of the decoded image the probe expects.
    pub fn image_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Rows `[first, last]` of the decoded image the probe reads.
    pub fn row_span(&self) -> (usize, usize) {
        let all = self
            .segments
            .iter()
            .chain(&self.dark)
            .chain(&self.bright)
            .chain(&self.marker)
            .flatten();
        let (mut lo, mut hi) = (f32::MAX, 0.0f32);
        for p in all {
            lo = lo.min(p[1]);
            hi = hi.max(p[1]);
        }
        (
            lo.floor() as usize,
            (hi.ceil() as usize + 1).min(self.height - 1),
        )
    }

    /// Reads the screen from a luminance image of [`ScreenProbe::image_size`].
    pub fn read(&self, luma: &[u8]) -> ScreenReading {
        if luma.len() < self.width * self.height {
            return ScreenReading::Unreadable {
                reason: "image smaller than expected",
            };
        }
        let sample = |p: &[f32; 2]| -> f32 {
            let (x0, y0) = (p[0].floor(), p[1].floor());
            let (fx, fy) = (p[0] - x0, p[1] - y0);
            let i = y0 as usize * self.width + x0 as usize;
            let (a, b) = (f32::from(luma[i]), f32::from(luma[i + 1]));
            let (c, d) = (
                f32::from(luma[i + self.width]),
                f32::from(luma[i + self.width + 1]),
            );
            (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
        };
        let mean = |ps: &Vec<[f32; 2]>| ps.iter().map(sample).sum::<f32>() / ps.len() as f32;
        let mut darks: Vec<f32> = self.dark.iter().map(mean).collect();
        let mut brights: Vec<f32> = self.bright.iter().map(mean).collect();
        darks.sort_by(f32::total_cmp);
        brights.sort_by(f32::total_cmp);
        let dark = darks[darks.len() / 2];
        let bright = brights[brights.len() / 2];
        let contrast = bright - dark;
        if contrast < 40.0 {
            return ScreenReading::Unreadable {
                reason: "no screen contrast",
            };
        }
        let norm = |v: f32| (v - dark) / contrast;
        // Occlusion: every always-lit dot must be lit and every always-dark counter dark.
        if norm(brights[0]) < 0.7 || norm(darks[darks.len() - 1]) > 0.3 {
            return ScreenReading::Unreadable {
                reason: "screen partly occluded",
            };
        }
        let mut f = [0.0f32; SEGMENT_COUNT];
        for (out, seg) in f.iter_mut().zip(&self.segments) {
            *out = norm(mean(seg));
        }
        if f.iter().any(|v| !(-0.35..=1.35).contains(v)) {
            return ScreenReading::Unreadable {
                reason: "segment brightness out of range",
            };
        }
        let Some(mut d) = decode_segments(&f) else {
            return ScreenReading::Unreadable {
                reason: "segments match no timecode",
            };
        };
        let mut cells = [0.0f64; SUBFRAMES_PER_FRAME as usize];
        for (c, m) in cells.iter_mut().zip(&self.marker) {
            *c = f64::from(norm(mean(m)));
        }
        d.subframe = decode_marker(&cells, d.frame_index as f64 + d.blend);
        ScreenReading::Read(d)
    }
}

/// What the marker showed during an exposure: `count` consecutive sub-frames starting at
/// `first_subframe_index` clearly lit, shown for the fractions `weights[..count]` of the exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubframeReading {
    /// Sub-frames since midnight (wrapped at 24 h) of the first clearly lit value.
    pub first_subframe_index: i64,
    /// Marker cell of that value.
    pub first_cell: usize,
    /// Fractions of the exposure each clearly lit value was shown, in display order.
    pub weights: [f64; SUBFRAMES_PER_FRAME as usize],
    /// Number of clearly lit values.
    pub count: usize,
    /// All eight cells' brightness as fractions of the exposure (sum 1; unlit cells carry
    /// noise around 0, kept unclipped so that estimates stay unbiased).
    pub cells: [f64; SUBFRAMES_PER_FRAME as usize],
}

impl SubframeReading {
    /// Start of the exposure, ns after the first clearly lit value appeared on the screen, for a
    /// screen stepping every `subframe_ns` and an exposure of `exposure_ns`: the least-squares
    /// fit of the eight cells' brightness to the overlaps of the exposure with each value's
    /// display interval. Faint neighbours (values shown for a sliver of the exposure) count with
    /// their measured brightness, not cut off at a threshold.
    pub fn exposure_start_ns(&self, subframe_ns: f64, exposure_ns: f64) -> f64 {
        let n = SUBFRAMES_PER_FRAME;
        let ks: Vec<(i64, usize)> = (-1..=self.count as i64)
            .map(|k| (k, (self.first_cell as i64 + k).rem_euclid(n) as usize))
            .collect();
        let cost = |u: f64| -> f64 {
            let mut model = [0.0f64; SUBFRAMES_PER_FRAME as usize];
            for &(k, cell) in &ks {
                let (a, b) = (k as f64 * subframe_ns, (k + 1) as f64 * subframe_ns);
                let overlap = (b.min(u + exposure_ns) - a.max(u)).max(0.0);
                model[cell] += overlap / exposure_ns;
            }
            model
                .iter()
                .zip(&self.cells)
                .map(|(m, c)| (m - c).powi(2))
                .sum()
        };
        // Coarse scan over every start that keeps the lit values inside the exposure, then a
        // ternary search in the best bracket (the cost is piecewise quadratic and convex there).
        let (lo, hi) = (-exposure_ns, self.count as f64 * subframe_ns);
        let step = subframe_ns / 64.0;
        let mut best = (f64::MAX, lo);
        let mut u = lo;
        while u <= hi {
            let c = cost(u);
            if c < best.0 {
                best = (c, u);
            }
            u += step;
        }
        let (mut a, mut b) = (best.1 - step, best.1 + step);
        for _ in 0..40 {
            let (m1, m2) = (a + (b - a) / 3.0, b - (b - a) / 3.0);
            if cost(m1) <= cost(m2) {
                b = m2;
            } else {
                a = m1;
            }
        }
        0.5 * (a + b)
    }
}

/// The homography taking the unit square's corners `(0,0), (1,0), (1,1), (0,1)` to `q`
/// (Heckbert's square-to-quadrilateral mapping), or `None` when `q` is degenerate or not convex.
fn square_to_quad(q: [[f64; 2]; 4]) -> Option<[f64; 9]> {
    // Convex, consistently oriented: the cross products at the four corners share a sign.
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let c: Vec<f64> = (0..4)
        .map(|i| cross(q[i], q[(i + 1) % 4], q[(i + 3) % 4]))
        .collect();
    if !(c.iter().all(|&v| v > 1e-9) || c.iter().all(|&v| v < -1e-9)) {
        return None;
    }
    let [[x0, y0], [x1, y1], [x2, y2], [x3, y3]] = q;
    let (sx, sy) = (x0 - x1 + x2 - x3, y0 - y1 + y2 - y3);
    let (dx1, dx2, dy1, dy2) = (x1 - x2, x3 - x2, y1 - y2, y3 - y2);
    let den = dx1 * dy2 - dx2 * dy1;
    if den.abs() < 1e-12 {
        return None;
    }
    let g = (sx * dy2 - dx2 * sy) / den;
    let h = (dx1 * sy - sx * dy1) / den;
    Some([
        x1 - x0 + g * x1,
        x3 - x0 + h * x3,
        x0,
        y1 - y0 + g * y1,
        y3 - y0 + h * y3,
        y0,
        g,
        h,
        1.0,
    ])
}

/// The image point of unit-square point `(u, v)` under `m`.
fn apply_homography(m: &[f64; 9], u: f64, v: f64) -> Option<[f64; 2]> {
    let w = m[6] * u + m[7] * v + m[8];
    (w.abs() > 1e-12).then(|| {
        [
            (m[0] * u + m[1] * v + m[2]) / w,
            (m[3] * u + m[4] * v + m[5]) / w,
        ]
    })
}

/// The marker index (since midnight, wrapped at 24 h) of the first clearly lit value of a
/// reading at `rate` Hz: the index with the reading's first cell whose run of values, with their
/// weights, predicts the digits' reading (frame plus blend) best. At 240 Hz the eight cells are
/// one timecode frame's eighths and the reader's own index is taken.
pub fn marker_index(sf: &SubframeReading, decoded: &DecodedTimecode, rate: u32) -> i64 {
    if rate == sync_screen::DEFAULT_MARKER_RATE_HZ {
        return sf.first_subframe_index;
    }
    let cells = i64::from(sync_screen::MARKER_CELLS);
    let digits = decoded.frame_index as f64 + decoded.blend;
    let per_frame = f64::from(rate) / SCREEN_FPS as f64;
    // Frame shown with value g: that of its middle.
    let frame_of = |g: i64| ((g as f64 + 0.5) / per_frame).floor();
    let centre = (digits * per_frame).round() as i64;
    let base = centre - (centre - sf.first_cell as i64).rem_euclid(cells);
    let mut best = (f64::MAX, base);
    for j in -3..=3 {
        let g = base + j * cells;
        let f0 = frame_of(g);
        let predicted = f0
            + (0..sf.count)
                .map(|i| sf.weights[i] * (frame_of(g + i as i64) - f0))
                .sum::<f64>();
        let err = (predicted - digits).abs();
        if err < best.0 {
            best = (err, g);
        }
    }
    best.1.rem_euclid(86_400 * i64::from(rate))
}

/// A marker cell darker than this (of the lit-dark contrast) counts as unlit.
const MARKER_LIT: f64 = 0.04;

/// Decodes the marker cells (normalised brightness, 0 dark, 1 lit) given the digits' reading
/// `digits_value` (frame number plus blend): the lit cells must be one cyclic run whose
/// brightness adds to one lit cell. `None` when they are not (occluded, glare, misread).
pub fn decode_marker(cells: &[f64; 8], digits_value: f64) -> Option<SubframeReading> {
    let n = cells.len();
    if cells.iter().any(|c| !(-0.2..=1.2).contains(c)) {
        return None;
    }
    let lit: Vec<bool> = cells.iter().map(|&c| c > MARKER_LIT).collect();
    let count = lit.iter().filter(|l| **l).count();
    // At least one lit cell, and room for two unlit neighbours and a dark reference.
    if count == 0 || count + 3 > n {
        return None;
    }
    // First lit cell after an unlit one: the run's start; the lit cells must be that one run.
    let start = (0..n).find(|&j| lit[j] && !lit[(j + n - 1) % n])?;
    if (0..count).any(|i| !lit[(start + i) % n]) {
        return None;
    }
    // The marker's own dark level: the cells away from the run (not its neighbours, which may
    // hold a sliver of exposure) were dark all through the exposure.
    let far: Vec<f64> = (count + 1..n - 1).map(|i| cells[(start + i) % n]).collect();
    let dark = far.iter().sum::<f64>() / far.len() as f64;
    let cells = cells.map(|c| c - dark);
    // All eight cells: unlit ones add their noise (zero on average) to the lit cell's level.
    let total: f64 = cells.iter().sum();
    if !(0.75..=1.25).contains(&total) {
        return None;
    }
    let normalised = cells.map(|c| c / total);
    let mut weights = [0.0; 8];
    for (i, w) in weights.iter_mut().take(count).enumerate() {
        *w = normalised[(start + i) % n];
    }
    // The part after a wrap (cell 7 -> 0) belongs to the next timecode frame: the digits' blend
    // should be that part's weight; the first value's frame is the digits' value minus it.
    let after_wrap: f64 = (0..count)
        .filter(|&i| start + i >= n)
        .map(|i| weights[i])
        .sum();
    let frame = (digits_value - after_wrap).round() as i64;
    Some(SubframeReading {
        first_subframe_index: (frame * SUBFRAMES_PER_FRAME + start as i64)
            .rem_euclid(SUBFRAMES_PER_DAY),
        first_cell: start,
        weights,
        count,
        cells: normalised,
    })
}

/// What one frame shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScreenReading {
    /// A decoded value.
    Read(DecodedTimecode),
    /// Nothing trustworthy.
    Unreadable {
        /// Why.
        reason: &'static str,
    },
}

/// A decoded screen value: the exposure showed `frame_index` for a fraction `1 - blend` and
/// `frame_index + 1` for `blend`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodedTimecode {
    /// Timecode frames since midnight (wrapped at 24 h) of the earlier value.
    pub frame_index: i64,
    /// Fraction of the exposure that showed the next value, 0..=1.
    pub blend: f64,
    /// RMS of the segment residual, in units of the lit-dark contrast.
    pub residual_rms: f64,
    /// Confidence 0..=1 from the residual and the margin to the next-best reading.
    pub confidence: f64,
    /// The sub-frame marker's reading, when it is consistent.
    pub subframe: Option<SubframeReading>,
}

/// Largest segment residual RMS accepted as a reading.
const MAX_RESIDUAL_RMS: f64 = 0.12;

/// Decodes normalised segment brightnesses (0 dark, 1 lit) into a timecode and blend fraction.
pub fn decode_segments(f: &[f32; SEGMENT_COUNT]) -> Option<DecodedTimecode> {
    // Tentative digits: nearest pure digit per position.
    let mut digits = [0i64; 8];
    for (i, out) in digits.iter_mut().enumerate() {
        let mut best = (f32::MAX, 0);
        for (d, bits) in SEGMENTS.iter().enumerate() {
            let e: f32 = (0..7)
                .map(|s| {
                    let lit = if bits & (1 << s) != 0 { 1.0 } else { 0.0 };
                    (f[i * 7 + s] - lit).powi(2)
                })
                .sum();
            if e < best.0 {
                best = (e, d as i64);
            }
        }
        *out = best.1;
    }
    let h = (digits[0] * 10 + digits[1]).min(23);
    let m = (digits[2] * 10 + digits[3]).min(59);
    let s = (digits[4] * 10 + digits[5]).min(59);
    let ff = (digits[6] * 10 + digits[7]).min(29);
    let mut bases: Vec<i64> = (-2..=2).map(|k| frame_index_of(h, m, s, ff) + k).collect();
    // Carries blend several digits at once; try the second and minute boundaries nearby.
    for d in [-10, -9, -1, 0, 1, 9, 10] {
        let sec = frame_index_of(h, m, s, 0) + d * SCREEN_FPS;
        let min = frame_index_of(h, m, 0, 0) + d * 60 * SCREEN_FPS;
        bases.extend([sec - 1, min - 1]);
    }
    bases.sort_unstable();
    bases.dedup();
    let mut scored: Vec<(f64, i64, f64)> = bases
        .into_iter()
        .map(|a| {
            let pa = segment_pattern(a);
            let pb = segment_pattern(a + 1);
            let (mut rd, mut dd) = (0.0f64, 0.0f64);
            for i in 0..SEGMENT_COUNT {
                let delta = f64::from(pb[i] - pa[i]);
                rd += f64::from(f[i] - pa[i]) * delta;
                dd += delta * delta;
            }
            let w = if dd > 0.0 {
                (rd / dd).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let e: f64 = (0..SEGMENT_COUNT)
                .map(|i| {
                    let model = f64::from(pa[i]) + w * f64::from(pb[i] - pa[i]);
                    (f64::from(f[i]) - model).powi(2)
                })
                .sum();
            ((e / SEGMENT_COUNT as f64).sqrt(), a, w)
        })
        .collect();
    scored.sort_by(|x, y| x.0.total_cmp(&y.0));
    let (rms, a, mut w) = scored[0];
    // Refine the blend with the frame's own levels: segments lit (or dark) in both values say
    // what fully lit and fully dark read in this image, which absorbs blur and glare.
    let (pa, pb) = (segment_pattern(a), segment_pattern(a + 1));
    let level = |lit: f32| {
        let v: Vec<f64> = (0..SEGMENT_COUNT)
            .filter(|&i| pa[i] == lit && pb[i] == lit)
            .map(|i| f64::from(f[i]))
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    if let (Some(l0), Some(l1)) = (level(0.0), level(1.0))
        && l1 - l0 > 0.5
    {
        let (mut rd, mut dd) = (0.0f64, 0.0f64);
        for i in 0..SEGMENT_COUNT {
            let delta = f64::from(pb[i] - pa[i]);
            if delta != 0.0 {
                let fi = (f64::from(f[i]) - l0) / (l1 - l0);
                rd += (fi - f64::from(pa[i])) * delta;
                dd += delta * delta;
            }
        }
        if dd > 0.0 {
            // Unclamped (within noise) so that blends near an edge are not biased inward.
            w = (rd / dd).clamp(-0.1, 1.1);
        }
    }
    // A blend counts only where the changing segments deviate from both pure values by well
    // over the noise; otherwise the frame showed one value (which of the two, by the nearer).
    let changing = (0..SEGMENT_COUNT).filter(|&i| pa[i] != pb[i]).count() as f64;
    let noise = rms.max(0.015);
    let (a, w) = if w.min(1.0 - w) * changing.sqrt() < 4.0 * noise {
        if w >= 0.5 { (a + 1, 0.0) } else { (a, 0.0) }
    } else {
        (a, w)
    };
    if rms > MAX_RESIDUAL_RMS {
        return None;
    }
    let value = a as f64 + w;
    let runner_up = scored
        .iter()
        .find(|c| (c.1 as f64 + c.2 - value).abs() > 0.5)
        .map_or(1.0, |c| c.0);
    let margin = runner_up - rms;
    if margin < 0.03 {
        return None;
    }
    let confidence = ((1.0 - rms / MAX_RESIDUAL_RMS) * (margin / 0.15).min(1.0)).clamp(0.0, 1.0);
    Some(DecodedTimecode {
        frame_index: a.rem_euclid(FRAMES_PER_DAY),
        blend: w,
        residual_rms: rms,
        confidence,
        subframe: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blend(a: i64, w: f32) -> [f32; SEGMENT_COUNT] {
        let (pa, pb) = (segment_pattern(a), segment_pattern(a + 1));
        let mut f = [0.0; SEGMENT_COUNT];
        for i in 0..SEGMENT_COUNT {
            f[i] = pa[i] * (1.0 - w) + pb[i] * w;
        }
        f
    }

    #[test]
    fn decodes_pure_and_blended_values_across_carries() {
        for (tc, w) in [
            (frame_index_of(13, 7, 9, 15), 0.0),
            (frame_index_of(13, 7, 9, 15), 0.37),
            (frame_index_of(0, 0, 9, 29), 0.5),
            (frame_index_of(10, 59, 59, 29), 0.45),
            (frame_index_of(23, 59, 59, 29), 0.8),
        ] {
            let d = decode_segments(&blend(tc, w)).expect("decodes");
            let got = d.frame_index as f64 + d.blend;
            let want = tc as f64 + f64::from(w);
            assert!(
                (got - want).abs() < 1e-4 || (got - want - FRAMES_PER_DAY as f64).abs() < 1e-4,
                "{} blend {w}: got {} blend {}",
                screen_timecode(tc),
                screen_timecode(d.frame_index),
                d.blend
            );
        }
    }

    #[test]
    fn the_marker_gives_the_sub_frame_across_a_timecode_change_and_rejects_what_no_exposure_shows()
    {
        let tc = frame_index_of(10, 20, 30, 29);
        // Cells 6, 7 of frame ..:29, then cell 0 of the next frame (digits blended by 0.3).
        let mut cells = [0.0; 8];
        (cells[6], cells[7], cells[0]) = (0.2, 0.5, 0.3);
        let sf = decode_marker(&cells, tc as f64 + 0.3).expect("decodes");
        assert_eq!(sf.first_subframe_index, tc * 8 + 6);
        assert_eq!((sf.count, sf.first_cell), (3, 6));
        assert_eq!(&sf.weights[..3], &[0.2, 0.5, 0.3]);
        // An 8 ms exposure: the value between the two changes shows for 1/240 s, 0.5208 of it;
        // the exposure started 0.2 x 8 ms before the first change.
        let p = 1e9 / 240.0;
        let mut cells = [0.0; 8];
        (cells[6], cells[7], cells[0]) = (0.2, p / 8e6, 0.8 - p / 8e6);
        let sf = decode_marker(&cells, tc as f64 + 0.3).expect("decodes");
        let u = sf.exposure_start_ns(p, 8e6);
        assert!((u - (p - 0.2 * 8e6)).abs() < 1_000.0, "{u}");
        // No wrap: the digits' frame itself.
        let mut cells = [0.0; 8];
        (cells[2], cells[3]) = (0.6, 0.4);
        let sf = decode_marker(&cells, tc as f64).unwrap();
        assert_eq!(sf.first_subframe_index, tc * 8 + 2);
        // Two separate runs, a dark marker, too much light: not a marker reading.
        let mut split = [0.0; 8];
        (split[1], split[4]) = (0.5, 0.5);
        assert!(decode_marker(&split, tc as f64).is_none());
        assert!(decode_marker(&[0.0; 8], tc as f64).is_none());
        assert!(decode_marker(&[0.3; 8], tc as f64).is_none());
    }

    /// A picture `w x h` of the screen showing `value` in the quadrilateral `q` (each pixel
    /// takes the texel its centre maps to, through the inverse homography).
    fn picture(value: &sync_screen::ShownValue, q: [[f64; 2]; 4], w: usize, h: usize) -> Vec<u8> {
        let tex_h = 216;
        let mut tex = vec![0u8; SCREEN_TEXTURE_WIDTH * tex_h];
        sync_screen::draw_luma(&mut tex, SCREEN_TEXTURE_WIDTH, tex_h, value);
        let m = square_to_quad(q).expect("convex");
        // Inverse of the 3x3 matrix by its adjugate.
        let [a, b, c, d, e, f, g, hh, i] = m;
        let inv = [
            e * i - f * hh,
            c * hh - b * i,
            b * f - c * e,
            f * g - d * i,
            a * i - c * g,
            c * d - a * f,
            d * hh - e * g,
            b * g - a * hh,
            a * e - b * d,
        ];
        let mut img = vec![40u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let Some([u, v]) = apply_homography(&inv, x as f64 + 0.5, y as f64 + 0.5) else {
                    continue;
                };
                if (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v) {
                    let (tx, ty) = (
                        (u * SCREEN_TEXTURE_WIDTH as f64) as usize,
                        (v * tex_h as f64) as usize,
                    );
                    img[y * w + x] = 20 + tex[ty * SCREEN_TEXTURE_WIDTH + tx] / 4 * 3;
                }
            }
        }
        img
    }

    #[test]
    fn a_picture_of_the_screen_at_image_corners_reads_back_its_value_at_any_marker_rate() {
        let quads = [
            [[0.0, 0.0], [960.0, 0.0], [960.0, 540.0], [0.0, 540.0]],
            // Seen at an angle: the right edge nearer, the whole slightly rotated.
            [[80.0, 60.0], [880.0, 20.0], [900.0, 520.0], [70.0, 470.0]],
        ];
        for q in quads {
            for rate in [60u32, 144, 240] {
                for t in [
                    36_000_123_456_789i64,
                    45_296_987_654_321,
                    86_399_990_000_000,
                ] {
                    let v = sync_screen::ShownValue::at(t, rate);
                    let img = picture(&v, q, 960, 540);
                    let probe =
                        ScreenProbe::from_image_corners("test.png", (960, 540), q).expect("probe");
                    let ScreenReading::Read(d) = probe.read(&img) else {
                        panic!("{q:?} {rate} Hz: unreadable");
                    };
                    assert_eq!(d.frame_index, v.frame_index, "{q:?} {rate} Hz t {t}");
                    let sf = d.subframe.expect("marker");
                    assert_eq!((sf.first_cell, sf.count), (v.marker_cell(), 1));
                    assert_eq!(
                        marker_index(&sf, &d, rate),
                        v.marker_index,
                        "{q:?} {rate} Hz t {t}"
                    );
                    if rate == 240 {
                        assert_eq!(sf.first_subframe_index, v.marker_index);
                    }
                }
            }
        }
        // Corners outside the image, or not a convex quadrilateral: errors naming the picture.
        let err = ScreenProbe::from_image_corners(
            "a.png",
            (100, 100),
            [[0.0, 0.0], [200.0, 0.0], [200.0, 100.0], [0.0, 100.0]],
        )
        .unwrap_err();
        assert!(err.to_string().contains("a.png"), "{err}");
        let err = ScreenProbe::from_image_corners(
            "b.png",
            (100, 100),
            [[0.0, 0.0], [100.0, 100.0], [100.0, 0.0], [0.0, 100.0]],
        )
        .unwrap_err();
        assert!(err.to_string().contains("convex"), "{err}");
    }

    #[test]
    fn rejects_segments_that_match_no_timecode() {
        let mut f = segment_pattern(frame_index_of(1, 2, 3, 4));
        // Light every segment of the frame digits half-way: not a blend of neighbours.
        for v in &mut f[42..] {
            *v = 0.5;
        }
        assert!(decode_segments(&f).is_none());
        assert!(decode_segments(&[0.5; SEGMENT_COUNT]).is_none());
    }

    #[test]
    fn digits_and_format_wrap_at_midnight() {
        assert_eq!(screen_timecode(-1).to_string(), "23:59:59:29");
        assert_eq!(
            screen_timecode(frame_index_of(12, 34, 56, 7)).to_string(),
            "12:34:56:07"
        );
    }
}
