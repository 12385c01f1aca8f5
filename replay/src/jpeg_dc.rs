//! An eighth-size decode of baseline JPEGs: every 8x8 block's DC coefficient, which is the
//! block's mean, converted to RGB. The Kinect colour of a cloud point is looked up in it.
//!
//! A cloud at the default stride has a point every 5-7 colour pixels, so the point's colour is
//! the mean of the 8x8 pixels (16x8 for 4:2:2 chroma) it falls in rather than one pixel of a
//! full decode: the colour of the patch the point stands for. Decoding in full spends most of
//! its time in the inverse DCT, chroma upsampling, colour conversion and writing 2.7 MB per
//! frame that the cloud then samples at 1 pixel in 40; this decode only walks the entropy-coded
//! data, skipping the AC coefficients' values: several symbols per table look-up where a 12-bit
//! prefix holds them whole (the decode is bound by the chain from one look-up to the next), one
//! at a time otherwise. Measured on the default session's Kinect frames
//! (1280x720, 4:2:2, a restart marker per MCU row): see `flexrec bench replay`'s cloud threads.
//! `zune-jpeg` (the full decoder) has no reduced-size output; `jpeg-decoder`'s `scale` decodes
//! every coefficient and starts worker threads per image (slower than `zune-jpeg`, measured).
//!
//! Handles baseline and extended sequential Huffman JPEGs with 8-bit samples, one interleaved
//! scan of one (grey) or three (YCbCr) components, any sampling factors, restart markers.
//! Anything else (progressive, arithmetic coding, 12-bit, CMYK, several scans) is
//! [`DcError::Unsupported`]: the caller decodes those in full.

use std::sync::Arc;

/// Why an image was not decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum DcError {
    /// A JPEG this decoder does not handle (the full decoder may).
    Unsupported(&'static str),
    /// A damaged stream.
    Corrupt(&'static str),
}

impl std::fmt::Display for DcError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DcError::Unsupported(what) => write!(f, "not supported by the 1/8 decode: {what}"),
            DcError::Corrupt(what) => write!(f, "damaged JPEG: {what}"),
        }
    }
}

/// The 1/8-size picture: `width` x `height` RGB pixels, one per 8x8 block of the full image
/// (`width = ceil(full_width / 8)`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct DcImage {
    pub(crate) full_width: u32,
    pub(crate) full_height: u32,
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) rgb: Vec<u8>,
}

/// A Huffman table: a 9-bit look-up for the short codes, canonical-code limits for the rest.
struct Huffman {
    /// Per 9-bit prefix: `(code length, symbol)`, length 0 for longer codes.
    fast: Vec<(u8, u8)>,
    /// For an AC table, per 9-bit prefix: the bits to skip (the code and the coefficient's
    /// value bits) and how many coefficients that covers (0: end of block), 0 bits for longer
    /// codes.
    skip: Vec<(u8, u8)>,
    /// For an AC table, per [`MULTI_BITS`]-bit prefix: the whole symbols (codes and value bits)
    /// it holds, skipped at once (see [`multi_entry`]); 0 where its first symbol is longer.
    multi: Vec<u16>,
    /// Per code length 1..=16: the largest code of that length + 1 (0 when none), the first
    /// code and the index of its symbol.
    max_code: [u32; 17],
    first_code: [u32; 17],
    first_index: [u16; 17],
    symbols: Vec<u8>,
}

const FAST_BITS: u32 = 9;
/// Bits of the multi-symbol skip table (two tables of 8 KiB stay in the L1 cache).
const MULTI_BITS: u32 = 12;
/// Larger images are left to the full decoder (the DC planes take 4 bytes per block).
const MAX_PIXELS: u64 = 64 << 20;

