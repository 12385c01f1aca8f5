//! The cameras' on-board MJPEG encoder: baseline JPEG, 4:2:2 chroma (16 x 8 pixel MCUs), the
//! Annex K quantization tables scaled to a quality, the Annex K Huffman tables, and a restart
//! marker after every row of MCUs, as hardware encoders write them.
//!
//! Hand-written for speed: four 1280x720 streams at 30 Hz are a large share of a simulated
//! session's CPU, and `jpeg-encoder` (the general-purpose encoder this replaced) spends most of
//! its time scanning every coefficient of every block in its entropy coder and moving pixels
//! through per-row buffers. This one works one MCU row at a time in `f32`: colour conversion with
//! the 2:1 horizontal chroma average folded in, the separable AAN DCT (libjpeg's `jfdctflt`)
//! written over whole 8-lane rows so that it vectorises, quantization by reciprocal with the DCT
//! scale folded in, and an entropy coder that visits only the non-zero coefficients (a 64-bit
//! mask) and writes 32 bits at a time. No dependencies; where the processor has AVX2 the same
//! code runs compiled for it (wider registers, the same arithmetic, so the same bytes); its one
//! `unsafe` is the call after the feature check. Decoders see an ordinary baseline JFIF file.

use crate::error::SimError;

/// Zig-zag order: the natural (row-major) index of the `k`-th coefficient.
const ZIGZAG: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20,
    13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59,
    52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

/// Annex K.1 luminance quantization table, natural order.
const LUMA_Q: [u16; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113,
    92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// Annex K.1 chrominance quantization table, natural order.
const CHROMA_Q: [u16; 64] = [
    17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99,
    47, 66, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
];

/// Annex K.3 Huffman tables: code counts per length 1..=16 and symbols.
const LUMA_DC_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const CHROMA_DC_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const LUMA_AC_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D];
const LUMA_AC_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
const CHROMA_AC_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const CHROMA_AC_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

/// AAN DCT output scale factors (`jfdctflt`): `cos(k pi / 16) * sqrt(2)` for k > 0, 1 for k = 0.
const AAN_SCALE: [f32; 8] = [
    1.0,
    1.387_039_8,
    1.306_563,
    1.175_875_6,
    1.0,
    0.785_694_96,
    0.541_196_1,
    0.275_899_38,
];

/// A Huffman code table: `(code, length)` per symbol.
struct Huffman {
    codes: [(u32, u32); 256],
}

impl Huffman {
    /// The canonical code of Annex C for `bits` (counts per length) and `values`.
    fn new(bits: &[u8; 16], values: &[u8]) -> Self {
        let mut codes = [(0u32, 0u32); 256];
        let mut code = 0u32;
        let mut k = 0;
        for (len, &n) in bits.iter().enumerate() {
            for _ in 0..n {
                codes[usize::from(values[k])] = (code, len as u32 + 1);
                code += 1;
                k += 1;
            }
            code <<= 1;
        }
        Huffman { codes }
    }
}

/// One component class's tables: quantization (as written), the reciprocal divisors of the DCT
/// output in its transposed layout, and the Huffman codes.
struct Tables {
    /// Quantization table, natural order, as written to DQT.
    q: [u8; 64],
    /// `1 / (q * aan_scale[u] * aan_scale[v] * 8)` at DCT output index `u * 8 + v` (horizontal
    /// frequency `u`, vertical `v`).
    recip: [f32; 64],
    dc: Huffman,
    ac: Huffman,
}

impl Tables {
    fn new(base: &[u16; 64], quality: u8, dc: &[u8; 16], ac: (&[u8; 16], &[u8])) -> Self {
        // libjpeg's quality scaling (jcparam.c).
        let quality = u32::from(quality.clamp(1, 100));
        let scale = if quality < 50 {
            5000 / quality
        } else {
            200 - 2 * quality
        };
        let q = base.map(|b| ((u32::from(b) * scale + 50) / 100).clamp(1, 255) as u8);
        let mut recip = [0.0f32; 64];
        for v in 0..8 {
            for u in 0..8 {
                let divisor = f32::from(q[v * 8 + u]) * AAN_SCALE[u] * AAN_SCALE[v] * 8.0;
                recip[u * 8 + v] = 1.0 / divisor;
            }
        }
        Tables {
            q,
            recip,
            dc: Huffman::new(dc, &DC_VALUES),
            ac: Huffman::new(ac.0, ac.1),
        }
    }
}

/// The entropy coder's state: bits gathered in a 64-bit accumulator, written 32 at a time into
/// a buffer kept at least [`BLOCK_BYTES_MAX`] bytes ahead, with a 0x00 stuffed after every 0xFF.
/// Copied into registers for each block.
#[derive(Debug, Clone, Copy)]
struct Bits {
    acc: u64,
    /// Bits held in the low end of `acc` (< 32 between calls).
    n: u32,
    /// Bytes written to the buffer.
    pos: usize,
}

/// More than one block can take: 64 codes of at most 16 + 10 bits, every byte stuffed.
const BLOCK_BYTES_MAX: usize = 512;

impl Bits {
    /// Appends the low `len` bits of `bits` (len <= 32), byte-stuffed where `STUFF` (the scan as
    /// written) or not (the bit strings the MCU cache keeps).
    #[inline(always)]
    fn put<const STUFF: bool>(&mut self, buf: &mut [u8], bits: u32, len: u32) {
        self.acc = (self.acc << len) | u64::from(bits);
        self.n += len;
        if self.n >= 32 {
            self.n -= 32;
            let word = (self.acc >> self.n) as u32;
            // A 0xFF byte in `word` is a zero byte in `!word`.
            let inv = !word;
            if !STUFF || inv.wrapping_sub(0x0101_0101) & !inv & 0x8080_8080 == 0 {
                buf[self.pos..self.pos + 4].copy_from_slice(&word.to_be_bytes());
                self.pos += 4;
            } else {
                for b in word.to_be_bytes() {
                    self.byte(buf, b);
                }
            }
        }
    }

    #[inline(always)]
    fn byte(&mut self, buf: &mut [u8], b: u8) {
        buf[self.pos] = b;
        self.pos += 1;
        if b == 0xFF {
            buf[self.pos] = 0;
            self.pos += 1;
        }
    }

