//! The window's pixels: the screen texture (drawn by
//! [`flexrec_schemas::sync_screen::draw_luma`]) scaled into its region, white on black, and the
//! status strip along the bottom of the window, outside that region.

use flexrec_schemas::sync_screen::{self, ShownValue};

/// Longest status line, characters.
const STATUS_LINE_CHARS: usize = 100;
/// Status strip padding between its lines of text, in glyph pixels.
const STRIP_PAD: usize = 3;
/// Lines of text in the status strip.
pub const STATUS_LINES: usize = 2;
/// Colour of the status text (`0x00RRGGBB`): grey, so that it never reads as a lit segment.
const STATUS_RGB: u32 = 0x00a0_a0a0;

/// Where the screen texture goes in a window, and the status strip under it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScreenRegion {
    /// Window size, pixels.
    pub window: (usize, usize),
    /// Texture size, texels (width [`sync_screen::TEXTURE_WIDTH`], height from the region's
    /// aspect).
    pub texture: (usize, usize),
    /// The texture's rectangle in the window `(x0, y0, width, height)`, pixels.
    pub rect: (usize, usize, usize, usize),
    /// Top row of the status strip.
    pub strip_top: usize,
    /// Glyph scale of the status text (8 x scale pixels per glyph).
    pub glyph_scale: usize,
}

impl ScreenRegion {
    /// The layout for a window of `width x height` pixels: the status strip along the bottom,
    /// the texture as large as fits above it at one scale for both axes, centred.
    pub fn for_window(width: usize, height: usize) -> Self {
        // Large enough to read across a room, small enough that a status line (up to
        // STATUS_LINE_CHARS glyphs) fits the width.
        let glyph_scale = (height / 360).min(width / (8 * STATUS_LINE_CHARS)).max(1);
        let strip_h = (STATUS_LINES * 8 + (STATUS_LINES + 1) * STRIP_PAD) * glyph_scale;
        let avail_h = height.saturating_sub(strip_h).max(1);
        let width = width.max(1);
        let tex_w = sync_screen::TEXTURE_WIDTH;
        let tex_h = ((tex_w as f64 * avail_h as f64 / width as f64).round() as usize).max(16);
        let scale = (width as f64 / tex_w as f64).min(avail_h as f64 / tex_h as f64);
        let (rw, rh) = (
            ((tex_w as f64 * scale).round() as usize).clamp(1, width),
            ((tex_h as f64 * scale).round() as usize).clamp(1, avail_h),
        );
        ScreenRegion {
            window: (width, height),
            texture: (tex_w, tex_h),
            rect: ((width - rw) / 2, (avail_h - rh) / 2, rw, rh),
            strip_top: avail_h,
            glyph_scale,
        }
    }

    /// The region's corners in window pixels (top-left, top-right, bottom-right, bottom-left;
    /// pixel edges, so a full-window region is `0,0,W,0,W,H,0,H`), as `flexrec align
    /// --read-image --corners` takes them for a screenshot of the window.
    pub fn corners_arg(&self) -> String {
        let (x0, y0, w, h) = self.rect;
        let (x1, y1) = (x0 + w, y0 + h);
        format!("{x0},{y0},{x1},{y0},{x1},{y1},{x0},{y1}")
    }
}

/// Composes window frames: keeps the texture and the texel-per-pixel column map of one window
/// size.
#[derive(Debug, Clone)]
pub struct Renderer {
    region: ScreenRegion,
    texels: Vec<u8>,
    column_texel: Vec<usize>,
}

impl Renderer {
    /// A renderer for `region`.
    pub fn new(region: ScreenRegion) -> Self {
        let (tw, th) = region.texture;
        let (_, _, rw, _) = region.rect;
        Renderer {
            region,
            texels: vec![0; tw * th],
            column_texel: (0..rw).map(|x| (x * tw / rw).min(tw - 1)).collect(),
        }
    }

    /// The layout it draws.
    pub fn region(&self) -> &ScreenRegion {
        &self.region
    }

