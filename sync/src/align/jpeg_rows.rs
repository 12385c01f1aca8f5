//! Decoding only some rows of a JPEG: a baseline JPEG whose restart markers fall at the end of
//! every row of MCUs (as hardware MJPEG encoders write them) is cut into a smaller, valid JPEG
//! holding just the MCU rows wanted, by copying its headers with the height patched and the
//! entropy-coded segments of those rows with their restart markers renumbered. No pixel is
//! decoded to do it; the result is decoded by the regular decoder.
//!
//! Hand-written because no maintained Rust JPEG decoder offers region decoding; the work is
//! marker parsing only (a few hundred bytes of headers and a byte scan for restart markers).

/// A JPEG reduced to a band of rows.
#[derive(Debug, Clone, PartialEq)]
pub struct JpegBand {
    /// The band as a complete JPEG file.
    pub jpeg: Vec<u8>,
    /// First image row of the band.
    pub first_row: usize,
    /// Rows in the band.
    pub rows: usize,
    /// Full image width, pixels.
    pub width: usize,
    /// Full image height, pixels.
    pub height: usize,
}

/// Where the parts of a baseline JPEG are.
struct Layout {
    width: usize,
    height: usize,
    /// Offset of the frame header's 16-bit height.
    height_at: usize,
    mcu_w: usize,
    mcu_h: usize,
    restart_interval: usize,
    /// Offset of the first entropy-coded byte.
    scan_start: usize,
}

fn be16(b: &[u8], at: usize) -> Option<usize> {
    Some(usize::from(u16::from_be_bytes([
        *b.get(at)?,
        *b.get(at + 1)?,
    ])))
}

fn parse(jpeg: &[u8]) -> Option<Layout> {
    if jpeg.get(..2)? != [0xFF, 0xD8] {
        return None;
    }
    let mut pos = 2;
    let (mut frame, mut restart_interval) = (None, 0usize);
    loop {
        if *jpeg.get(pos)? != 0xFF {
            return None;
        }
        let marker = *jpeg.get(pos + 1)?;
        if marker == 0xFF {
            pos += 1;
            continue;
        }
        let len = be16(jpeg, pos + 2)?;
        let body = pos + 4;
        match marker {
            // Baseline or extended sequential Huffman frame.
            0xC0 | 0xC1 => {
                let height = be16(jpeg, body + 1)?;
                let width = be16(jpeg, body + 3)?;
                let n = usize::from(*jpeg.get(body + 5)?);
                let (mut hmax, mut vmax) = (1usize, 1usize);
                for c in 0..n {
                    let hv = *jpeg.get(body + 6 + 3 * c + 1)?;
                    hmax = hmax.max(usize::from(hv >> 4));
                    vmax = vmax.max(usize::from(hv & 0x0F));
                }
                frame = Some((width, height, body + 1, 8 * hmax, 8 * vmax));
            }
            // Progressive, lossless, arithmetic: not handled.
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => return None,
            0xDD => restart_interval = be16(jpeg, body)?,
            0xDA => {
                let (width, height, height_at, mcu_w, mcu_h) = frame?;
                return Some(Layout {
                    width,
                    height,
                    height_at,
                    mcu_w,
                    mcu_h,
                    restart_interval,
                    scan_start: pos + 2 + len,
                });
            }
            _ => {}
        }
        pos += 2 + len;
    }
}

/// The JPEG cut down to the rows `first_row..=last_row` (widened to whole MCU rows), or `None`
/// when the file is not a baseline JPEG with a restart marker at the end of every MCU row (the
/// caller then decodes it whole).
pub fn band(jpeg: &[u8], first_row: usize, last_row: usize) -> Option<JpegBand> {
    let l = parse(jpeg)?;
    if l.width == 0 || l.height == 0 || l.restart_interval == 0 {
        return None;
    }
    let mcus_per_row = l.width.div_ceil(l.mcu_w);
    if !mcus_per_row.is_multiple_of(l.restart_interval) {
        return None;
    }
    let segments_per_row = mcus_per_row / l.restart_interval;
    let mcu_rows = l.height.div_ceil(l.mcu_h);
    let r0 = first_row / l.mcu_h;
    let r1 = (last_row / l.mcu_h).min(mcu_rows - 1);
    if r0 > r1 {
        return None;
    }
    // Entropy-coded segments, split at restart markers (0xFF 0xD0..=0xD7); 0xFF 0x00 is a
    // stuffed data byte, 0xFF 0xD9 ends the image.
    let (want0, want1) = (r0 * segments_per_row, (r1 + 1) * segments_per_row);
    // The scan header's length comes from the file: it may claim more than there is.
    let data = jpeg.get(l.scan_start..)?;
    let mut segments: Vec<(usize, usize)> = Vec::with_capacity(want1 - want0);
    let (mut seg_start, mut index, mut i) = (0usize, 0usize, 0usize);
    while index < want1 {
        let at = i + memchr_ff(&data[i..])?;
        let next = *data.get(at + 1)?;
        match next {
            0x00 | 0xFF => i = at + 1,
            0xD0..=0xD7 | 0xD9 => {
                if index >= want0 {
                    segments.push((seg_start, at));
                }
                index += 1;
                seg_start = at + 2;
                i = at + 2;
                if next == 0xD9 {
                    break;
                }
            }
            _ => return None,
        }
    }
    if segments.len() != want1 - want0 {
        return None;
    }
    let rows = (l.height.min((r1 + 1) * l.mcu_h)) - r0 * l.mcu_h;
    let body: usize = segments.iter().map(|(a, b)| b - a + 2).sum();
    let mut out = Vec::with_capacity(l.scan_start + body + 2);
    out.extend_from_slice(jpeg.get(..l.height_at)?);
    out.extend_from_slice(&u16::try_from(rows).ok()?.to_be_bytes());
    out.extend_from_slice(jpeg.get(l.height_at + 2..l.scan_start)?);
    for (k, (a, b)) in segments.iter().enumerate() {
        out.extend_from_slice(&data[*a..*b]);
        if k + 1 < segments.len() {
            out.extend_from_slice(&[0xFF, 0xD0 + (k % 8) as u8]);
        }
    }
    out.extend_from_slice(&[0xFF, 0xD9]);
    Some(JpegBand {
        jpeg: out,
        first_row: r0 * l.mcu_h,
        rows,
        width: l.width,
        height: l.height,
    })
}