    /// Pads to a byte boundary with 1 bits and writes out what is held.
    fn flush(&mut self, buf: &mut [u8]) {
        let pad = (8 - self.n % 8) % 8;
        if pad > 0 {
            self.put::<true>(buf, (1 << pad) - 1, pad);
        }
        while self.n >= 8 {
            self.n -= 8;
            self.byte(buf, (self.acc >> self.n) as u8);
        }
        self.acc = 0;
    }
}

/// Keeps `buf` at least [`BLOCK_BYTES_MAX`] bytes longer than what was written.
#[inline(always)]
fn reserve(buf: &mut Vec<u8>, bits: &Bits) {
    if buf.len() - bits.pos < BLOCK_BYTES_MAX {
        buf.resize(buf.len() + (1 << 16), 0);
    }
}

/// The magnitude category of a coefficient and its appended bits (Annex F.1.2.1).
#[inline(always)]
fn category(v: i32) -> (u32, u32) {
    let a = v.unsigned_abs();
    let nbits = 32 - a.leading_zeros();
    // Negative values are sent as v - 1 in nbits bits (the ones' complement of |v|).
    let bits = (v - i32::from(v < 0)) as u32 & ((1u32 << nbits) - 1);
    (nbits, bits)
}

/// Writes one block of quantized coefficients (`q` in the DCT's transposed layout) in zig-zag
/// order (`mask`: the non-zero ones, bit k for zig-zag position k).
#[inline(always)]
fn encode_block<const STUFF: bool>(
    buf: &mut [u8],
    state: &mut Bits,
    q: &[i32; 64],
    mask: u64,
    prev_dc: &mut i32,
    t: &Tables,
) {
    let mut b = *state;
    let diff = q[0] - *prev_dc;
    *prev_dc = q[0];
    let (nbits, bits) = category(diff);
    let (code, len) = t.dc.codes[nbits as usize];
    b.put::<STUFF>(buf, (code << nbits) | bits, len + nbits);
    // The AC coefficients that are not zero.
    let mut mask = mask & !1;
    let mut last = 0u32;
    while mask != 0 {
        let k = mask.trailing_zeros();
        mask &= mask - 1;
        let mut run = k - last - 1;
        last = k;
        while run >= 16 {
            let (code, len) = t.ac.codes[0xF0];
            b.put::<STUFF>(buf, code, len);
            run -= 16;
        }
        let (nbits, bits) = category(q[ZIGZAG_T[k as usize]]);
        let (code, len) = t.ac.codes[((run << 4) | nbits) as usize];
        b.put::<STUFF>(buf, (code << nbits) | bits, len + nbits);
    }
    if last < 63 {
        let (code, len) = t.ac.codes[0x00];
        b.put::<STUFF>(buf, code, len);
    }
    *state = b;
}

/// One 8-point AAN forward DCT (`jfdctflt`) applied lane-wise to eight rows of eight values: the
/// transform runs down the rows, once per lane, in place.
// The lane index walks eight rows at once (`d[k][i]` for every k), which no iterator expresses.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn dct_lanes(d: &mut [[f32; 8]; 8]) {
    // One scalar body per lane over contiguous lanes: the loop vectoriser turns it into 4-wide
    // (SSE2) arithmetic.
    for i in 0..8 {
        let tmp0 = d[0][i] + d[7][i];
        let tmp7 = d[0][i] - d[7][i];
        let tmp1 = d[1][i] + d[6][i];
        let tmp6 = d[1][i] - d[6][i];
        let tmp2 = d[2][i] + d[5][i];
        let tmp5 = d[2][i] - d[5][i];
        let tmp3 = d[3][i] + d[4][i];
        let tmp4 = d[3][i] - d[4][i];
        // Even part.
        let tmp10 = tmp0 + tmp3;
        let tmp13 = tmp0 - tmp3;
        let tmp11 = tmp1 + tmp2;
        let tmp12 = tmp1 - tmp2;
        d[0][i] = tmp10 + tmp11;
        d[4][i] = tmp10 - tmp11;
        let z1 = (tmp12 + tmp13) * 0.707_106_77;
        d[2][i] = tmp13 + z1;
        d[6][i] = tmp13 - z1;
        // Odd part.
        let tmp10 = tmp4 + tmp5;
        let tmp11 = tmp5 + tmp6;
        let tmp12 = tmp6 + tmp7;
        let z5 = (tmp10 - tmp12) * 0.382_683_43;
        let z2 = 0.541_196_1 * tmp10 + z5;
        let z4 = 1.306_563 * tmp12 + z5;
        let z3 = tmp11 * 0.707_106_77;
        let z11 = tmp7 + z3;
        let z13 = tmp7 - z3;
        d[5][i] = z13 + z2;
        d[3][i] = z13 - z2;
        d[1][i] = z11 + z4;
        d[7][i] = z11 - z4;
    }
}

/// The quantized coefficients of the 8x8 block at column `x0` of the eight plane rows `rows`
/// (each `stride` long), into `q` in the DCT's transposed layout; returns the mask of the
/// non-zero ones in zig-zag order.
#[inline(always)]
fn transform_block(plane: &[f32], stride: usize, x0: usize, t: &Tables, q: &mut [i32; 64]) -> u64 {
    let mut b = [[0.0f32; 8]; 8];
    for (y, row) in b.iter_mut().enumerate() {
        row.copy_from_slice(&plane[y * stride + x0..y * stride + x0 + 8]);
    }
    // Down the columns (lanes = x), transpose, down again (lanes = vertical frequency): the
    // result is indexed [horizontal frequency][vertical frequency].
    dct_lanes(&mut b);
    let mut tb = [[0.0f32; 8]; 8];
    for (v, row) in b.iter().enumerate() {
        for (u, &c) in row.iter().enumerate() {
            tb[u][v] = c;
        }
    }
    dct_lanes(&mut tb);
    for ((qi, &c), &r) in q.iter_mut().zip(tb.as_flattened()).zip(&t.recip) {
        // Round to nearest: adding 1.5 * 2^23 leaves the rounded integer in the low mantissa
        // bits (|c * r| < 2^22). Unlike a float-to-int cast this vectorises on the baseline
        // target, which has neither a rounding instruction nor a non-saturating conversion.
        *qi = (c * r + 12_582_912.0).to_bits() as i32 - 0x4B40_0000;
    }
    // The non-zero mask in zig-zag order: a byte per coefficient (vectorised), the low bits of
    // each eight bytes gathered into one by a multiply (no carries: every partial product lands
    // on its own bit), and each byte's bits moved to their zig-zag positions by a table.
    let mut nz = [0u8; 64];
    for (n, &z) in nz.iter_mut().zip(q.iter()) {
        *n = u8::from(z != 0);
    }
    let mut mask = 0u64;
    for (i, c) in nz.chunks_exact(8).enumerate() {
        let w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        let byte = (w.wrapping_mul(0x0102_0408_1020_4080) >> 56) as usize;
        mask |= ZIGZAG_MASK[i][byte];
    }
    mask
}

