//! One bus sample on the wire: the bus header's fields, little-endian, then the payload bytes
//! exactly as the device wrote them into shared memory.
//!
//! | bytes | field |
//! | --- | --- |
//! | 0..4 | magic `FXL1` |
//! | 4..12 | `seq` (u64) |
//! | 12..20 | `device_time_ns` (i64) |
//! | 20..28 | `log_time_ns` (i64) |
//! | 28..32 | `flags` (u32) |
//! | 32..36 | `source_seq` (u32) |
//! | 36..44 | `publish_wall_ns` (i64), the sending host's wall clock at the bus publish |
//! | 44 | the payload's compression on the link: 0 none, 1 LZ4 block, 2 zstd |
//! | 45.. | payload: as the device wrote it, or compressed with its length (u32) first |
//!
//! Every length in a sample is the sender's claim, and a peer that can reach the link can claim
//! anything: [`decode`] takes the largest payload the topic carries (the catalogue's, with
//! [`MAX_PAYLOAD_LEN`] over every topic) and refuses a payload or a decompressed length above it
//! before anything is allocated. Decompression goes through
//! [`flexrec_schemas::decompress`], the bounded decoder the MCAP reader and `doctor` use: a
//! payload decodes to exactly the length it claims or is refused.

use flexrec_bus::SampleHeader;
use flexrec_schemas::decompress::{Codec, DecompressError};
use std::borrow::Cow;

/// The magic that opens every sample.
pub const MAGIC: [u8; 4] = *b"FXL1";
/// Bytes before the payload.
pub const HEADER_LEN: usize = 45;
/// The largest payload any topic may carry (256 MiB, about 80 times the catalogue's largest
/// message, a 1280x800 RGB image): the bound of a topic whose own bound is larger.
pub const MAX_PAYLOAD_LEN: usize = 256 << 20;
/// Room for zenoh's own framing of one sample (its key expression, attachments, fragment
/// headers) on top of [`max_encoded_len`], in [`max_message_len`].
const ZENOH_FRAMING: usize = 64 << 10;

/// The longest wire form of a payload of up to `max_payload` bytes, whatever its compression
/// (compression can make incompressible bytes a little longer).
pub fn max_encoded_len(max_payload: usize) -> usize {
    let lz4 = lz4_flex::block::get_maximum_output_size(max_payload);
    let zstd = zstd::compress_bound(max_payload);
    HEADER_LEN + 4 + lz4.max(zstd).max(max_payload)
}

/// The zenoh message size (`transport/link/rx/max_message_size`, see
/// [`LinkConfig::max_message_bytes`](crate::LinkConfig::max_message_bytes)) that carries every
/// sample of payloads up to `max_payload` bytes: [`max_encoded_len`] and zenoh's framing.
pub fn max_message_len(max_payload: usize) -> usize {
    max_encoded_len(max_payload).saturating_add(ZENOH_FRAMING)
}

/// How a payload crosses the link: source compression for streams that cross hosts, decoded
/// back before the sample reaches the recorder's bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LinkCompression {
    /// As the device wrote it.
    #[default]
    None,
    /// LZ4 block (fast; for depth and raw images).
    Lz4,
    /// zstd at level 1 (smaller, slower).
    Zstd,
}

impl LinkCompression {
    fn code(self) -> u8 {
        match self {
            LinkCompression::None => 0,
            LinkCompression::Lz4 => 1,
            LinkCompression::Zstd => 2,
        }
    }
}