impl Huffman {
    fn new(counts: &[u8; 16], symbols: &[u8]) -> Result<Self, DcError> {
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        if total != symbols.len() || total > 256 {
            return Err(DcError::Corrupt("Huffman table size"));
        }
        let mut fast = vec![(0u8, 0u8); 1 << FAST_BITS];
        let (mut max_code, mut first_code, mut first_index) = ([0u32; 17], [0u32; 17], [0u16; 17]);
        let (mut code, mut index) = (0u32, 0usize);
        for len in 1..=16usize {
            let n = counts[len - 1] as usize;
            first_code[len] = code;
            first_index[len] = index as u16;
            for _ in 0..n {
                if code >= 1 << len {
                    return Err(DcError::Corrupt("Huffman code lengths"));
                }
                if len as u32 <= FAST_BITS {
                    let shift = FAST_BITS - len as u32;
                    for fill in 0..(1u32 << shift) {
                        fast[((code << shift) | fill) as usize] = (len as u8, symbols[index]);
                    }
                }
                code += 1;
                index += 1;
            }
            max_code[len] = if n > 0 { code } else { 0 };
            code <<= 1;
        }
        let skip = fast
            .iter()
            .map(|&(len, rs)| {
                let (run, size) = (rs >> 4, rs & 15);
                match (len, size, run) {
                    (0, _, _) => (0, 0),
                    (_, 0, 15) => (len, 16),
                    (_, 0, _) => (len, 0),
                    _ => (len + size, run + 1),
                }
            })
            .collect();
        let mut table = Self {
            fast,
            skip,
            multi: Vec::new(),
            max_code,
            first_code,
            first_index,
            symbols: symbols.to_vec(),
        };
        table.multi = (0..1u32 << MULTI_BITS)
            .map(|p| multi_entry(&table, p))
            .collect();
        Ok(table)
    }
}

/// The AC symbols at the start of the [`MULTI_BITS`]-bit pattern `p` that fit in it whole (each
/// a code and its value bits), up to and including an end of block: bits 0-4 the bits they
/// take (0: the first does not fit), bits 5-11 the coefficients they cover (a zero run of 16
/// covers 16), bit 15 set if the last one ends the block. Skipping them is what skipping them
/// one at a time through [`Huffman::skip`] and [`Bits::decode`] does, in one step: the chain from
/// one look-up to the next (shift, index, load) is what limits the decode.
fn multi_entry(table: &Huffman, p: u32) -> u16 {
    let (mut at, mut covers) = (0u32, 0u32);
    'symbols: loop {
        for len in 1..=16u32 {
            if at + len > MULTI_BITS {
                break 'symbols;
            }
            let code = (p >> (MULTI_BITS - at - len)) & ((1 << len) - 1);
            if code < table.max_code[len as usize] {
                let index = table.first_index[len as usize] as usize
                    + (code - table.first_code[len as usize]) as usize;
                let Some(&rs) = table.symbols.get(index) else {
                    break 'symbols;
                };
                let (run, size) = (u32::from(rs >> 4), u32::from(rs & 15));
                let cover = match (size, run) {
                    (0, 15) => 16,
                    (0, _) => 0,
                    _ => run + 1,
                };
                // No entry covers a whole block: the decode takes one only inside the block
                // (this also keeps a damaged table's one-bit codes from overflowing the field).
                if at + len + size > MULTI_BITS || covers + cover > 63 {
                    break 'symbols;
                }
                at += len + size;
                if cover == 0 {
                    return (at | covers << 5 | 1 << 15) as u16;
                }
                covers += cover;
                continue 'symbols;
            }
        }
        break;
    }
    (at | covers << 5) as u16
}

/// Tables a thread keeps built: a camera's JPEGs carry the same tables in every frame, and the
/// AC tables' multi-symbol look-ups take longer to build than a small frame to decode.
const CACHED_TABLES: usize = 8;

thread_local! {
    /// The tables built last on this thread, each with its DHT counts and symbols.
    static TABLES: std::cell::RefCell<Vec<(Vec<u8>, Arc<Huffman>)>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

impl Huffman {
    /// [`Huffman::new`], or the table this thread built last from the same counts and symbols.
    fn cached(counts: &[u8; 16], symbols: &[u8]) -> Result<Arc<Self>, DcError> {
        let key: Vec<u8> = counts.iter().chain(symbols).copied().collect();
        if let Some(table) = TABLES.with_borrow(|t| {
            t.iter()
                .find(|(k, _)| *k == key)
                .map(|(_, table)| table.clone())
        }) {
            return Ok(table);
        }
        let table = Arc::new(Self::new(counts, symbols)?);
        TABLES.with_borrow_mut(|t| {
            if t.len() == CACHED_TABLES {
                t.remove(0);
            }
            t.push((key, table.clone()));
        });
        Ok(table)
    }
}

/// Reads the entropy-coded segment: bytes with `FF 00` stuffing, up to the next marker.
struct Bits<'a> {
    data: &'a [u8],
    at: usize,
    acc: u64,
    bits: u32,
    /// A marker (or the end) was reached: zeros are fed from here on.
    stopped: bool,
}

