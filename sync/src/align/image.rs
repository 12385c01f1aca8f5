//! Reading the sync screen off one picture (a photo of the lab's monitor or a screenshot of
//! `flexrec screen`): what `flexrec align --read-image` prints, so that a lab can check the
//! screen's placement and the reader before a session.

use std::path::{Path, PathBuf};

use flexrec_schemas::sync_screen::{self, marker_start_ns};
use serde::Serialize;

use super::AlignError;
use super::screen::{ScreenProbe, ScreenReading, marker_index, screen_timecode};

/// What the screen reader saw in one picture.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageReading {
    /// The picture.
    pub image: PathBuf,
    /// Its size, pixels.
    pub width: usize,
    /// Its height, pixels.
    pub height: usize,
    /// The screen's corners used (top-left, top-right, bottom-right, bottom-left), pixel edges.
    pub corners_px: [[f64; 2]; 4],
    /// The timecode shown (`HH:MM:SS:FF`, 30 fps non-drop) of the earlier value.
    pub timecode: String,
    /// Its frame number since midnight.
    pub frame_index: i64,
    /// Fraction of the exposure that showed the next timecode (0 for one value).
    pub blend: f64,
    /// The reader's confidence in the digits, 0..=1.
    pub confidence: f64,
    /// RMS of the segment residual, in units of the lit-dark contrast.
    pub residual_rms: f64,
    /// The marker's reading, when it is consistent with the digits.
    pub marker: Option<MarkerReading>,
    /// LTC window the picture shows, ns since midnight `[start, end)`: the first value's
    /// timecode frame intersected with its marker value's interval (the frame alone without a
    /// marker reading).
    pub ltc_window_ns: [i64; 2],
}

/// The marker's part of a reading.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MarkerReading {
    /// The marker rate the index is counted at, Hz.
    pub rate_hz: u32,
    /// The first clearly lit cell.
    pub first_cell: usize,
    /// Its marker index since midnight at `rate_hz`.
    pub first_marker_index: i64,
    /// LTC start of that value, ns since midnight.
    pub first_marker_start_ns: i64,
    /// Values lit during the exposure (1 for a screenshot).
    pub count: usize,
    /// Fractions of the exposure each lit value was shown (the marker phase), display order.
    pub weights: Vec<f64>,
    /// All eight cells' brightness as fractions of the exposure.
    pub cells: [f64; 8],
}

/// A picture as luminance.
#[derive(Debug, Clone, PartialEq)]
pub struct LumaImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Row-major luminance (Rec. 601 weights of the colour channels).
    pub luma: Vec<u8>,
}

fn image_err(path: &Path, reason: impl Into<String>) -> AlignError {
    AlignError::Image {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Loads a PNG or JPEG (by its content, whatever its name) as luminance.
pub fn load_luma(path: &Path) -> Result<LumaImage, AlignError> {
    let bytes = std::fs::read(path).map_err(|e| image_err(path, format!("cannot read: {e}")))?;
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        decode_png(path, &bytes)
    } else if bytes.starts_with(&[0xff, 0xd8, 0xff]) {
        decode_jpeg(path, &bytes)
    } else {
        Err(image_err(
            path,
            format!(
                "not a PNG or JPEG image ({} bytes, starting {:02x?})",
                bytes.len(),
                &bytes[..bytes.len().min(8)]
            ),
        ))
    }
}

fn decode_png(path: &Path, bytes: &[u8]) -> Result<LumaImage, AlignError> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| image_err(path, format!("PNG: {e}")))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| image_err(path, "PNG: image too large"))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| image_err(path, format!("PNG: {e}")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = info.color_type.samples();
    let mut luma = Vec::with_capacity(w * h);
    for row in buf[..info.buffer_size()].chunks_exact(info.line_size) {
        for px in row[..w * channels].chunks_exact(channels) {
            luma.push(match channels {
                1 | 2 => px[0],
                _ => rec601(px[0], px[1], px[2]),
            });
        }
    }
    Ok(LumaImage {
        width: w,
        height: h,
        luma,
    })
}