/// For byte `i` of the non-zero mask in the DCT's layout (coefficients `8 i .. 8 i + 8`) and its
/// value, the same bits at their zig-zag positions.
static ZIGZAG_MASK: [[u64; 256]; 8] = {
    let mut zz_of = [0usize; 64];
    let mut k = 0;
    while k < 64 {
        zz_of[ZIGZAG_T[k]] = k;
        k += 1;
    }
    let mut t = [[0u64; 256]; 8];
    let mut i = 0;
    while i < 8 {
        let mut v = 0;
        while v < 256 {
            let mut m = 0u64;
            let mut b = 0;
            while b < 8 {
                if v & (1 << b) != 0 {
                    m |= 1 << zz_of[8 * i + b];
                }
                b += 1;
            }
            t[i][v] = m;
            v += 1;
        }
        i += 1;
    }
    t
};

/// [`ZIGZAG`] into the transposed layout of the DCT output: natural index `v * 8 + u` lives at
/// `u * 8 + v`.
const ZIGZAG_T: [usize; 64] = {
    let mut t = [0usize; 64];
    let mut k = 0;
    while k < 64 {
        let n = ZIGZAG[k];
        t[k] = (n % 8) * 8 + n / 8;
        k += 1;
    }
    t
};

/// Converts columns `x0..x1` (even, at most `padded`) of the eight image rows `y0..y0 + 8` (the
/// last row repeated below the image, the last column to the right) to level-shifted Y at full
/// and Cb, Cr at half horizontal resolution; the rest of the row buffers is left as it was.
/// Each row goes through planar `f32` red, green and blue (`planes`, `3 * padded` long) so that
/// the conversions run over contiguous lanes and vectorise.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn convert_rows(
    rgb: &[u8],
    width: usize,
    height: usize,
    y0: usize,
    (x0, x1): (usize, usize),
    padded: usize,
    planes: &mut [f32],
    yp: &mut [f32],
    cb: &mut [f32],
    cr: &mut [f32],
) {
    let half = padded / 2;
    let (red, rest) = planes.split_at_mut(padded);
    let (green, blue) = rest.split_at_mut(padded);
    let inside = x1.min(width).max(x0);
    for j in 0..8 {
        let src = (y0 + j).min(height - 1);
        let line = &rgb[src * width * 3..(src + 1) * width * 3];
        for (((px, r), g), b) in line[3 * x0.min(width)..3 * inside.min(width)]
            .chunks_exact(3)
            .zip(red[x0..].iter_mut())
            .zip(green[x0..].iter_mut())
            .zip(blue[x0..].iter_mut())
        {
            *r = f32::from(px[0]);
            *g = f32::from(px[1]);
            *b = f32::from(px[2]);
        }
        // The padding repeats the last column.
        let last = &line[3 * (width - 1)..];
        for x in inside..x1 {
            red[x] = f32::from(last[0]);
            green[x] = f32::from(last[1]);
            blue[x] = f32::from(last[2]);
        }
        let yrow = &mut yp[j * padded + x0..j * padded + x1];
        for (((yy, &r), &g), &b) in yrow
            .iter_mut()
            .zip(&red[x0..x1])
            .zip(&green[x0..x1])
            .zip(&blue[x0..x1])
        {
            *yy = 0.299 * r + 0.587 * g + 0.114 * b - 128.0;
        }
        let cbrow = &mut cb[j * half..(j + 1) * half];
        let crrow = &mut cr[j * half..(j + 1) * half];
        for p in x0 / 2..x1 / 2 {
            let rs = red[2 * p] + red[2 * p + 1];
            let gs = green[2 * p] + green[2 * p + 1];
            let bs = blue[2 * p] + blue[2 * p + 1];
            cbrow[p] = -0.084_368 * rs - 0.165_632 * gs + 0.25 * bs;
            crrow[p] = 0.25 * rs - 0.209_344 * gs - 0.040_656 * bs;
        }
    }
}

/// The entropy-coded segment of one image: the pixels and the tables it is coded with.
struct Scan<'a> {
    rgb8: &'a [u8],
    width: usize,
    height: usize,
    luma: &'a Tables,
    chroma: &'a Tables,
}

impl Scan<'_> {
    /// Codes every MCU row into `out` from `bits` on (restart markers between rows): with AVX2,
    /// BMI1, BMI2 and LZCNT where the processor has all four (the same arithmetic in wider registers, so the
    /// same bytes), else on the baseline target.
    fn encode(&self, out: &mut Vec<u8>, bits: &mut Bits) {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx2_bmi() {
            // SAFETY: `simd::avx2_bmi` found every feature of the list `encode_avx2` is compiled
            // for (avx2, bmi1, bmi2, lzcnt) on this processor.
            #[allow(unsafe_code)]
            unsafe {
                self.encode_avx2(out, bits)
            };
            return;
        }
        self.encode_rows(out, bits);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt")]
    fn encode_avx2(&self, out: &mut Vec<u8>, bits: &mut Bits) {
        self.encode_rows(out, bits);
    }

    #[inline(always)]
    fn encode_rows(&self, out: &mut Vec<u8>, bits: &mut Bits) {
        let (w, h) = (self.width, self.height);
        let mcus_per_row = w.div_ceil(16);
        let mcu_rows = h.div_ceil(8);
        let padded = mcus_per_row * 16;
        let half = padded / 2;
        let mut yp = vec![0.0f32; 8 * padded];
        let mut cb = vec![0.0f32; 8 * half];
        let mut cr = vec![0.0f32; 8 * half];
        let mut planes = vec![0.0f32; 3 * padded];
        let mut q = [0i32; 64];
        for row in 0..mcu_rows {
            if row > 0 {
                reserve(out, bits);
                bits.flush(out);
                out[bits.pos] = 0xFF;
                out[bits.pos + 1] = 0xD0 + ((row - 1) % 8) as u8;
                bits.pos += 2;
            }
            convert_rows(
                self.rgb8,
                w,
                h,
                row * 8,
                (0, padded),
                padded,
                &mut planes,
                &mut yp,
                &mut cb,
                &mut cr,
            );
            let mut dc = [0i32; 3];
            for m in 0..mcus_per_row {
                for x0 in [16 * m, 16 * m + 8] {
                    let mask = transform_block(&yp, padded, x0, self.luma, &mut q);
                    reserve(out, bits);
                    encode_block::<true>(out, bits, &q, mask, &mut dc[0], self.luma);
                }
                let mask = transform_block(&cb, half, 8 * m, self.chroma, &mut q);
                reserve(out, bits);
                encode_block::<true>(out, bits, &q, mask, &mut dc[1], self.chroma);
                let mask = transform_block(&cr, half, 8 * m, self.chroma, &mut q);
                reserve(out, bits);
                encode_block::<true>(out, bits, &q, mask, &mut dc[2], self.chroma);
            }
        }
    }
}