/// Why bytes received are not a sample.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Fewer bytes than a header.
    #[error("{len} bytes, shorter than the {HEADER_LEN}-byte sample header")]
    Short {
        /// Bytes received.
        len: usize,
    },
    /// The magic is not `FXL1`.
    #[error("bad magic {found:02x?} (expected \"FXL1\")")]
    Magic {
        /// The first four bytes.
        found: [u8; 4],
    },
    /// A compression code this build does not know.
    #[error("unknown payload compression {code}")]
    Compression {
        /// The code.
        code: u8,
    },
    /// The payload, or the length a compressed one claims, is larger than the topic carries;
    /// nothing was decompressed.
    #[error("a payload of {claimed} bytes, more than the {max} this topic carries")]
    TooLarge {
        /// Its length, or the decompressed length it claims.
        claimed: u64,
        /// The bound it was checked against.
        max: usize,
    },
    /// A compressed payload without the 4-byte length before it.
    #[error("{len} payload bytes, too few for the length of a compressed payload")]
    NoLength {
        /// Payload bytes received.
        len: usize,
    },
    /// The compressed payload does not decode to the length it claims.
    #[error("the compressed payload does not decode: {source}")]
    Decompress {
        /// The bounded decoder's finding.
        source: DecompressError,
    },
}

/// Appends the wire form of `header` (its `payload_len` is replaced by `payload.len()`) and
/// `payload`, compressed as `compression` says, to `out`.
pub fn encode_into(
    header: &SampleHeader,
    payload: &[u8],
    compression: LinkCompression,
    out: &mut Vec<u8>,
) {
    out.reserve(HEADER_LEN + payload.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&header.seq.to_le_bytes());
    out.extend_from_slice(&header.device_time_ns.to_le_bytes());
    out.extend_from_slice(&header.log_time_ns.to_le_bytes());
    out.extend_from_slice(&header.flags.to_le_bytes());
    out.extend_from_slice(&header.source_seq.to_le_bytes());
    out.extend_from_slice(&header.publish_wall_ns.to_le_bytes());
    out.push(compression.code());
    match compression {
        LinkCompression::None => out.extend_from_slice(payload),
        LinkCompression::Lz4 => out.extend_from_slice(&lz4_flex::compress_prepend_size(payload)),
        LinkCompression::Zstd => {
            out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
            let packed = zstd::bulk::compress(payload, 1).expect("zstd compresses into a Vec");
            out.extend_from_slice(&packed);
        }
    }
}

/// The wire form of one sample, uncompressed.
pub fn encode(header: &SampleHeader, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    encode_into(header, payload, LinkCompression::None, &mut out);
    out
}