fn rec601(r: u8, g: u8, b: u8) -> u8 {
    ((299 * u32::from(r) + 587 * u32::from(g) + 114 * u32::from(b) + 500) / 1000) as u8
}

fn decode_jpeg(path: &Path, bytes: &[u8]) -> Result<LumaImage, AlignError> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(bytes), opts);
    let luma = dec
        .decode()
        .map_err(|e| image_err(path, format!("JPEG: {e}")))?;
    let info = dec
        .info()
        .ok_or_else(|| image_err(path, "JPEG: no image header"))?;
    let (w, h) = (usize::from(info.width), usize::from(info.height));
    if luma.len() < w * h {
        return Err(image_err(
            path,
            format!("JPEG: decoder gave {} bytes for {w}x{h}", luma.len()),
        ));
    }
    Ok(LumaImage {
        width: w,
        height: h,
        luma,
    })
}

/// Reads the screen off the picture at `path`: its texture at `corners_px` (pixel edges; by
/// default the whole picture), the marker counted at `marker_rate_hz`. Errors name the file:
/// unreadable, not an image, corners outside it, no screen found.
pub fn read_image(
    path: &Path,
    corners_px: Option<[[f64; 2]; 4]>,
    marker_rate_hz: u32,
) -> Result<ImageReading, AlignError> {
    if !sync_screen::MARKER_RATE_RANGE_HZ.contains(&marker_rate_hz) {
        return Err(image_err(
            path,
            format!(
                "marker rate {marker_rate_hz} Hz is outside {}..={} Hz",
                sync_screen::MARKER_RATE_RANGE_HZ.start(),
                sync_screen::MARKER_RATE_RANGE_HZ.end()
            ),
        ));
    }
    let img = load_luma(path)?;
    let (w, h) = (img.width as f64, img.height as f64);
    let corners = corners_px.unwrap_or([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]);
    let name = path.display().to_string();
    let probe = ScreenProbe::from_image_corners(&name, (img.width, img.height), corners)?;
    let d = match probe.read(&img.luma) {
        ScreenReading::Read(d) => d,
        ScreenReading::Unreadable { reason } => {
            return Err(image_err(
                path,
                format!(
                    "no sync screen found at corners {}: {reason}{}",
                    corners_text(&corners),
                    if corners_px.is_none() {
                        " (the screen must fill the picture unless --corners says where it is; \
                         `flexrec screen` prints the corners of its screen region)"
                    } else {
                        ""
                    }
                ),
            ));
        }
    };
    let frame_ns = |f: i64| f * 1_000_000_000 / i64::from(sync_screen::TIMECODE_FPS);
    let mut window = [frame_ns(d.frame_index), frame_ns(d.frame_index + 1)];
    let marker = d.subframe.map(|sf| {
        let m = marker_index(&sf, &d, marker_rate_hz);
        let start = marker_start_ns(m, marker_rate_hz);
        let end = marker_start_ns(m + 1, marker_rate_hz);
        window = [window[0].max(start), window[1].min(end)];
        if window[0] >= window[1] {
            // The marker value falls outside the digits' frame (a misread): keep the marker's.
            window = [start, end];
        }
        MarkerReading {
            rate_hz: marker_rate_hz,
            first_cell: sf.first_cell,
            first_marker_index: m,
            first_marker_start_ns: start,
            count: sf.count,
            weights: sf.weights[..sf.count].to_vec(),
            cells: sf.cells,
        }
    });
    Ok(ImageReading {
        image: path.to_path_buf(),
        width: img.width,
        height: img.height,
        corners_px: corners,
        timecode: screen_timecode(d.frame_index).to_string(),
        frame_index: d.frame_index,
        blend: d.blend,
        confidence: d.confidence,
        residual_rms: d.residual_rms,
        marker,
        ltc_window_ns: window,
    })
}

/// Corners as `--corners` takes them.
pub fn corners_text(c: &[[f64; 2]; 4]) -> String {
    c.iter()
        .map(|p| format!("{},{}", p[0], p[1]))
        .collect::<Vec<_>>()
        .join(",")
}