impl<'a> Bits<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self {
            data,
            at: 0,
            acc: 0,
            bits: 0,
            stopped: false,
        }
    }

    #[inline(always)]
    fn fill(&mut self) {
        if self.bits > 56 {
            return;
        }
        // Eight bytes at once where none of them is FF (no stuffing, no marker).
        if !self.stopped
            && let Some(next) = self.data.get(self.at..self.at + 8)
        {
            let word = u64::from_be_bytes(next.try_into().unwrap_or([0xFF; 8]));
            let inverted = !word;
            let has_ff =
                inverted.wrapping_sub(0x0101_0101_0101_0101) & !inverted & 0x8080_8080_8080_8080
                    != 0;
            if !has_ff {
                let n = (64 - self.bits) / 8;
                self.acc |= (word >> (64 - 8 * n)) << (64 - self.bits - 8 * n);
                self.at += n as usize;
                self.bits += 8 * n;
                return;
            }
        }
        while self.bits <= 56 {
            let mut byte = 0u8;
            if !self.stopped {
                match self.data.get(self.at) {
                    Some(&0xFF) => match self.data.get(self.at + 1) {
                        Some(0x00) => {
                            byte = 0xFF;
                            self.at += 2;
                        }
                        _ => self.stopped = true,
                    },
                    Some(&b) => {
                        byte = b;
                        self.at += 1;
                    }
                    None => self.stopped = true,
                }
            }
            self.acc |= u64::from(byte) << (56 - self.bits);
            self.bits += 8;
        }
    }

    /// The next `n` (1..=16) bits.
    #[inline(always)]
    fn take(&mut self, n: u32) -> u32 {
        if self.bits < n {
            self.fill();
        }
        let v = (self.acc >> (64 - n)) as u32;
        self.acc <<= n;
        self.bits -= n;
        v
    }

    #[inline(always)]
    fn decode(&mut self, table: &Huffman) -> Result<u8, DcError> {
        if self.bits < 16 {
            self.fill();
        }
        let peek = (self.acc >> (64 - FAST_BITS)) as usize;
        let (len, symbol) = table.fast[peek];
        if len > 0 {
            self.acc <<= len;
            self.bits -= u32::from(len);
            return Ok(symbol);
        }
        let top = (self.acc >> 48) as u32;
        for len in (FAST_BITS as usize + 1)..=16 {
            let code = top >> (16 - len);
            if code < table.max_code[len] {
                let index =
                    table.first_index[len] as usize + (code - table.first_code[len]) as usize;
                self.acc <<= len;
                self.bits -= len as u32;
                return table
                    .symbols
                    .get(index)
                    .copied()
                    .ok_or(DcError::Corrupt("Huffman code"));
            }
        }
        Err(DcError::Corrupt("Huffman code"))
    }

    /// Drops the padding bits before a restart marker and moves past the marker.
    fn restart(&mut self) -> Result<(), DcError> {
        // Every byte of the interval has been read (what is left in the accumulator is its
        // last byte's padding, and zeros fed at the marker), so the marker is next.
        let mut at = self.at;
        while self.data.get(at) == Some(&0xFF) && self.data.get(at + 1) == Some(&0xFF) {
            at += 1;
        }
        match (self.data.get(at), self.data.get(at + 1)) {
            (Some(0xFF), Some(m)) if (0xD0..=0xD7).contains(m) => {
                self.at = at + 2;
                self.acc = 0;
                self.bits = 0;
                self.stopped = false;
                Ok(())
            }
            _ => Err(DcError::Corrupt("restart marker missing")),
        }
    }
}

#[derive(Clone, Copy)]
struct Component {
    id: u8,
    h: u32,
    v: u32,
    quant: usize,
    dc_table: usize,
    ac_table: usize,
}

fn u16_at(d: &[u8], at: usize) -> Result<usize, DcError> {
    match (d.get(at), d.get(at + 1)) {
        (Some(&a), Some(&b)) => Ok(usize::from(a) << 8 | usize::from(b)),
        _ => Err(DcError::Corrupt("truncated header")),
    }
}