/// The header and payload (decompressed) of a sample's wire form, whose payload may be at most
/// `max_len` bytes (the topic's largest message; [`MAX_PAYLOAD_LEN`] if that is less). A payload
/// over it, or a compressed one that claims more, is refused before anything is allocated; a
/// compressed payload must decode to exactly the length it claims.
pub fn decode(bytes: &[u8], max_len: usize) -> Result<(SampleHeader, Cow<'_, [u8]>), WireError> {
    if bytes.len() < HEADER_LEN {
        return Err(WireError::Short { len: bytes.len() });
    }
    let magic: [u8; 4] = bytes[0..4].try_into().expect("4 bytes");
    if magic != MAGIC {
        return Err(WireError::Magic { found: magic });
    }
    let max = max_len.min(MAX_PAYLOAD_LEN);
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    let body = &bytes[HEADER_LEN..];
    let codec = match bytes[44] {
        0 => None,
        1 => Some(Codec::Lz4Block),
        2 => Some(Codec::Zstd),
        code => return Err(WireError::Compression { code }),
    };
    let payload: Cow<'_, [u8]> = match codec {
        None => {
            if body.len() > max {
                return Err(WireError::TooLarge {
                    claimed: body.len() as u64,
                    max,
                });
            }
            Cow::Borrowed(body)
        }
        Some(codec) => {
            let (len, packed) = body
                .split_at_checked(4)
                .ok_or(WireError::NoLength { len: body.len() })?;
            let claimed = u64::from(u32::from_le_bytes(len.try_into().expect("4 bytes")));
            let out = flexrec_schemas::decompress::decompress(codec, packed, claimed, max as u64)
                .map_err(|e| match e {
                DecompressError::TooLarge { claimed, .. } => WireError::TooLarge { claimed, max },
                source => WireError::Decompress { source },
            })?;
            Cow::Owned(out)
        }
    };
    let header = SampleHeader {
        seq: u64_at(4),
        device_time_ns: u64_at(12) as i64,
        log_time_ns: u64_at(20) as i64,
        payload_len: payload.len() as u64,
        flags: u32_at(28),
        source_seq: u32_at(32),
        publish_wall_ns: u64_at(36) as i64,
    };
    Ok((header, payload))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counts the bytes the current thread allocates (the test binary's allocator), to show
    /// that a refused claim allocates nothing for it.
    mod counting {
        use std::alloc::{GlobalAlloc, Layout, System};
        use std::cell::Cell;

        thread_local! {
            static ALLOCATED: Cell<usize> = const { Cell::new(0) };
        }

        fn count(bytes: usize) {
            // `try_with`: nothing is counted while the thread's locals are torn down.
            let _ = ALLOCATED.try_with(|a| a.set(a.get().saturating_add(bytes)));
        }

        /// `System`, counting what each thread allocates.
        pub struct Counting;

        // SAFETY: every method hands its arguments to `System` unchanged and returns what it
        // returns, so `System`'s guarantees are this allocator's; the count is a thread-local
        // `Cell` with a const initialiser and no destructor, which never allocates itself.
        #[allow(unsafe_code)]
        unsafe impl GlobalAlloc for Counting {
            unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
                count(layout.size());
                // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which is `System`'s.
                unsafe { System.alloc(layout) }
            }
            unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
                count(layout.size());
                // SAFETY: as for `alloc`.
                unsafe { System.alloc_zeroed(layout) }
            }
            unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
                // SAFETY: `ptr` came from this allocator, that is from `System`, with `layout`.
                unsafe { System.dealloc(ptr, layout) }
            }
            unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
                count(new_size);
                // SAFETY: `ptr` came from `System` with `layout`; the caller upholds the rest of
                // `GlobalAlloc::realloc`'s contract.
                unsafe { System.realloc(ptr, layout, new_size) }
            }
        }

        #[global_allocator]
        static GLOBAL: Counting = Counting;

        /// What `f` returns and the bytes this thread allocated while it ran.
        pub fn allocated_by<T>(f: impl FnOnce() -> T) -> (T, usize) {
            let before = ALLOCATED.with(Cell::get);
            let out = f();
            (out, ALLOCATED.with(Cell::get) - before)
        }
    }
    use counting::allocated_by;

    fn header() -> SampleHeader {
        SampleHeader {
            seq: 0x0102_0304_0506_0708,
            device_time_ns: -5,
            log_time_ns: 1_700_000_000_123_456_789,
            payload_len: 999,
            flags: 0x0003_0001,
            source_seq: 77,
            publish_wall_ns: 1_700_000_000_000_000_001,
        }
    }

    /// A compressible payload (a depth-image-like ramp).
    fn payload() -> Vec<u8> {
        (0..50_000u32).map(|i| (i / 7 % 251) as u8).collect()
    }

    const ALL: [LinkCompression; 3] = [
        LinkCompression::None,
        LinkCompression::Lz4,
        LinkCompression::Zstd,
    ];

    /// The wire form of `payload` as `compression` gives it.
    fn encoded(payload: &[u8], compression: LinkCompression) -> Vec<u8> {
        let mut out = Vec::new();
        encode_into(&header(), payload, compression, &mut out);
        out
    }

    /// A sample of compression `code` whose body is the length `claimed` and then `packed`.
    fn claiming(code: u8, claimed: u32, packed: &[u8]) -> Vec<u8> {
        let mut bytes = encode(&header(), &[]);
        bytes[44] = code;
        bytes.extend_from_slice(&claimed.to_le_bytes());
        bytes.extend_from_slice(packed);
        bytes
    }

    #[test]
    fn a_sample_round_trips_with_every_header_field() {
        let payload = [0u8, 1, 0, 0, 42, 43];
        let bytes = encode(&header(), &payload);
        assert_eq!(bytes.len(), HEADER_LEN + payload.len());
        assert_eq!(&bytes[..4], b"FXL1");
        let (h, p) = decode(&bytes, payload.len()).unwrap();
        assert_eq!(&*p, &payload);
        assert_eq!(
            h,
            SampleHeader {
                payload_len: payload.len() as u64,
                ..header()
            }
        );
    }

    #[test]
    fn an_empty_payload_is_a_sample_and_short_or_foreign_bytes_are_not() {
        let bytes = encode(&header(), &[]);
        assert_eq!(decode(&bytes, 0).unwrap().1.len(), 0);
        assert_eq!(
            decode(&bytes[..HEADER_LEN - 1], 1 << 20),
            Err(WireError::Short {
                len: HEADER_LEN - 1
            })
        );
        let mut foreign = bytes.clone();
        foreign[0] = b'X';
        assert!(matches!(
            decode(&foreign, 1 << 20),
            Err(WireError::Magic { .. })
        ));
        let mut bytes = encode(&header(), b"x");
        bytes[44] = 9;
        assert_eq!(
            decode(&bytes, 1 << 20),
            Err(WireError::Compression { code: 9 })
        );
    }

    #[test]
    fn honest_samples_round_trip_in_every_compression_up_to_the_bound() {
        let payload = payload();
        for c in ALL {
            let bytes = encoded(&payload, c);
            if c != LinkCompression::None {
                assert!(
                    bytes.len() < payload.len() / 2,
                    "{c:?}: {} bytes",
                    bytes.len()
                );
            }
            assert!(bytes.len() <= max_encoded_len(payload.len()), "{c:?}");
            // The bound is inclusive; one byte less refuses the sample.
            let (h, p) = decode(&bytes, payload.len()).unwrap();
            assert_eq!(&*p, &payload[..], "{c:?}");
            assert_eq!(
                h,
                SampleHeader {
                    payload_len: payload.len() as u64,
                    ..header()
                },
                "{c:?}"
            );
            assert_eq!(
                decode(&bytes, payload.len() - 1),
                Err(WireError::TooLarge {
                    claimed: payload.len() as u64,
                    max: payload.len() - 1
                }),
                "{c:?}"
            );
            // Incompressible bytes, empty and one-byte payloads too.
            let mut x = 0x9E37_79B9_7F4A_7C15u64;
            let noise: Vec<u8> = (0..4096)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 24) as u8
                })
                .collect();
            for p in [&noise[..], &[], &[7]] {
                let bytes = encoded(p, c);
                assert!(bytes.len() <= max_encoded_len(p.len()), "{c:?}");
                assert_eq!(&*decode(&bytes, p.len()).unwrap().1, p, "{c:?}");
            }
        }
        assert!(max_message_len(1 << 20) > max_encoded_len(1 << 20));
    }

    #[test]
    fn a_decompression_bomb_is_refused_without_allocating_for_it() {
        // A claim of 4 GiB in front of a few bytes, against a topic of 1 MiB and against no
        // bound of its own (the global cap).
        for code in [1u8, 2] {
            let bomb = claiming(code, u32::MAX, &[0, 1, 2, 3]);
            let (got, allocated) = allocated_by(|| decode(&bomb, 1 << 20));
            assert_eq!(
                got,
                Err(WireError::TooLarge {
                    claimed: u64::from(u32::MAX),
                    max: 1 << 20
                }),
                "code {code}"
            );
            assert!(allocated < 1024, "code {code}: {allocated} bytes allocated");
            let (got, allocated) = allocated_by(|| decode(&bomb, usize::MAX));
            assert_eq!(
                got,
                Err(WireError::TooLarge {
                    claimed: u64::from(u32::MAX),
                    max: MAX_PAYLOAD_LEN
                }),
                "code {code}"
            );
            assert!(allocated < 1024, "code {code}: {allocated} bytes allocated");
        }
        // A real bomb: 64 MiB of zeros in a few hundred kilobytes (LZ4) or bytes (zstd). Told
        // honestly it is over the bound; told as 1 MiB, decoding stops one byte past it.
        let zeros = vec![0u8; 64 << 20];
        for c in [LinkCompression::Lz4, LinkCompression::Zstd] {
            let bytes = encoded(&zeros, c);
            assert!(bytes.len() < 300_000, "{c:?}: {} bytes", bytes.len());
            let (got, allocated) = allocated_by(|| decode(&bytes, 1 << 20));
            assert_eq!(
                got,
                Err(WireError::TooLarge {
                    claimed: 64 << 20,
                    max: 1 << 20
                }),
                "{c:?}"
            );
            assert!(allocated < 1024, "{c:?}: {allocated} bytes allocated");
            let mut lying = bytes.clone();
            lying[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&(1u32 << 20).to_le_bytes());
            let (got, allocated) = allocated_by(|| decode(&lying, 1 << 20));
            assert!(
                matches!(
                    got,
                    Err(WireError::Decompress {
                        source: DecompressError::Longer { .. }
                    })
                ),
                "{c:?}: {got:?}"
            );
            // The claimed megabyte (an eighth more for a reused buffer) and the decoder's state.
            assert!(
                allocated < (1 << 20) * 5 / 4 + (1 << 18),
                "{c:?}: {allocated} bytes allocated"
            );
        }
    }

    #[test]
    fn a_length_other_than_the_payload_is_refused() {
        let payload = payload();
        for c in [LinkCompression::Lz4, LinkCompression::Zstd] {
            let bytes = encoded(&payload, c);
            for claimed in [
                0,
                1,
                payload.len() - 1,
                payload.len() + 1,
                2 * payload.len(),
            ] {
                let mut lying = bytes.clone();
                lying[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&(claimed as u32).to_le_bytes());
                let got = decode(&lying, 1 << 20);
                let Err(WireError::Decompress { source }) = &got else {
                    panic!("{c:?}, {claimed} claimed: {got:?}");
                };
                let expected_kind = if claimed < payload.len() {
                    matches!(source, DecompressError::Longer { .. })
                } else {
                    matches!(
                        source,
                        DecompressError::Shorter { .. } | DecompressError::Implausible { .. }
                    )
                };
                assert!(expected_kind, "{c:?}, {claimed} claimed: {source}");
            }
        }
    }

    #[test]
    fn truncated_samples_are_refused() {
        let payload = payload();
        for c in ALL {
            let bytes = encoded(&payload, c);
            for cut in 0..HEADER_LEN {
                assert_eq!(
                    decode(&bytes[..cut], 1 << 20),
                    Err(WireError::Short { len: cut }),
                    "{c:?}"
                );
            }
            if c == LinkCompression::None {
                // An uncompressed payload has no length on the wire: what is cut off shows in
                // its message (the downlink checks every payload against its topic's type).
                continue;
            }
            for cut in HEADER_LEN..HEADER_LEN + 4 {
                assert_eq!(
                    decode(&bytes[..cut], 1 << 20),
                    Err(WireError::NoLength {
                        len: cut - HEADER_LEN
                    }),
                    "{c:?}"
                );
            }
            for cut in (HEADER_LEN + 4..bytes.len())
                .step_by(97)
                .chain([bytes.len() - 1])
            {
                let got = decode(&bytes[..cut], 1 << 20);
                assert!(
                    matches!(got, Err(WireError::Decompress { .. })),
                    "{c:?} cut at {cut} of {}: {got:?}",
                    bytes.len()
                );
            }
        }
    }
}
