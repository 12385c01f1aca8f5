//! RVL, the lossless depth codec of ROS 2's `compressed_depth_image_transport` (Wilson, "Fast
//! Lossless Depth Image Compression", 2017), in the layout rerun's `EncodedDepthImage` reads
//! (`application/rvl`): a 12-byte configuration header (format, two quantisation parameters,
//! unused for 16-bit depth), width and height, then 32-bit little-endian words of 4-bit
//! variable-length codes (3 value bits and a continuation bit each, the first nibble in a
//! word's top bits): for each run, the count of zero pixels, the count of non-zero pixels, and
//! every non-zero pixel as the zig-zag coded difference to the previous non-zero pixel.
//!
//! Noisy sensor depth changes by a few millimetres from pixel to pixel, so most pixels take one
//! or two nibbles: a depth image shrinks to a third or less, where LZ4 (which needs repeated
//! byte strings) saves a third, at about the same CPU time.

/// The header before the code words: format (i32), two quantisation parameters (f32), width,
/// height (u32), all little-endian.
pub(crate) const HEADER_BYTES: usize = 20;

/// Appends `count` nibbles (at most 3), the first in the high bits of `code`, to the codes
/// not yet written (`acc`, the latest in the low bits; `bits` of them; bits above are stale),
/// and a word to `out` when 32 bits are held. Free-standing, on locals, so that `acc` and
/// `bits` stay in registers.
#[inline(always)]
fn put(out: &mut Vec<u8>, acc: &mut u64, bits: &mut u32, code: u32, count: u32) {
    *acc = (*acc << (4 * count)) | u64::from(code);
    *bits += 4 * count;
    if *bits >= 32 {
        *bits -= 32;
        let word = (*acc >> *bits) as u32;
        out.extend_from_slice(&word.to_le_bytes());
    }
}

/// Values below this take one to three nibbles and are coded through [`SHORT_CODES`].
const SHORT: u32 = 512;

/// The codes of the values below [`SHORT`]: the nibbles (first in the high bits) in the low 12
/// bits, their count above. Noisy depth differences fall on both sides of the one-nibble limit
/// (8) from pixel to pixel, so a look-up instead of the two tests saves a mispredicted branch
/// on most pixels.
static SHORT_CODES: [u16; SHORT as usize] = short_codes();

const fn short_codes() -> [u16; SHORT as usize] {
    let mut table = [0u16; SHORT as usize];
    let mut i = 0;
    while i < SHORT as usize {
        let (mut v, mut code, mut count) = (i as u32, 0u32, 0u32);
        loop {
            let low = v & 0x7;
            v >>= 3;
            let nibble = if v == 0 { low } else { low | 0x8 };
            code = (code << 4) | nibble;
            count += 1;
            if v == 0 {
                break;
            }
        }
        table[i] = (code | (count << 12)) as u16;
        i += 1;
    }
    table
}

/// Appends `v` as 3-bit groups, lowest first, each with a continuation bit.
#[inline(always)]
fn value(out: &mut Vec<u8>, acc: &mut u64, bits: &mut u32, mut v: u32) {
    if v < SHORT {
        let e = u32::from(SHORT_CODES[v as usize]);
        put(out, acc, bits, e & 0xFFF, e >> 12);
        return;
    }
    loop {
        let low = v & 0x7;
        v >>= 3;
        if v == 0 {
            put(out, acc, bits, low, 1);
            return;
        }
        put(out, acc, bits, low | 0x8, 1);
    }
}

/// The index of the first pixel of `px` that is (`zero`) or is not zero, or its length: eight
/// pixels compared at a time (one vector compare), then the one found.
#[inline(always)]
fn first(px: &[u16], zero: bool) -> usize {
    let mut chunks = px.chunks_exact(8);
    let mut at = 0;
    for c in &mut chunks {
        if c.iter().fold(false, |any, &p| any | ((p == 0) == zero)) {
            break;
        }
        at += 8;
    }
    at + px[at..]
        .iter()
        .position(|&p| (p == 0) == zero)
        .unwrap_or(px.len() - at)
}