fn memchr_ff(b: &[u8]) -> Option<usize> {
    b.iter().position(|&x| x == 0xFF)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_luma(jpeg: &[u8]) -> (usize, usize, Vec<u8>) {
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
        let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(jpeg), opts);
        let px = dec.decode().expect("decodes");
        let info = dec.info().expect("header");
        (usize::from(info.width), usize::from(info.height), px)
    }

    fn test_image(w: usize, h: usize) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 7 + y * 3) as u8, (x ^ y) as u8, (y * 5) as u8]
            })
            .collect()
    }

    fn encode(rgb: &[u8], w: usize, h: usize, restart: Option<u16>) -> Vec<u8> {
        let mut out = Vec::new();
        let mut e = jpeg_encoder::Encoder::new(&mut out, 90);
        e.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_1);
        if let Some(r) = restart {
            e.set_restart_interval(r);
        }
        e.encode(rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        out
    }

    #[test]
    fn a_band_decodes_to_exactly_the_same_rows_as_the_whole_image() {
        let (w, h) = (200, 123);
        let rgb = test_image(w, h);
        let jpeg = encode(&rgb, w, h, Some(w.div_ceil(16) as u16));
        let (_, _, whole) = decode_luma(&jpeg);
        for (y0, y1) in [(0, 0), (17, 40), (60, 122), (119, 200)] {
            let b = band(&jpeg, y0, y1).expect("cuttable");
            assert_eq!((b.width, b.height), (w, h));
            assert!(b.first_row <= y0 && b.first_row.is_multiple_of(8));
            assert!(b.first_row + b.rows > y1.min(h - 1));
            assert!(b.jpeg.len() < jpeg.len() || (y0 == 0 && y1 >= h - 1));
            let (bw, bh, part) = decode_luma(&b.jpeg);
            assert_eq!((bw, bh), (w, b.rows));
            assert_eq!(
                &part[..],
                &whole[b.first_row * w..(b.first_row + b.rows) * w],
                "rows {y0}..={y1}"
            );
        }
    }

    #[test]
    fn files_without_row_restart_markers_are_left_to_a_full_decode() {
        let (w, h) = (64, 48);
        let rgb = test_image(w, h);
        assert!(band(&encode(&rgb, w, h, None), 8, 16).is_none());
        // A restart interval that does not divide a row.
        assert!(band(&encode(&rgb, w, h, Some(3)), 8, 16).is_none());
        assert!(band(b"not a jpeg", 0, 1).is_none());
        let jpeg = encode(&rgb, w, h, Some(4));
        assert!(band(&jpeg[..jpeg.len() / 2], 40, 47).is_none(), "truncated");
    }

    #[test]
    fn a_scan_header_claiming_more_bytes_than_the_file_holds_is_no_band() {
        // Found by the sync_screen fuzz target (its input is in the corpus): the start-of-scan
        // segment's length pointed past the end of the file.
        let (w, h) = (64, 48);
        let mut jpeg = encode(&test_image(w, h), w, h, Some(4));
        let sos = jpeg
            .windows(2)
            .position(|m| m == [0xFF, 0xDA])
            .expect("a scan");
        jpeg[sos + 2..sos + 4].copy_from_slice(&0xF000u16.to_be_bytes());
        assert!(band(&jpeg, 8, 16).is_none());
        jpeg.truncate(sos + 6);
        assert!(band(&jpeg, 8, 16).is_none());
    }
}