impl Scan<'_> {
    /// [`Scan::encode`] reusing `cache` as `plan` allows: with AVX2, BMI1, BMI2 and LZCNT where
    /// the processor has all four, else on the baseline target.
    fn encode_cached(
        &self,
        out: &mut Vec<u8>,
        bits: &mut Bits,
        plan: &RowPlan<'_>,
        cache: &mut McuCache,
    ) {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx2_bmi() {
            // SAFETY: `simd::avx2_bmi` found every feature of the list `encode_cached_avx2` is
            // compiled for (avx2, bmi1, bmi2, lzcnt) on this processor.
            #[allow(unsafe_code)]
            unsafe {
                self.encode_cached_avx2(out, bits, plan, cache)
            };
            return;
        }
        self.encode_rows_cached(out, bits, plan, cache);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt")]
    fn encode_cached_avx2(
        &self,
        out: &mut Vec<u8>,
        bits: &mut Bits,
        plan: &RowPlan<'_>,
        cache: &mut McuCache,
    ) {
        self.encode_rows_cached(out, bits, plan, cache);
    }

    #[inline(always)]
    fn encode_rows_cached(
        &self,
        out: &mut Vec<u8>,
        bits: &mut Bits,
        plan: &RowPlan<'_>,
        cache: &mut McuCache,
    ) {
        let (w, h) = (self.width, self.height);
        let mcus_per_row = w.div_ceil(16);
        let mcu_rows = h.div_ceil(8);
        let padded = mcus_per_row * 16;
        let half = padded / 2;
        let McuCache {
            rows,
            row_bits,
            mcu_start,
            planes,
            yp,
            cb,
            cr,
            counts,
            ..
        } = cache;
        planes.resize(3 * padded, 0.0);
        yp.resize(8 * padded, 0.0);
        cb.resize(8 * half, 0.0);
        cr.resize(8 * half, 0.0);
        mcu_start.resize(mcus_per_row + 1, 0);
        let mut to_keep: Vec<(usize, [i32; 3])> = Vec::with_capacity(mcus_per_row);
        let mut q = [0i32; 64];
        for row in 0..mcu_rows {
            if row > 0 {
                reserve(out, bits);
                out[bits.pos] = 0xFF;
                out[bits.pos + 1] = 0xD0 + ((row - 1) % 8) as u8;
                bits.pos += 2;
            }
            let dirty = &plan.dirty[row * mcus_per_row..(row + 1) * mcus_per_row];
            let slot = plan.slots[row].map(|s| s as usize);
            if let Some(s) = slot
                && rows.len() <= s
            {
                rows.resize_with(s + 1, CachedRow::default);
            }
            let mut kept = slot.map(|s| &mut rows[s]);
            if let Some(k) = kept.as_mut()
                && k.mcus.len() != mcus_per_row
            {
                k.mcus = vec![None; mcus_per_row];
            }
            let all_clean = kept.is_some() && !dirty.contains(&true);
            // A whole row kept: its bytes as written.
            if all_clean && let Some(whole) = kept.as_ref().and_then(|k| k.whole.as_ref()) {
                if out.len() < bits.pos + whole.len() + BLOCK_BYTES_MAX {
                    out.resize(bits.pos + whole.len() + (1 << 16), 0);
                }
                out[bits.pos..bits.pos + whole.len()].copy_from_slice(whole);
                bits.pos += whole.len();
                counts.copied += mcus_per_row as u64;
                continue;
            }
            // An MCU's kept bits hold where it and its predecessor show the slot's content.
            let reusable = |m: usize| !dirty[m] && (m == 0 || !dirty[m - 1]);
            let cached = |k: &Option<&mut CachedRow>, m: usize| {
                k.as_ref().and_then(|k| k.mcus[m]).filter(|_| reusable(m))
            };
            let first = (0..mcus_per_row).find(|&m| cached(&kept, m).is_none());
            let last = (0..mcus_per_row)
                .rev()
                .find(|&m| cached(&kept, m).is_none());
            if let (Some(first), Some(last)) = (first, last) {
                convert_rows(
                    self.rgb8,
                    w,
                    h,
                    row * 8,
                    (16 * first, 16 * (last + 1)),
                    padded,
                    planes,
                    yp,
                    cb,
                    cr,
                );
            }
            // The row's bits without stuffing, MCU by MCU.
            let mut raw = Bits {
                acc: 0,
                n: 0,
                pos: 0,
            };
            let mut dc = [0i32; 3];
            to_keep.clear();
            // `m` also names the MCU's dirty flag, kept bits and the bits to keep.
            #[allow(clippy::needless_range_loop)]
            for m in 0..mcus_per_row {
                mcu_start[m] = 8 * raw.pos + raw.n as usize;
                if let Some(c) = cached(&kept, m)
                    && let Some(k) = kept.as_ref()
                {
                    copy_bits::<false>(
                        &mut raw,
                        row_bits,
                        &k.arena,
                        8 * c.byte as usize,
                        c.bits as usize,
                    );
                    dc = c.dc;
                    counts.copied += 1;
                    continue;
                }
                for x0 in [16 * m, 16 * m + 8] {
                    let mask = transform_block(yp, padded, x0, self.luma, &mut q);
                    reserve(row_bits, &raw);
                    encode_block::<false>(row_bits, &mut raw, &q, mask, &mut dc[0], self.luma);
                }
                let mask = transform_block(cb, half, 8 * m, self.chroma, &mut q);
                reserve(row_bits, &raw);
                encode_block::<false>(row_bits, &mut raw, &q, mask, &mut dc[1], self.chroma);
                let mask = transform_block(cr, half, 8 * m, self.chroma, &mut q);
                reserve(row_bits, &raw);
                encode_block::<false>(row_bits, &mut raw, &q, mask, &mut dc[2], self.chroma);
                counts.coded += 1;
                // Kept for the next image where it shows the slot's content after a
                // predecessor that does.
                if kept.as_ref().is_some_and(|k| k.mcus[m].is_none()) && reusable(m) {
                    to_keep.push((m, dc));
                }
            }
            mcu_start[mcus_per_row] = 8 * raw.pos + raw.n as usize;
            finish_raw(row_bits, &mut raw);
            if let Some(k) = kept.as_mut() {
                for &(m, dc) in &to_keep {
                    let mut arena = Bits {
                        acc: 0,
                        n: 0,
                        pos: k.arena_len,
                    };
                    let byte = arena.pos as u32;
                    let (start, len) = (mcu_start[m], mcu_start[m + 1] - mcu_start[m]);
                    copy_bits::<false>(&mut arena, &mut k.arena, row_bits, start, len);
                    finish_raw(&mut k.arena, &mut arena);
                    k.arena_len = arena.pos;
                    k.mcus[m] = Some(CachedMcu {
                        byte,
                        bits: len as u32,
                        dc,
                    });
                }
            }
            // Into the file, stuffed, padded to the restart marker.
            let row_start = bits.pos;
            copy_bits::<true>(bits, out, row_bits, 0, mcu_start[mcus_per_row]);
            reserve(out, bits);
            bits.flush(out);
            if all_clean && let Some(k) = kept.as_mut() {
                k.whole = Some(out[row_start..bits.pos].to_vec());
            }
        }
    }
}