    /// Draws one frame into `pixels` (`0x00RRGGBB`, the window's size, row-major): the screen
    /// showing `value` (black when `None`: no LTC yet) and the lines of `status` in the strip.
    pub fn draw(&mut self, pixels: &mut [u32], value: Option<&ShownValue>, status: &str) {
        let r = self.region;
        let (ww, wh) = r.window;
        debug_assert!(pixels.len() >= ww * wh);
        pixels[..ww * wh].fill(0);
        let (tw, th) = r.texture;
        match value {
            Some(v) => sync_screen::draw_luma(&mut self.texels, tw, th, v),
            None => self.texels.fill(0),
        }
        let (x0, y0, rw, rh) = r.rect;
        let mut last_texel_row = usize::MAX;
        for y in 0..rh {
            let ty = (y * th / rh).min(th - 1);
            let row_start = (y0 + y) * ww + x0;
            if ty == last_texel_row {
                // Same texel row as the window row above: copy it.
                pixels.copy_within(row_start - ww..row_start - ww + rw, row_start);
                continue;
            }
            last_texel_row = ty;
            let texel_row = &self.texels[ty * tw..(ty + 1) * tw];
            for (p, &tx) in pixels[row_start..row_start + rw]
                .iter_mut()
                .zip(&self.column_texel)
            {
                let l = u32::from(texel_row[tx]);
                *p = (l << 16) | (l << 8) | l;
            }
        }
        for (i, line) in status.lines().take(STATUS_LINES).enumerate() {
            let top = r.strip_top + (STRIP_PAD + i * (8 + STRIP_PAD)) * r.glyph_scale;
            draw_text(
                pixels,
                ww,
                wh,
                (4 * r.glyph_scale, top),
                r.glyph_scale,
                line,
            );
        }
    }
}

/// Draws `text` (ASCII; other characters as `?`) with 8x8 glyphs scaled by `scale`, its
/// top-left at `at`, clipped to the `width x height` frame.
fn draw_text(
    pixels: &mut [u32],
    width: usize,
    height: usize,
    at: (usize, usize),
    scale: usize,
    text: &str,
) {
    for (i, ch) in text.chars().enumerate() {
        let code = if ch.is_ascii() {
            ch as usize
        } else {
            '?' as usize
        };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        let gx = at.0 + i * 8 * scale;
        if gx + 8 * scale > width {
            break;
        }
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    let y = at.1 + row * scale + dy;
                    if y >= height {
                        continue;
                    }
                    let x = gx + col * scale;
                    pixels[y * width + x..y * width + x + scale].fill(STATUS_RGB);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flexrec_schemas::sync_screen::DigitLayout;

    #[test]
    fn the_texture_fills_the_region_above_the_strip_and_is_drawn_at_its_scale() {
        let r = ScreenRegion::for_window(1280, 720);
        assert_eq!((r.strip_top, r.glyph_scale), (720 - 25, 1));
        assert_eq!(r.texture, (384, 209));
        let (x0, y0, w, h) = r.rect;
        assert!(y0 + h <= r.strip_top && x0 + w <= 1280, "{r:?}");
        // Within the rounding of the texture to whole texels (a texel is 3.3 pixels here).
        assert!(w + 4 >= 1280 && h + 4 >= r.strip_top, "{r:?}");
        let mut renderer = Renderer::new(r);
        let mut px = vec![0u32; 1280 * 720];
        let v = ShownValue::at(
            ((12 * 60 + 34) * 60 + 56) * 1_000_000_000 + 500_000_000,
            240,
        );
        renderer.draw(&mut px, Some(&v), "status\nsecond line");
        // The lit marker cell's centre is white in the window, an unlit one black.
        let l = DigitLayout::for_texture(384, 209);
        let centre = |(a, b, c, d): (usize, usize, usize, usize)| {
            let (tx, ty) = ((a + c) as f64 / 2.0, (b + d) as f64 / 2.0);
            let x = x0 + (tx * w as f64 / 384.0) as usize;
            let y = y0 + (ty * h as f64 / 201.0) as usize;
            px[y * 1280 + x]
        };
        assert_eq!(centre(l.marker_rect(v.marker_cell())), 0x00ff_ffff);
        assert_eq!(centre(l.marker_rect((v.marker_cell() + 4) % 8)), 0);
        // The status text is in the strip only.
        let strip_lit = px[r.strip_top * 1280..]
            .iter()
            .filter(|&&p| p == STATUS_RGB)
            .count();
        assert!(strip_lit > 50, "{strip_lit}");
        assert!(!px[..r.strip_top * 1280].contains(&STATUS_RGB));
        assert_eq!(
            r.corners_arg(),
            format!(
                "{x0},{y0},{},{y0},{},{},{x0},{}",
                x0 + w,
                x0 + w,
                y0 + h,
                y0 + h
            )
        );
    }
}