/// RVL-encodes a 16-bit depth image of `height` rows of `step` bytes (`width` pixels each,
/// little- or big-endian). The caller has checked that `data` holds `step * height` bytes and
/// that `step >= 2 * width`.
pub(crate) fn encode(
    data: &[u8],
    width: u32,
    height: u32,
    step: usize,
    big_endian: bool,
) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    // The runs go over the rows as one sequence of pixels.
    let mut px: Vec<u16> = Vec::with_capacity(w * h);
    for v in 0..h {
        let row = data[v * step..v * step + 2 * w].chunks_exact(2);
        if big_endian {
            px.extend(row.map(|p| u16::from_be_bytes([p[0], p[1]])));
        } else {
            px.extend(row.map(|p| u16::from_le_bytes([p[0], p[1]])));
        }
    }
    // Noisy depth takes one or two nibbles per pixel; the vector grows if it needs more.
    let mut out = Vec::with_capacity(HEADER_BYTES + w * h);
    out.extend_from_slice(&0i32.to_le_bytes());
    out.extend_from_slice(&0f32.to_le_bytes());
    out.extend_from_slice(&0f32.to_le_bytes());
    out.extend_from_slice(&width.to_le_bytes());
    out.extend_from_slice(&height.to_le_bytes());
    let (mut acc, mut bits) = (0u64, 0u32);
    let mut previous: i32 = 0;
    let mut rest: &[u16] = &px;
    while !rest.is_empty() {
        let zeros = first(rest, false);
        value(&mut out, &mut acc, &mut bits, zeros as u32);
        rest = &rest[zeros..];
        let nonzeros = first(rest, true);
        value(&mut out, &mut acc, &mut bits, nonzeros as u32);
        for &p in &rest[..nonzeros] {
            let delta = i32::from(p) - previous;
            previous = i32::from(p);
            value(
                &mut out,
                &mut acc,
                &mut bits,
                ((delta << 1) ^ (delta >> 31)) as u32,
            );
        }
        rest = &rest[nonzeros..];
    }
    if bits > 0 {
        let word = (acc << (32 - bits)) as u32;
        out.extend_from_slice(&word.to_le_bytes());
    }
    out
}