fn segment(out: &mut Vec<u8>, marker: u8, body: &[u8]) {
    out.extend_from_slice(&[0xFF, marker]);
    out.extend_from_slice(&(body.len() as u16 + 2).to_be_bytes());
    out.extend_from_slice(body);
}

fn dht(out: &mut Vec<u8>, class_dest: u8, bits: &[u8; 16], values: &[u8]) {
    let mut body = vec![class_dest];
    body.extend_from_slice(bits);
    body.extend_from_slice(values);
    segment(out, 0xC4, &body);
}

/// Encodes an rgb8 image (`width * height * 3` bytes, row-major) as a baseline JFIF JPEG of
/// `quality` (1..=100, libjpeg's scale) with 4:2:2 chroma and a restart marker after every row
/// of MCUs; appends to `out`.
pub fn encode_rgb_422(
    rgb8: &[u8],
    width: u32,
    height: u32,
    quality: u8,
    out: &mut Vec<u8>,
) -> Result<(), SimError> {
    let (luma, chroma) = start_image(rgb8, width, height, quality, out)?;
    let scan = Scan {
        rgb8,
        width: width as usize,
        height: height as usize,
        luma: &luma,
        chroma: &chroma,
    };
    let mut bits = Bits {
        acc: 0,
        n: 0,
        pos: out.len(),
    };
    scan.encode(out, &mut bits);
    end_image(out, bits);
    Ok(())
}

/// Checks the image, writes the headers up to the scan's and returns the tables.
fn start_image(
    rgb8: &[u8],
    width: u32,
    height: u32,
    quality: u8,
    out: &mut Vec<u8>,
) -> Result<(Tables, Tables), SimError> {
    let bad = |message: String| SimError::InvalidConfig {
        field: "colour image",
        value: format!("{width}x{height}, {} bytes", rgb8.len()),
        message,
    };
    if width == 0 || height == 0 || width > 65535 || height > 65535 {
        return Err(bad("each side must be 1..=65535 px".into()));
    }
    let (w, h) = (width as usize, height as usize);
    if rgb8.len() != w * h * 3 {
        return Err(bad(format!("expected {} bytes", w * h * 3)));
    }
    let luma = Tables::new(
        &LUMA_Q,
        quality,
        &LUMA_DC_BITS,
        (&LUMA_AC_BITS, &LUMA_AC_VALUES),
    );
    let chroma = Tables::new(
        &CHROMA_Q,
        quality,
        &CHROMA_DC_BITS,
        (&CHROMA_AC_BITS, &CHROMA_AC_VALUES),
    );
    let mcus_per_row = w.div_ceil(16);
    // Headers. About a sixth of the raw size is typical for the simulated footage at quality 90.
    out.reserve(rgb8.len() / 6 + 1024);
    out.extend_from_slice(&[0xFF, 0xD8]);
    segment(
        out,
        0xE0,
        &[b'J', b'F', b'I', b'F', 0, 1, 2, 0, 0, 1, 0, 1, 0, 0],
    );
    for (dest, t) in [(0u8, &luma), (1, &chroma)] {
        let mut body = vec![dest];
        body.extend(ZIGZAG.iter().map(|&n| t.q[n]));
        segment(out, 0xDB, &body);
    }
    let [hh, hl] = (height as u16).to_be_bytes();
    let [wh, wl] = (width as u16).to_be_bytes();
    segment(
        out,
        0xC0,
        &[8, hh, hl, wh, wl, 3, 1, 0x21, 0, 2, 0x11, 1, 3, 0x11, 1],
    );
    dht(out, 0x00, &LUMA_DC_BITS, &DC_VALUES);
    dht(out, 0x10, &LUMA_AC_BITS, &LUMA_AC_VALUES);
    dht(out, 0x01, &CHROMA_DC_BITS, &DC_VALUES);
    dht(out, 0x11, &CHROMA_AC_BITS, &CHROMA_AC_VALUES);
    segment(out, 0xDD, &(mcus_per_row as u16).to_be_bytes());
    segment(out, 0xDA, &[3, 1, 0x00, 2, 0x11, 3, 0x11, 0, 63, 0]);
    Ok((luma, chroma))
}

/// Writes out what the scan holds and the end-of-image marker.
fn end_image(out: &mut Vec<u8>, mut bits: Bits) {
    reserve(out, &bits);
    bits.flush(out);
    out.truncate(bits.pos);
    out.extend_from_slice(&[0xFF, 0xD9]);
}