/// Decodes every block's DC coefficient of `jpeg` into a 1/8-size RGB picture.
pub(crate) fn decode_dc(jpeg: &[u8]) -> Result<DcImage, DcError> {
    decode_dc_with(jpeg, true)
}

/// [`decode_dc`], skipping AC symbols several at a time (`multi`) or one at a time.
fn decode_dc_with(jpeg: &[u8], multi: bool) -> Result<DcImage, DcError> {
    if jpeg.get(..2) != Some(&[0xFF, 0xD8]) {
        return Err(DcError::Corrupt("no start-of-image marker"));
    }
    let mut quant = [[0u16; 64]; 4];
    let mut dc_tables: [Option<Arc<Huffman>>; 4] = [None, None, None, None];
    let mut ac_tables: [Option<Arc<Huffman>>; 4] = [None, None, None, None];
    let mut components: Vec<Component> = Vec::new();
    let (mut width, mut height) = (0u32, 0u32);
    let mut restart_interval = 0usize;
    let mut at = 2usize;
    loop {
        // Markers may be padded with FF bytes.
        while jpeg.get(at) == Some(&0xFF) && jpeg.get(at + 1) == Some(&0xFF) {
            at += 1;
        }
        let (Some(&0xFF), Some(&marker)) = (jpeg.get(at), jpeg.get(at + 1)) else {
            return Err(DcError::Corrupt("marker expected"));
        };
        at += 2;
        let len = u16_at(jpeg, at)?;
        let segment = jpeg
            .get(at + 2..at + len)
            .filter(|_| len >= 2)
            .ok_or(DcError::Corrupt("segment past the end"))?;
        match marker {
            0xC0 | 0xC1 => {
                if segment.first() != Some(&8) {
                    return Err(DcError::Unsupported("not 8-bit samples"));
                }
                height = u16_at(segment, 1)? as u32;
                width = u16_at(segment, 3)? as u32;
                let n = *segment.get(5).ok_or(DcError::Corrupt("frame header"))? as usize;
                if n != 1 && n != 3 {
                    return Err(DcError::Unsupported("neither grey nor three components"));
                }
                for i in 0..n {
                    let c = segment
                        .get(6 + 3 * i..9 + 3 * i)
                        .ok_or(DcError::Corrupt("frame header"))?;
                    let (h, v) = (u32::from(c[1] >> 4), u32::from(c[1] & 15));
                    if !(1..=4).contains(&h) || !(1..=4).contains(&v) || c[2] > 3 {
                        return Err(DcError::Corrupt("component sampling or table"));
                    }
                    components.push(Component {
                        id: c[0],
                        h,
                        v,
                        quant: usize::from(c[2]),
                        dc_table: 0,
                        ac_table: 0,
                    });
                }
                if width == 0 || height == 0 {
                    return Err(DcError::Unsupported("height given by a later marker"));
                }
                if u64::from(width) * u64::from(height) > MAX_PIXELS {
                    return Err(DcError::Unsupported("larger than 64 megapixels"));
                }
            }
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err(DcError::Unsupported(
                    "progressive, lossless or arithmetic coding",
                ));
            }
            0xC4 => {
                let mut s = segment;
                while !s.is_empty() {
                    let class_id = s[0];
                    let counts: [u8; 16] = s
                        .get(1..17)
                        .and_then(|c| c.try_into().ok())
                        .ok_or(DcError::Corrupt("Huffman table"))?;
                    let total: usize = counts.iter().map(|&c| c as usize).sum();
                    let symbols = s
                        .get(17..17 + total)
                        .ok_or(DcError::Corrupt("Huffman table"))?;
                    let table = Huffman::cached(&counts, symbols)?;
                    let slot = usize::from(class_id & 15);
                    if slot > 3 {
                        return Err(DcError::Corrupt("Huffman table id"));
                    }
                    match class_id >> 4 {
                        0 => dc_tables[slot] = Some(table),
                        1 => ac_tables[slot] = Some(table),
                        _ => return Err(DcError::Corrupt("Huffman table class")),
                    }
                    s = &s[17 + total..];
                }
            }
            0xDB => {
                let mut s = segment;
                while !s.is_empty() {
                    let (precision, slot) = (s[0] >> 4, usize::from(s[0] & 15));
                    if slot > 3 {
                        return Err(DcError::Corrupt("quantization table id"));
                    }
                    let size = if precision == 0 { 64 } else { 128 };
                    let values = s
                        .get(1..1 + size)
                        .ok_or(DcError::Corrupt("quantization table"))?;
                    // Only the DC entry (the first, in zig-zag order) is used.
                    quant[slot][0] = if precision == 0 {
                        u16::from(values[0])
                    } else {
                        u16::from(values[0]) << 8 | u16::from(values[1])
                    };
                    s = &s[1 + size..];
                }
            }
            0xDD => restart_interval = u16_at(segment, 0)?,
            // Adobe's marker: transform 0 means RGB (or CMYK) samples, not YCbCr.
            0xEE if segment.starts_with(b"Adobe") && segment.get(11) == Some(&0) => {
                return Err(DcError::Unsupported("Adobe RGB samples"));
            }
            0xDA => {
                let n = *segment.first().ok_or(DcError::Corrupt("scan header"))? as usize;
                if components.is_empty() {
                    return Err(DcError::Corrupt("scan before the frame header"));
                }
                if n != components.len() {
                    return Err(DcError::Unsupported("a scan of some of the components"));
                }
                for i in 0..n {
                    let c = segment
                        .get(1 + 2 * i..3 + 2 * i)
                        .ok_or(DcError::Corrupt("scan header"))?;
                    let comp = components
                        .iter_mut()
                        .find(|k| k.id == c[0])
                        .ok_or(DcError::Corrupt("scan names an unknown component"))?;
                    comp.dc_table = usize::from(c[1] >> 4);
                    comp.ac_table = usize::from(c[1] & 15);
                    if comp.dc_table > 3 || comp.ac_table > 3 {
                        return Err(DcError::Corrupt("scan table id"));
                    }
                }
                let data = jpeg.get(at + len..).unwrap_or(&[]);
                return decode_scan(
                    data,
                    width,
                    height,
                    &components,
                    &quant,
                    &dc_tables,
                    &ac_tables,
                    restart_interval,
                    multi,
                );
            }
            0xD9 => return Err(DcError::Corrupt("no scan")),
            _ => {}
        }
        at += len;
    }
}

