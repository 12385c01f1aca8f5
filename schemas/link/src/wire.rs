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

use flexrec_bus::SampleHeader;
use std::borrow::Cow;

/// The magic that opens every sample.
pub const MAGIC: [u8; 4] = *b"FXL1";
/// Bytes before the payload.
pub const HEADER_LEN: usize = 45;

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
    /// The compressed payload does not decode.
    #[error("the compressed payload does not decode: {reason}")]
    Decompress {
        /// The decoder's message.
        reason: String,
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

/// The header and payload (decompressed) of a sample's wire form.
pub fn decode(bytes: &[u8]) -> Result<(SampleHeader, Cow<'_, [u8]>), WireError> {
    if bytes.len() < HEADER_LEN {
        return Err(WireError::Short { len: bytes.len() });
    }
    let magic: [u8; 4] = bytes[0..4].try_into().expect("4 bytes");
    if magic != MAGIC {
        return Err(WireError::Magic { found: magic });
    }
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    let body = &bytes[HEADER_LEN..];
    let payload: Cow<'_, [u8]> = match bytes[44] {
        0 => Cow::Borrowed(body),
        1 => Cow::Owned(lz4_flex::decompress_size_prepended(body).map_err(|e| {
            WireError::Decompress {
                reason: e.to_string(),
            }
        })?),
        2 => {
            let (len, packed) = body.split_at_checked(4).ok_or(WireError::Decompress {
                reason: "no length before the zstd frame".into(),
            })?;
            let len = u32::from_le_bytes(len.try_into().expect("4 bytes")) as usize;
            let out = zstd::bulk::decompress(packed, len).map_err(|e| WireError::Decompress {
                reason: e.to_string(),
            })?;
            if out.len() != len {
                return Err(WireError::Decompress {
                    reason: format!("{} bytes where the header says {len}", out.len()),
                });
            }
            Cow::Owned(out)
        }
        code => return Err(WireError::Compression { code }),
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

    #[test]
    fn a_sample_round_trips_with_every_header_field() {
        let payload = [0u8, 1, 0, 0, 42, 43];
        let bytes = encode(&header(), &payload);
        assert_eq!(bytes.len(), HEADER_LEN + payload.len());
        assert_eq!(&bytes[..4], b"FXL1");
        let (h, p) = decode(&bytes).unwrap();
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
        assert_eq!(decode(&bytes).unwrap().1.len(), 0);
        assert_eq!(
            decode(&bytes[..HEADER_LEN - 1]),
            Err(WireError::Short {
                len: HEADER_LEN - 1
            })
        );
        let mut foreign = bytes.clone();
        foreign[0] = b'X';
        assert!(matches!(decode(&foreign), Err(WireError::Magic { .. })));
    }

    #[test]
    fn compressed_payloads_decode_to_the_bytes_sent_and_broken_ones_are_errors() {
        let payload: Vec<u8> = (0..50_000u32).map(|i| (i / 7 % 251) as u8).collect();
        for c in [LinkCompression::Lz4, LinkCompression::Zstd] {
            let mut bytes = Vec::new();
            encode_into(&header(), &payload, c, &mut bytes);
            assert!(
                bytes.len() < payload.len() / 2,
                "{c:?}: {} bytes",
                bytes.len()
            );
            let (h, p) = decode(&bytes).unwrap();
            assert_eq!(&*p, &payload[..], "{c:?}");
            assert_eq!(h.payload_len, payload.len() as u64);
            bytes.truncate(bytes.len() - 10);
            assert!(
                matches!(decode(&bytes), Err(WireError::Decompress { .. })),
                "{c:?}"
            );
        }
        let mut bytes = encode(&header(), b"x");
        bytes[44] = 9;
        assert_eq!(decode(&bytes), Err(WireError::Compression { code: 9 }));
    }
}