/// Which parts of an image repeat content seen before, for [`encode_rgb_422_cached`].
#[derive(Debug, Clone, Copy)]
pub struct RowPlan<'a> {
    /// Per row of MCUs (8 pixel rows each, top to bottom): the slot of [`McuCache`] that holds
    /// the coded MCUs of the content this row's clean MCUs show, or `None` (nothing of the row
    /// is kept). A slot must name the same pixels every time it is given for a clean MCU, and
    /// slots are small numbers (the cache grows to the largest one given).
    pub slots: &'a [Option<u32>],
    /// Per MCU, row-major (rows of MCUs times MCUs per row): whether the MCU may show other
    /// pixels than its row's slot content (it is coded from the image and not kept).
    pub dirty: &'a [bool],
}

/// The bits of one clean MCU as coded after a clean predecessor (or first in its row).
#[derive(Debug, Clone, Copy)]
struct CachedMcu {
    /// Byte offset of its bits in the slot's arena (each MCU starts on a byte).
    byte: u32,
    /// Length in bits.
    bits: u32,
    /// The DC predictors after it (Y, Cb, Cr).
    dc: [i32; 3],
}

/// What one slot of [`McuCache`] holds: MCUs one at a time as they are first coded clean, and
/// the whole row as written (stuffed, padded to its restart marker) once it was coded all clean.
#[derive(Debug, Clone, Default)]
struct CachedRow {
    /// The kept MCUs' bits, `arena_len` bytes and spare room after them.
    arena: Vec<u8>,
    arena_len: usize,
    mcus: Vec<Option<CachedMcu>>,
    whole: Option<Vec<u8>>,
}

/// Counts of [`McuCache`]'s work since it was made or last asked.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct McuCacheCounts {
    /// MCUs transformed and coded from the image.
    pub coded: u64,
    /// MCUs whose kept bits were copied (as part of a row or on their own).
    pub copied: u64,
}

/// Coded MCUs of image content that recurs (a fixed camera's static background under one of a
/// few noise patterns), kept per slot so that [`encode_rgb_422_cached`] copies their bits
/// instead of transforming and coding them again. The file is byte for byte the one
/// [`encode_rgb_422`] writes for the same pixels: every row starts afresh after its restart
/// marker, and an MCU's kept bits are only used after a predecessor with the same content (the
/// DC coefficients are coded as differences along the row).
#[derive(Debug, Clone, Default)]
pub struct McuCache {
    /// Image size and quality the kept bits are for.
    format: Option<(usize, usize, u8)>,
    rows: Vec<CachedRow>,
    /// One row's bits, unstuffed, before they go to the file.
    row_bits: Vec<u8>,
    mcu_start: Vec<usize>,
    planes: Vec<f32>,
    yp: Vec<f32>,
    cb: Vec<f32>,
    cr: Vec<f32>,
    counts: McuCacheCounts,
}

impl McuCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets every kept MCU (the content behind the slots changed).
    pub fn clear(&mut self) {
        self.rows.clear();
    }

    /// Bytes of coded data kept.
    pub fn kept_bytes(&self) -> usize {
        self.rows
            .iter()
            .map(|r| r.arena.capacity() + r.whole.as_ref().map_or(0, Vec::capacity))
            .sum()
    }

    /// The counts since the last call, reset.
    pub fn take_counts(&mut self) -> McuCacheCounts {
        std::mem::take(&mut self.counts)
    }
}

/// Copies `len` bits of `src` from bit `start` on (most significant bit first; `src` at least 8
/// bytes longer than the last byte read) into the coder `dst` over `buf`.
#[inline(always)]
fn copy_bits<const STUFF: bool>(
    dst: &mut Bits,
    buf: &mut Vec<u8>,
    src: &[u8],
    start: usize,
    len: usize,
) {
    // Stuffing at most doubles the bytes.
    let need = dst.pos + 2 * (len / 8) + BLOCK_BYTES_MAX;
    if buf.len() < need {
        buf.resize(need.max(2 * buf.len()), 0);
    }
    let mut b = *dst;
    let end = start + len;
    let mut bit = start;
    let word_at = |bit: usize| {
        let i = bit >> 3;
        let w = u64::from_be_bytes(src[i..i + 8].try_into().expect("eight bytes"));
        w << (bit & 7)
    };
    while bit + 32 <= end {
        b.put::<STUFF>(buf, (word_at(bit) >> 32) as u32, 32);
        bit += 32;
    }
    let rest = (end - bit) as u32;
    if rest > 0 {
        b.put::<STUFF>(buf, (word_at(bit) >> (64 - rest)) as u32, rest);
    }
    *dst = b;
}

/// Writes out the bits a coder without stuffing holds, zero-padded to a byte, and leaves 8
/// spare bytes after them (for [`copy_bits`]'s reads).
fn finish_raw(buf: &mut Vec<u8>, bits: &mut Bits) {
    let n = bits.n;
    if n > 0 {
        let pad = (8 - n % 8) % 8;
        let v = (bits.acc << pad) as u32 & (((1u64 << (n + pad)) - 1) as u32);
        for k in (0..(n + pad) / 8).rev() {
            buf[bits.pos] = (v >> (8 * k)) as u8;
            bits.pos += 1;
        }
    }
    bits.acc = 0;
    bits.n = 0;
    if buf.len() < bits.pos + 8 {
        buf.resize(bits.pos + 8, 0);
    }
}