/// Decodes what [`encode`] wrote: the width, height and pixels (for the tests; the viewer has
/// its own decoder). `None` when the stream is malformed.
#[cfg(test)]
pub(crate) fn decode(bytes: &[u8]) -> Option<(u32, u32, Vec<u16>)> {
    let word = |at: usize| -> Option<u32> {
        Some(u32::from_le_bytes(bytes.get(at..at + 4)?.try_into().ok()?))
    };
    let width = word(12)?;
    let height = word(16)?;
    let total = width as usize * height as usize;
    let mut at = HEADER_BYTES;
    let (mut current, mut left) = (0u32, 0u32);
    let mut nibble = || -> Option<u32> {
        if left == 0 {
            current = word(at)?;
            at += 4;
            left = 8;
        }
        let n = current >> 28;
        current <<= 4;
        left -= 1;
        Some(n)
    };
    let mut value = || -> Option<u32> {
        let (mut v, mut shift) = (0u32, 0u32);
        loop {
            let n = nibble()?;
            v |= (n & 0x7) << shift;
            if n & 0x8 == 0 {
                return Some(v);
            }
            shift += 3;
            if shift >= 32 {
                return None;
            }
        }
    };
    let mut out = Vec::with_capacity(total);
    let mut previous: i32 = 0;
    while out.len() < total {
        let zeros = value()? as usize;
        let nonzeros = value()? as usize;
        if out.len() + zeros + nonzeros > total || zeros + nonzeros == 0 {
            return None;
        }
        out.resize(out.len() + zeros, 0);
        for _ in 0..nonzeros {
            let z = value()? as i32;
            previous += (z >> 1) ^ -(z & 1);
            out.push(u16::try_from(previous).ok()?);
        }
    }
    Some((width, height, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    // The encoder before its state moved to locals and its run scans to eight pixels at a
    // time, kept as the reference for the bytes.
    /// Writes 4-bit codes into little-endian 32-bit words, the first code in the top bits.
    struct RefNibbles {
        out: Vec<u8>,
        /// Codes not yet written, the latest in the low bits (bits above `bits` are stale).
        acc: u64,
        bits: u32,
    }

    impl RefNibbles {
        /// Appends `count` nibbles (at most 3), the first in the high bits of `code`.
        #[inline(always)]
        fn put(&mut self, code: u32, count: u32) {
            self.acc = (self.acc << (4 * count)) | u64::from(code);
            self.bits += 4 * count;
            if self.bits >= 32 {
                self.bits -= 32;
                let word = (self.acc >> self.bits) as u32;
                self.out.extend_from_slice(&word.to_le_bytes());
            }
        }

        /// Appends `v` as 3-bit groups, lowest first, each with a continuation bit.
        #[inline(always)]
        fn value(&mut self, mut v: u32) {
            if v < 8 {
                self.put(v, 1);
            } else if v < 64 {
                self.put(((v & 7 | 8) << 4) | (v >> 3), 2);
            } else {
                loop {
                    let low = v & 0x7;
                    v >>= 3;
                    if v == 0 {
                        self.put(low, 1);
                        return;
                    }
                    self.put(low | 0x8, 1);
                }
            }
        }

        fn finish(mut self) -> Vec<u8> {
            if self.bits > 0 {
                let word = (self.acc << (32 - self.bits)) as u32;
                self.out.extend_from_slice(&word.to_le_bytes());
            }
            self.out
        }
    }

    /// RVL-encodes a 16-bit depth image of `height` rows of `step` bytes (`width` pixels each,
    /// little- or big-endian). The caller has checked that `data` holds `step * height` bytes and
    /// that `step >= 2 * width`.
    fn reference_encode(
        data: &[u8],
        width: u32,
        height: u32,
        step: usize,
        big_endian: bool,
    ) -> Vec<u8> {
        let (w, h) = (width as usize, height as usize);
        // The runs go over the rows as one sequence of pixels.
        let mut px: Vec<u16> = Vec::with_capacity(w * h);
        for v in 0..h {
            let row = data[v * step..v * step + 2 * w].chunks_exact(2);
            if big_endian {
                px.extend(row.map(|p| u16::from_be_bytes([p[0], p[1]])));
            } else {
                px.extend(row.map(|p| u16::from_le_bytes([p[0], p[1]])));
            }
        }
        // Noisy depth takes one or two nibbles per pixel; the vector grows if it needs more.
        let mut out = Vec::with_capacity(HEADER_BYTES + w * h);
        out.extend_from_slice(&0i32.to_le_bytes());
        out.extend_from_slice(&0f32.to_le_bytes());
        out.extend_from_slice(&0f32.to_le_bytes());
        out.extend_from_slice(&width.to_le_bytes());
        out.extend_from_slice(&height.to_le_bytes());
        let mut codes = RefNibbles {
            out,
            acc: 0,
            bits: 0,
        };
        let mut previous: i32 = 0;
        let mut rest: &[u16] = &px;
        while !rest.is_empty() {
            let zeros = rest.iter().position(|&p| p != 0).unwrap_or(rest.len());
            codes.value(zeros as u32);
            rest = &rest[zeros..];
            let nonzeros = rest.iter().position(|&p| p == 0).unwrap_or(rest.len());
            codes.value(nonzeros as u32);
            for &p in &rest[..nonzeros] {
                let delta = i32::from(p) - previous;
                previous = i32::from(p);
                codes.value(((delta << 1) ^ (delta >> 31)) as u32);
            }
            rest = &rest[nonzeros..];
        }
        codes.finish()
    }

    fn le(pixels: &[u16]) -> Vec<u8> {
        pixels.iter().flat_map(|p| p.to_le_bytes()).collect()
    }

    #[test]
    fn round_trips_runs_noise_extremes_padding_and_byte_order() {
        // Zero runs at both ends and inside, large jumps both ways, the largest value, and
        // millimetre noise around a surface.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut pixels = vec![0u16; 7];
        pixels.extend([1, 65535, 1, 0, 0, 30000, 29999, 30001]);
        for _ in 0..5000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let p = if x.is_multiple_of(11) {
                0
            } else {
                800 + (x >> 40) as u16 % 9
            };
            pixels.push(p);
        }
        pixels.extend([0u16; 13]);
        let (w, h) = (pixels.len() as u32 / 5, 5u32);
        let pixels = &pixels[..(w * h) as usize];
        let encoded = encode(&le(pixels), w, h, 2 * w as usize, false);
        assert_eq!(decode(&encoded), Some((w, h, pixels.to_vec())));
        // Noisy depth costs a fraction of its 16 bits.
        assert!(encoded.len() < pixels.len(), "{} bytes", encoded.len());

        // Padded big-endian rows give the same stream.
        let step = 2 * w as usize + 6;
        let mut padded = vec![0xeeu8; step * h as usize];
        for (v, row) in pixels.chunks(w as usize).enumerate() {
            for (u, p) in row.iter().enumerate() {
                padded[v * step + 2 * u..v * step + 2 * u + 2].copy_from_slice(&p.to_be_bytes());
            }
        }
        assert_eq!(encode(&padded, w, h, step, true), encoded);
    }

    #[test]
    fn writes_the_same_bytes_as_the_reference_encoder() {
        // Depth-like images with zero runs of every length (shorter and longer than the eight
        // pixels scanned at a time), noise of every size (one to six nibbles a pixel) and runs
        // long enough for many-nibble counts, both byte orders.
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for case in 0..48u32 {
            let (w, h) = (1 + next() as u32 % 300, 1 + next() as u32 % 40);
            let noise = [1u64, 4, 7, 16, 64, 600, 65536, 3][case as usize % 8];
            let zero_every = [0u64, 3, 50, 1000][(case / 8) as usize % 4];
            let zero_run = 1 + (case / 32) as u64 * 20;
            let mut depth = 500i64;
            let mut zeros_left = 0u64;
            let pixels: Vec<u16> = (0..w * h)
                .map(|_| {
                    let r = next();
                    if zero_every > 0 && r % zero_every == 0 {
                        zeros_left = r >> 58 & (zero_run - 1).next_power_of_two();
                    }
                    if zeros_left > 0 || (zero_every > 0 && r % zero_every == 0) {
                        zeros_left = zeros_left.saturating_sub(1);
                        return 0;
                    }
                    depth = (depth + (r >> 20) as i64 % noise as i64 - (noise as i64 / 2))
                        .clamp(1, 65535);
                    depth as u16
                })
                .collect();
            let big_endian = case % 2 == 1;
            let bytes: Vec<u8> = pixels
                .iter()
                .flat_map(|p| {
                    if big_endian {
                        p.to_be_bytes()
                    } else {
                        p.to_le_bytes()
                    }
                })
                .collect();
            let step = 2 * w as usize;
            let ours = encode(&bytes, w, h, step, big_endian);
            assert_eq!(
                ours,
                reference_encode(&bytes, w, h, step, big_endian),
                "case {case}: {w}x{h}, noise {noise}, zero every {zero_every}"
            );
            assert_eq!(decode(&ours), Some((w, h, pixels)), "case {case}");
        }
    }

    #[test]
    fn empty_and_all_zero_images_round_trip() {
        for (w, h) in [(1u32, 1u32), (64, 48)] {
            let zeros = vec![0u16; (w * h) as usize];
            let encoded = encode(&le(&zeros), w, h, 2 * w as usize, false);
            assert_eq!(decode(&encoded), Some((w, h, zeros)));
            assert!(encoded.len() <= HEADER_BYTES + 8);
        }
    }
}