#[allow(clippy::too_many_arguments)]
fn decode_scan(
    data: &[u8],
    width: u32,
    height: u32,
    components: &[Component],
    quant: &[[u16; 64]; 4],
    dc_tables: &[Option<Arc<Huffman>>; 4],
    ac_tables: &[Option<Arc<Huffman>>; 4],
    restart_interval: usize,
    multi: bool,
) -> Result<DcImage, DcError> {
    let h_max = components.iter().map(|c| c.h).max().unwrap_or(1);
    let v_max = components.iter().map(|c| c.v).max().unwrap_or(1);
    // A single-component scan is not interleaved: its blocks cover the image, one per 8x8.
    let single = components.len() == 1;
    let (mcu_w, mcu_h) = if single {
        (8, 8)
    } else {
        (8 * h_max, 8 * v_max)
    };
    let mcus_x = width.div_ceil(mcu_w) as usize;
    let mcus_y = height.div_ceil(mcu_h) as usize;
    let mut tables = Vec::with_capacity(components.len());
    for c in components {
        let dc = dc_tables[c.dc_table]
            .as_ref()
            .ok_or(DcError::Corrupt("scan uses a missing DC table"))?;
        let ac = ac_tables[c.ac_table]
            .as_ref()
            .ok_or(DcError::Corrupt("scan uses a missing AC table"))?;
        tables.push((dc, ac));
    }
    // DC planes, one value per block of each component.
    let blocks = |c: &Component| -> (u32, u32) { if single { (1, 1) } else { (c.h, c.v) } };
    let mut planes: Vec<Vec<i32>> = components
        .iter()
        .map(|c| {
            let (bh, bv) = blocks(c);
            vec![0i32; mcus_x * bh as usize * mcus_y * bv as usize]
        })
        .collect();
    let mut bits = Bits::new(data);
    let mut predictors = vec![0i32; components.len()];
    let total_mcus = mcus_x * mcus_y;
    for mcu in 0..total_mcus {
        if restart_interval > 0 && mcu > 0 && mcu % restart_interval == 0 {
            bits.restart()?;
            predictors.fill(0);
        }
        let (mx, my) = (mcu % mcus_x, mcu / mcus_x);
        for (ci, c) in components.iter().enumerate() {
            let (dc_table, ac_table) = tables[ci];
            let (bh, bv) = blocks(c);
            let plane_w = mcus_x * bh as usize;
            for by in 0..bv as usize {
                for bx in 0..bh as usize {
                    let size = u32::from(bits.decode(dc_table)?);
                    if size > 11 {
                        return Err(DcError::Corrupt("DC difference size"));
                    }
                    let diff = if size == 0 {
                        0
                    } else {
                        let v = bits.take(size) as i32;
                        if v < 1 << (size - 1) {
                            v - (1 << size) + 1
                        } else {
                            v
                        }
                    };
                    predictors[ci] += diff;
                    let row = my * bv as usize + by;
                    let col = mx * bh as usize + bx;
                    planes[ci][row * plane_w + col] = predictors[ci];
                    // The AC coefficients: decoded to be skipped.
                    let mut k = 1;
                    while k < 64 {
                        if bits.bits < 32 {
                            bits.fill();
                        }
                        // Several symbols at once, where they all lie inside the block (a
                        // block may end at its 63rd coefficient without an end of block).
                        if multi {
                            let e = ac_table.multi[(bits.acc >> (64 - MULTI_BITS)) as usize];
                            let (n, covers) = (u32::from(e & 0x1F), u32::from(e >> 5 & 0x7F));
                            if n > 0 && k + covers < 64 {
                                bits.acc <<= n;
                                bits.bits -= n;
                                if e & 0x8000 != 0 {
                                    break;
                                }
                                k += covers;
                                continue;
                            }
                        }
                        let (skip, covers) = ac_table.skip[(bits.acc >> (64 - FAST_BITS)) as usize];
                        if skip > 0 {
                            bits.acc <<= skip;
                            bits.bits -= u32::from(skip);
                            if covers == 0 {
                                break;
                            }
                            k += u32::from(covers);
                            continue;
                        }
                        let rs = bits.decode(ac_table)?;
                        let (run, s) = (u32::from(rs >> 4), u32::from(rs & 15));
                        if s == 0 {
                            if run != 15 {
                                break;
                            }
                            k += 16;
                            continue;
                        }
                        k += run + 1;
                        bits.take(s);
                    }
                    if k > 64 {
                        return Err(DcError::Corrupt("AC run past the block"));
                    }
                }
            }
        }
    }
    // Each output pixel is one 8x8 block of the full image.
    let (out_w, out_h) = (width.div_ceil(8) as usize, height.div_ceil(8) as usize);
    let mean = |ci: usize, x: usize, y: usize| -> i32 {
        let c = &components[ci];
        let (bh, bv) = blocks(c);
        let plane_w = mcus_x * bh as usize;
        let (px, py) = if single {
            (x, y)
        } else {
            (
                x * c.h as usize / h_max as usize,
                y * c.v as usize / v_max as usize,
            )
        };
        let dc = planes[ci][py.min(mcus_y * bv as usize - 1) * plane_w + px.min(plane_w - 1)];
        // The DC coefficient is eight times the block's mean, less the level shift.
        (dc * i32::from(quant[c.quant][0]) + 4).div_euclid(8) + 128
    };
    // Nearest, halves up (the same as `round` once clamped at 0): `f32::round` is a libm call on
    // baseline x86-64, a float-to-int conversion is one instruction.
    let clamp = |v: f32| (v + 0.5).clamp(0.0, 255.0) as u8;
    let mut rgb = Vec::with_capacity(out_w * out_h * 3);
    for y in 0..out_h {
        for x in 0..out_w {
            if components.len() == 1 {
                let l = mean(0, x, y).clamp(0, 255) as u8;
                rgb.extend_from_slice(&[l, l, l]);
            } else {
                let yy = mean(0, x, y) as f32;
                let cb = mean(1, x, y) as f32 - 128.0;
                let cr = mean(2, x, y) as f32 - 128.0;
                rgb.extend_from_slice(&[
                    clamp(yy + 1.402 * cr),
                    clamp(yy - 0.344_136 * cb - 0.714_136 * cr),
                    clamp(yy + 1.772 * cb),
                ]);
            }
        }
    }
    Ok(DcImage {
        full_width: width,
        full_height: height,
        width: out_w as u32,
        height: out_h as u32,
        rgb,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

    /// A picture with smooth gradients and, with `edges`, flat patches and a sharp edge.
    fn picture(w: usize, h: usize, edges: bool) -> Vec<u8> {
        let mut rgb = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                // The same gradient per pixel whatever the size.
                let (fx, fy) = (x as f32 / 320.0, y as f32 / 184.0);
                let px = if edges && (x / 37 + y / 29) % 5 == 0 {
                    [200, 40, 30]
                } else if edges && x > 2 * w / 3 {
                    [20, 90, 220]
                } else {
                    [
                        (255.0 * fx) as u8,
                        (180.0 * fy) as u8,
                        (120.0 + 100.0 * fx * fy) as u8,
                    ]
                };
                rgb.extend_from_slice(&px);
            }
        }
        rgb
    }

    fn encode(
        rgb: &[u8],
        w: u16,
        h: u16,
        sampling: SamplingFactor,
        restart: u16,
        grey: bool,
    ) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = Encoder::new(&mut out, 90);
        enc.set_sampling_factor(sampling);
        if restart > 0 {
            enc.set_restart_interval(restart);
        }
        if grey {
            let luma: Vec<u8> = rgb.chunks(3).map(|p| p[1]).collect();
            enc.encode(&luma, w, h, ColorType::Luma).unwrap();
        } else {
            enc.encode(rgb, w, h, ColorType::Rgb).unwrap();
        }
        out
    }

    /// Each 8x8 block's mean of the full decode.
    fn block_means(jpeg: &[u8]) -> (usize, usize, Vec<f64>) {
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(jpeg), opts);
        let full = dec.decode().unwrap();
        let info = dec.info().unwrap();
        let (w, h) = (info.width as usize, info.height as usize);
        let (bw, bh) = (w.div_ceil(8), h.div_ceil(8));
        let mut means = vec![0f64; bw * bh * 3];
        for by in 0..bh {
            for bx in 0..bw {
                let mut n = 0.0;
                let mut sum = [0f64; 3];
                for y in 8 * by..(8 * by + 8).min(h) {
                    for x in 8 * bx..(8 * bx + 8).min(w) {
                        for c in 0..3 {
                            sum[c] += f64::from(full[3 * (y * w + x) + c]);
                        }
                        n += 1.0;
                    }
                }
                for c in 0..3 {
                    means[3 * (by * bw + bx) + c] = sum[c] / n;
                }
            }
        }
        (bw, bh, means)
    }

    #[test]
    fn every_block_is_the_mean_of_the_full_decode() {
        // Sizes that are not whole MCUs; every sampling the lab's cameras and other encoders
        // use; with and without restart markers (the simulated cameras put one per MCU row).
        for (w, h) in [(320u16, 184u16), (97, 61)] {
            for (sampling, restart, grey, edges) in [
                (SamplingFactor::R_4_4_4, 0, false, true),
                (SamplingFactor::R_4_4_4, 5, true, true),
                (SamplingFactor::R_4_2_2, 0, false, false),
                (SamplingFactor::R_4_2_2, w.div_ceil(16), false, false),
                (SamplingFactor::R_4_2_0, 3, false, false),
                // Subsampled chroma at sharp colour edges: a chroma block's mean covers 16x8
                // pixels here, and the full decode interpolates it.
                (SamplingFactor::R_4_2_2, w.div_ceil(16), false, true),
            ] {
                let rgb = picture(w as usize, h as usize, edges);
                let jpeg = encode(&rgb, w, h, sampling, restart, grey);
                let dc = decode_dc(&jpeg).unwrap_or_else(|e| panic!("{sampling:?}: {e}"));
                let (bw, bh, means) = block_means(&jpeg);
                assert_eq!((dc.width as usize, dc.height as usize), (bw, bh));
                assert_eq!(
                    (dc.full_width, dc.full_height),
                    (u32::from(w), u32::from(h))
                );
                let diffs: Vec<f64> = dc
                    .rgb
                    .iter()
                    .zip(&means)
                    .map(|(&a, &b)| (f64::from(a) - b).abs())
                    .collect();
                let mean = diffs.iter().sum::<f64>() / diffs.len() as f64;
                let within =
                    diffs.iter().filter(|&&d| d <= 3.0).count() as f64 / diffs.len() as f64;
                // Subsampled chroma: its block mean covers 16x8 (16x16) pixels, which the
                // full decode interpolates; at sharp colour edges that differs most.
                let (mean_limit, within_limit) = match (sampling == SamplingFactor::R_4_4_4, edges)
                {
                    (true, _) => (1.0, 0.97),
                    (false, false) => (2.5, 0.7),
                    (false, true) => (8.0, 0.6),
                };
                assert!(
                    mean < mean_limit && within > within_limit,
                    "{w}x{h} {sampling:?} restart {restart} grey {grey} edges {edges}: mean |diff| {mean:.2}, {:.1}% within 3",
                    within * 100.0
                );
            }
        }
    }

    #[test]
    fn skipping_symbols_several_at_a_time_decodes_as_one_at_a_time() {
        // Noise of every strength (short codes, long codes, zero runs of 16, blocks that end at
        // their last coefficient) at qualities from coarse to none, every sampling: the same
        // picture both ways.
        let (w, h) = (97usize, 61usize);
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut noisy = |amplitude: u64| -> Vec<u8> {
            picture(w, h, true)
                .iter()
                .map(|&v| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    let n = (x >> 40) % (2 * amplitude + 1);
                    (u64::from(v) + n).saturating_sub(amplitude).min(255) as u8
                })
                .collect()
        };
        let mut cases = Vec::new();
        for amplitude in [0u64, 2, 8, 40, 128] {
            let rgb = noisy(amplitude);
            for quality in [50u8, 90, 100] {
                for sampling in [
                    SamplingFactor::R_4_4_4,
                    SamplingFactor::R_4_2_2,
                    SamplingFactor::R_4_2_0,
                ] {
                    let mut out = Vec::new();
                    let mut enc = Encoder::new(&mut out, quality);
                    enc.set_sampling_factor(sampling);
                    enc.set_restart_interval(7);
                    enc.encode(&rgb, w as u16, h as u16, ColorType::Rgb)
                        .unwrap();
                    cases.push((amplitude, quality, sampling, out));
                }
            }
        }
        for (amplitude, quality, sampling, jpeg) in &cases {
            let multi = decode_dc_with(jpeg, true);
            assert!(multi.is_ok(), "{multi:?}");
            assert_eq!(
                multi,
                decode_dc_with(jpeg, false),
                "noise {amplitude} quality {quality} {sampling:?}"
            );
        }
        // Damaged: never a panic, and where both decode it, the same picture. (Which error a
        // damaged stream gives may differ: a restart marker is looked for where the bytes read
        // ahead end, and the two read ahead differently.)
        let good = &cases[2 * 9 + 4].3;
        let mut both = 0;
        for at in 0..good.len() {
            let mut bad = good.clone();
            bad[at] ^= 0x5a;
            if let (Ok(a), Ok(b)) = (decode_dc_with(&bad, true), decode_dc_with(&bad, false)) {
                assert_eq!(a, b, "byte {at} flipped");
                both += 1;
            }
        }
        assert!(both > 0, "no damaged stream decoded");
    }

    #[test]
    fn a_table_seen_again_is_not_built_again() {
        let counts = [0u8, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D];
        let symbols: Vec<u8> = (1..=162).collect();
        let a = Huffman::cached(&counts, &symbols).unwrap();
        let b = Huffman::cached(&counts, &symbols).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        let mut other = symbols.clone();
        other.swap(0, 1);
        assert!(!Arc::ptr_eq(&a, &Huffman::cached(&counts, &other).unwrap()));
    }

    #[test]
    fn progressive_and_damaged_jpegs_are_refused_without_a_panic() {
        let rgb = picture(64, 48, true);
        let mut out = Vec::new();
        let mut enc = Encoder::new(&mut out, 90);
        enc.set_progressive(true);
        enc.encode(&rgb, 64, 48, ColorType::Rgb).unwrap();
        assert!(
            matches!(decode_dc(&out), Err(DcError::Unsupported(_))),
            "{:?}",
            decode_dc(&out).err()
        );
        let good = encode(&rgb, 64, 48, SamplingFactor::R_4_2_2, 2, false);
        assert!(decode_dc(&good).is_ok());
        // Every cut and a flipped byte at every position: an error or a picture, never a panic.
        for cut in 0..good.len() {
            let _ = decode_dc(&good[..cut]);
        }
        for at in 0..good.len() {
            let mut bad = good.clone();
            bad[at] ^= 0x5a;
            let _ = decode_dc(&bad);
        }
        assert!(decode_dc(b"not a jpeg").is_err());
    }
}