/// [`encode_rgb_422`] for images whose rows repeat content seen before (`plan`): the MCUs
/// `cache` holds for a row's slot are copied where they are clean, the rest is transformed and
/// coded, and clean MCUs coded afresh are kept for the next image. The same bytes as
/// [`encode_rgb_422`] of `rgb8`, if the plan is true to the pixels.
pub fn encode_rgb_422_cached(
    rgb8: &[u8],
    width: u32,
    height: u32,
    quality: u8,
    out: &mut Vec<u8>,
    plan: &RowPlan<'_>,
    cache: &mut McuCache,
) -> Result<(), SimError> {
    let (w, h) = (width as usize, height as usize);
    let (mcus, rows) = (w.div_ceil(16), h.div_ceil(8));
    if plan.slots.len() != rows || plan.dirty.len() != rows * mcus {
        return Err(SimError::InvalidConfig {
            field: "JPEG row plan",
            value: format!("{} rows, {} MCUs", plan.slots.len(), plan.dirty.len()),
            message: format!("a {width}x{height} image has {rows} rows of {mcus} MCUs"),
        });
    }
    let (luma, chroma) = start_image(rgb8, width, height, quality, out)?;
    if cache.format != Some((w, h, quality)) {
        cache.clear();
        cache.format = Some((w, h, quality));
    }
    let scan = Scan {
        rgb8,
        width: w,
        height: h,
        luma: &luma,
        chroma: &chroma,
    };
    let mut bits = Bits {
        acc: 0,
        n: 0,
        pos: out.len(),
    };
    scan.encode_cached(out, &mut bits, plan, cache);
    end_image(out, bits);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::mix64;

    /// A camera-like test image: smooth shading, hard edges, saturated patches and per-channel
    /// noise of a few DN.
    fn test_image(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) * 3;
                let edge = if (x / 37 + y / 23) % 2 == 0 {
                    60.0
                } else {
                    0.0
                };
                for c in 0..3 {
                    let smooth = 40.0 + 120.0 * (x as f32 / w as f32) + 30.0 * c as f32;
                    let n = (mix64(seed ^ (i + c) as u64) % 7) as f32 - 3.0;
                    let mut v = smooth + edge + n;
                    if x % 97 < 6 && y % 89 < 6 {
                        v = if c == 0 { 255.0 } else { 0.0 };
                    }
                    rgb[i + c] = v.clamp(0.0, 255.0) as u8;
                }
            }
        }
        rgb
    }

    fn decode(jpeg: &[u8]) -> (usize, usize, Vec<u8>) {
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(jpeg), opts);
        let pixels = dec.decode().expect("decodes");
        let info = dec.info().expect("has a header");
        (usize::from(info.width), usize::from(info.height), pixels)
    }

    fn psnr(a: &[u8], b: &[u8]) -> f64 {
        let mse = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
    }

    fn reference(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
        let mut out = Vec::new();
        let mut e = jpeg_encoder::Encoder::new(&mut out, 90);
        e.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_1);
        e.set_restart_interval(w.div_ceil(16) as u16);
        e.encode(rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .expect("reference encodes");
        out
    }

    /// The encoder this one replaced (`jpeg-encoder`, same settings) is the yardstick: decoded,
    /// this encoder's images are as close to the source as its were (the float DCT and the
    /// averaged chroma make them a little closer), at about the same size.
    #[test]
    fn decodes_as_close_to_the_source_as_the_general_encoder() {
        for (w, h) in [
            (1280, 720),
            (320, 180),
            (848, 480),
            (17, 9),
            (1, 1),
            (33, 8),
        ] {
            let rgb = test_image(w, h, (w * h) as u64);
            let mut jpeg = Vec::new();
            encode_rgb_422(&rgb, w as u32, h as u32, 90, &mut jpeg).unwrap();
            let (dw, dh, pixels) = decode(&jpeg);
            assert_eq!((dw, dh), (w, h));
            let reference = reference(&rgb, w, h);
            let (_, _, ref_pixels) = decode(&reference);
            let (ours, theirs) = (psnr(&rgb, &pixels), psnr(&rgb, &ref_pixels));
            assert!(
                ours > theirs - 0.25,
                "{w}x{h}: {ours:.2} dB against the reference encoder's {theirs:.2} dB"
            );
            // (In a thumbnail the saturated patches' chroma dominates both.)
            if w >= 64 {
                assert!(ours > 34.0, "{w}x{h}: {ours:.2} dB");
            }
            let ratio = jpeg.len() as f64 / reference.len() as f64;
            assert!(
                (0.8..1.15).contains(&ratio),
                "{w}x{h}: {} bytes against {}",
                jpeg.len(),
                reference.len()
            );
        }
    }

    /// A restart marker after every MCU row but the last, numbered 0..7 cyclically, and a DRI of
    /// one MCU row: what readers that decode only some rows rely on.
    #[test]
    fn restart_markers_end_every_mcu_row() {
        let (w, h) = (1280usize, 720usize);
        let rgb = test_image(w, h, 3);
        let mut jpeg = vec![0xAB];
        encode_rgb_422(&rgb, w as u32, h as u32, 90, &mut jpeg).unwrap();
        assert_eq!(jpeg[0], 0xAB, "appends");
        let jpeg = &jpeg[1..];
        let dri = jpeg
            .windows(2)
            .position(|m| m == [0xFF, 0xDD])
            .expect("a DRI segment");
        assert_eq!(&jpeg[dri + 4..dri + 6], &80u16.to_be_bytes());
        let sos = jpeg.windows(2).position(|m| m == [0xFF, 0xDA]).unwrap();
        let data = &jpeg[sos + 14..];
        let rst: Vec<u8> = data
            .windows(2)
            .filter(|m| m[0] == 0xFF && (0xD0..=0xD7).contains(&m[1]))
            .map(|m| m[1] - 0xD0)
            .collect();
        assert_eq!(rst.len(), h / 8 - 1);
        assert!(
            rst.iter()
                .enumerate()
                .all(|(i, &m)| usize::from(m) == i % 8)
        );
        assert!(data.ends_with(&[0xFF, 0xD9]));
        // Every 0xFF in the entropy-coded data is a stuffed byte, a restart marker or the end.
        for (i, m) in data.windows(2).enumerate() {
            if m[0] == 0xFF {
                assert!(
                    m[1] == 0 || (0xD0..=0xD7).contains(&m[1]) || i + 2 == data.len(),
                    "marker 0xFF{:02X} inside the scan",
                    m[1]
                );
            }
        }
    }

    /// The alignment's row-band reader cuts these files into bands that decode to the same rows.
    #[test]
    fn row_bands_decode_to_the_same_rows() {
        let (w, h) = (640usize, 360usize);
        let rgb = test_image(w, h, 5);
        let mut jpeg = Vec::new();
        encode_rgb_422(&rgb, w as u32, h as u32, 90, &mut jpeg).unwrap();
        let (_, _, full) = decode(&jpeg);
        let band = flexrec_sync::align::jpeg_rows::band(&jpeg, 100, 170).expect("a band");
        assert_eq!((band.first_row, band.rows), (96, 80));
        let (bw, bh, rows) = decode(&band.jpeg);
        assert_eq!((bw, bh), (w, 80));
        assert!(rows[..] == full[96 * w * 3..176 * w * 3]);
    }

    #[test]
    fn the_avx2_build_writes_the_same_bytes_as_the_baseline_build() {
        if !crate::simd::present_or_skip(
            crate::simd::avx2_bmi,
            "AVX2, BMI1, BMI2 and LZCNT",
            "the_avx2_build_writes_the_same_bytes_as_the_baseline_build",
        ) {
            return;
        }
        for (w, h) in [(1280, 720), (17, 9), (1, 1), (33, 31)] {
            let rgb = test_image(w, h, 5);
            let mut dispatched = Vec::new();
            encode_rgb_422(&rgb, w as u32, h as u32, 90, &mut dispatched).unwrap();
            // The scan again, through the baseline build of the same code.
            let luma = Tables::new(&LUMA_Q, 90, &LUMA_DC_BITS, (&LUMA_AC_BITS, &LUMA_AC_VALUES));
            let chroma = Tables::new(
                &CHROMA_Q,
                90,
                &CHROMA_DC_BITS,
                (&CHROMA_AC_BITS, &CHROMA_AC_VALUES),
            );
            let scan = Scan {
                rgb8: &rgb,
                width: w,
                height: h,
                luma: &luma,
                chroma: &chroma,
            };
            // Everything up to the end of the scan header (its marker, length and 10 bytes) is
            // the same.
            let sos = dispatched
                .windows(2)
                .position(|m| m == [0xFF, 0xDA])
                .expect("a scan header");
            let sos_end = sos + 2 + 12;
            let mut baseline = dispatched[..sos_end].to_vec();
            let mut bits = Bits {
                acc: 0,
                n: 0,
                pos: baseline.len(),
            };
            scan.encode_rows(&mut baseline, &mut bits);
            reserve(&mut baseline, &bits);
            bits.flush(&mut baseline);
            baseline.truncate(bits.pos);
            baseline.extend_from_slice(&[0xFF, 0xD9]);
            assert!(baseline == dispatched, "{w}x{h}: the two builds differ");
        }
    }

    /// Frames whose rows show one of a few background patterns, with rectangles drawn over
    /// them, coded through the MCU cache: every frame's bytes are those of the plain encoder,
    /// the cache copies most MCUs once it is warm, and it does so on both builds of the scan.
    #[test]
    fn the_mcu_cache_writes_the_bytes_of_the_plain_encoder() {
        for (w, h) in [(1280usize, 720usize), (33, 31), (200, 64)] {
            let patterns: Vec<Vec<u8>> = (0..3).map(|p| test_image(w, h, 11 + p)).collect();
            let (mcus, rows) = (w.div_ceil(16), h.div_ceil(8));
            let mut caches = [McuCache::new(), McuCache::new()];
            let mut copied_late = 0;
            let mut coded_late = 0;
            for frame in 0..24u64 {
                let mut rgb = vec![0u8; w * h * 3];
                let mut slots = vec![None; rows];
                for (row, slot) in slots.iter_mut().enumerate() {
                    let key = mix64(frame << 20 ^ row as u64);
                    let p = (key % 3) as usize;
                    let (a, b) = (8 * row * w * 3, ((8 * row + 8).min(h)) * w * 3);
                    rgb[a..b].copy_from_slice(&patterns[p][a..b]);
                    // Now and then a row of the background's patterns is not declared.
                    *slot = (!key.is_multiple_of(11)).then_some((row * 3 + p) as u32);
                }
                // Two rectangles of other content, moving from frame to frame.
                let over = test_image(w, h, 1000 + frame);
                let mut dirty = vec![false; rows * mcus];
                let rects = [
                    (
                        (frame as usize * 37) % w,
                        (frame as usize * 13) % h,
                        w / 3 + 1,
                        h / 4 + 1,
                    ),
                    ((w / 2 + frame as usize * 5) % w, h / 2, 9, 17),
                ];
                for (x0, y0, rw, rh) in rects {
                    let (x1, y1) = ((x0 + rw).min(w), (y0 + rh).min(h));
                    for y in y0..y1 {
                        rgb[(y * w + x0) * 3..(y * w + x1) * 3]
                            .copy_from_slice(&over[(y * w + x0) * 3..(y * w + x1) * 3]);
                    }
                    for row in y0 / 8..y1.div_ceil(8) {
                        for m in x0 / 16..x1.div_ceil(16) {
                            dirty[row * mcus + m] = true;
                        }
                    }
                }
                let mut plain = vec![0x5A];
                encode_rgb_422(&rgb, w as u32, h as u32, 90, &mut plain).unwrap();
                let plan = RowPlan {
                    slots: &slots,
                    dirty: &dirty,
                };
                for (k, cache) in caches.iter_mut().enumerate() {
                    let mut cached = vec![0x5A];
                    let mut run = || {
                        encode_rgb_422_cached(
                            &rgb,
                            w as u32,
                            h as u32,
                            90,
                            &mut cached,
                            &plan,
                            cache,
                        )
                    };
                    if k == 0 {
                        run().unwrap();
                    } else {
                        crate::simd::baseline(run).unwrap();
                    }
                    assert!(
                        cached == plain,
                        "{w}x{h}, frame {frame}, build {k}: the cached coding differs"
                    );
                    let counts = cache.take_counts();
                    assert_eq!(counts.coded + counts.copied, (rows * mcus) as u64);
                    if frame >= 12 && k == 0 {
                        copied_late += counts.copied;
                        coded_late += counts.coded;
                    }
                }
            }
            // (The rectangles cover most of the small images.)
            assert!(
                copied_late > if w >= 1280 { 2 * coded_late } else { 0 },
                "{w}x{h}: {copied_late} MCUs copied, {coded_late} coded once warm"
            );
            assert!(caches[0].kept_bytes() > 0);
            caches[0].clear();
            assert_eq!(caches[0].kept_bytes(), 0);
        }
    }

    #[test]
    fn a_row_plan_of_the_wrong_size_is_an_error() {
        let rgb = test_image(32, 16, 1);
        let mut out = Vec::new();
        let mut cache = McuCache::new();
        let slots = [None; 2];
        let dirty = [false; 3];
        let e = encode_rgb_422_cached(
            &rgb,
            32,
            16,
            90,
            &mut out,
            &RowPlan {
                slots: &slots,
                dirty: &dirty,
            },
            &mut cache,
        )
        .unwrap_err();
        assert!(e.to_string().contains("2 rows of 2 MCUs"), "{e}");
    }

    #[test]
    fn rejects_a_buffer_of_the_wrong_size() {
        let mut out = Vec::new();
        assert!(encode_rgb_422(&[0; 11], 2, 2, 90, &mut out).is_err());
        assert!(encode_rgb_422(&[], 0, 2, 90, &mut out).is_err());
    }
}
