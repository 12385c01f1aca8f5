//! Bounded decompression of bytes from outside the process: the chunks of a file the MCAP reader
//! and `doctor` open, and the payloads a peer sends over the link, through one function.
//!
//! The length that comes with compressed data (a chunk header's `uncompressed_size`, the length
//! in front of a link payload) is the writer's claim, so:
//!
//! - a claim above the caller's bound is refused before anything is allocated for it
//!   ([`DecompressError::TooLarge`]);
//! - an LZ4 claim of more than the compressed bytes can expand to ([`LZ4_MAX_RATIO`] times) is
//!   refused before anything is allocated for it ([`DecompressError::Implausible`]);
//! - the output goes into a buffer of the claimed length (plus one byte for zstd, or a reused
//!   buffer's capacity if that is larger) and no further, so data that decodes to more or less
//!   than claimed is an error ([`DecompressError::Longer`], [`DecompressError::Shorter`]),
//!   never a larger buffer. zstd decodes in one pass straight
//!   into that buffer: the frame header's content size and window size, second and third
//!   claims, decide no allocation (a streaming decoder would allocate the declared window, up
//!   to 128 MiB). The buffer is reserved, not written, before decoding: memory the output does
//!   not reach is address space, not resident memory.
//!
//! What passes is exactly the claimed number of bytes, so a caller needs no length check of its
//! own.

use std::io::Read;

/// LZ4 (block or frame) expands a byte to at most this many: a match length grows by at most 255
/// per input byte, a literal is copied once.
pub const LZ4_MAX_RATIO: u64 = 255;

/// How bytes are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Codec {
    /// Not compressed: the bytes as they are.
    None,
    /// The LZ4 frame format (an MCAP chunk's `lz4`).
    Lz4Frame,
    /// One raw LZ4 block, whose length is not in the data (the link's LZ4 payloads).
    Lz4Block,
    /// zstd frames (an MCAP chunk's `zstd`, the link's zstd payloads).
    Zstd,
}

impl Codec {
    /// The codec of an MCAP chunk's `compression` field (`""`, `lz4`, `zstd`).
    pub fn of_mcap(compression: &str) -> Result<Self, DecompressError> {
        match compression {
            "" => Ok(Codec::None),
            "lz4" => Ok(Codec::Lz4Frame),
            "zstd" => Ok(Codec::Zstd),
            other => Err(DecompressError::Unknown {
                name: other.to_string(),
            }),
        }
    }
}

impl std::fmt::Display for Codec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Codec::None => "uncompressed",
            Codec::Lz4Frame => "lz4",
            Codec::Lz4Block => "lz4 block",
            Codec::Zstd => "zstd",
        })
    }
}

/// Why compressed bytes did not give the claimed number of bytes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecompressError {
    /// The claim is above the caller's bound; nothing was decompressed.
    #[error("claims {claimed} decompressed bytes, more than the {limit} allowed")]
    TooLarge {
        /// The claimed length.
        claimed: u64,
        /// The bound.
        limit: u64,
    },
    /// More is claimed than the compressed bytes can expand to; nothing was decompressed.
    #[error("{codec} data of {compressed} bytes cannot decompress to the {claimed} bytes claimed")]
    Implausible {
        /// The codec.
        codec: Codec,
        /// Compressed length.
        compressed: usize,
        /// The claimed length.
        claimed: u64,
    },
    /// The data decodes to more than claimed (the rest was not decoded).
    #[error("{codec} data decompresses to more than the {claimed} bytes claimed")]
    Longer {
        /// The codec.
        codec: Codec,
        /// The claimed length.
        claimed: u64,
    },
    /// The data decodes to less than claimed.
    #[error("{codec} data decompresses to {actual} bytes, not the {claimed} claimed")]
    Shorter {
        /// The codec.
        codec: Codec,
        /// What it decoded to.
        actual: u64,
        /// The claimed length.
        claimed: u64,
    },
    /// The decoder failed (corrupt or truncated data).
    #[error("{codec} decompression failed: {reason}")]
    Corrupt {
        /// The codec.
        codec: Codec,
        /// The decoder's message.
        reason: String,
    },
    /// No room for the claimed length (the allocator refused it); nothing was decompressed.
    #[error("cannot reserve {claimed} bytes to decompress into")]
    NoMemory {
        /// The claimed length.
        claimed: u64,
    },
    /// A compression this build does not read.
    #[error("unknown compression {name:?}")]
    Unknown {
        /// Its name.
        name: String,
    },
}

/// `data` decompressed as `codec` into a new buffer: exactly `claimed` bytes, or an error. A
/// claim above `limit` is refused before anything is allocated.
pub fn decompress(
    codec: Codec,
    data: &[u8],
    claimed: u64,
    limit: u64,
) -> Result<Vec<u8>, DecompressError> {
    let mut out = Vec::new();
    decompress_into(codec, data, claimed, limit, &mut out)?;
    Ok(out)
}

/// [`decompress`] into `out`, its contents replaced: a buffer reused from chunk to chunk is
/// neither zero-filled again nor faulted in again by the kernel. On an error `out` holds at most
/// what was decoded before it was found, and is not grown for a refused claim.
pub fn decompress_into(
    codec: Codec,
    data: &[u8],
    claimed: u64,
    limit: u64,
    out: &mut Vec<u8>,
) -> Result<(), DecompressError> {
    if claimed > limit {
        return Err(DecompressError::TooLarge { claimed, limit });
    }
    let Ok(len) = usize::try_from(claimed) else {
        return Err(DecompressError::TooLarge {
            claimed,
            limit: usize::MAX as u64,
        });
    };
    let corrupt = |e: &dyn std::fmt::Display| DecompressError::Corrupt {
        codec,
        reason: e.to_string(),
    };
    match codec {
        Codec::None => {
            if data.len() != len {
                out.clear();
                return Err(length_error(codec, data.len(), claimed));
            }
            out.clear();
            out.extend_from_slice(data);
            Ok(())
        }
        Codec::Lz4Block => {
            if claimed > (data.len() as u64).saturating_mul(LZ4_MAX_RATIO) {
                return Err(DecompressError::Implausible {
                    codec,
                    compressed: data.len(),
                    claimed,
                });
            }
            // A block has no length of its own: the decoder writes into the claimed length only
            // and fails when the output does not fit.
            resize_for(out, len);
            match lz4_flex::block::decompress_into(data, out) {
                Ok(n) if n == len => Ok(()),
                Ok(n) => {
                    out.truncate(n);
                    Err(length_error(codec, n, claimed))
                }
                Err(lz4_flex::block::DecompressError::OutputTooSmall { .. }) => {
                    Err(DecompressError::Longer { codec, claimed })
                }
                Err(e) => {
                    out.clear();
                    Err(corrupt(&e))
                }
            }
        }
        Codec::Lz4Frame => {
            if claimed > (data.len() as u64).saturating_mul(LZ4_MAX_RATIO) {
                return Err(DecompressError::Implausible {
                    codec,
                    compressed: data.len(),
                    claimed,
                });
            }
            let decoder = lz4::Decoder::new(data).map_err(|e| corrupt(&e))?;
            read_exactly(codec, decoder, len, out)
        }
        Codec::Zstd => {
            // One pass into `out`'s spare capacity, which bounds the output: at least `len + 1`
            // bytes, so exactly `len` bytes decoded is told from more.
            out.clear();
            if out.capacity() <= len {
                // Dropped first rather than grown (which would copy what it held).
                *out = Vec::new();
                out.try_reserve_exact(len + 1)
                    .map_err(|_| DecompressError::NoMemory { claimed })?;
            }
            let mut dctx =
                zstd::zstd_safe::DCtx::try_create().ok_or(DecompressError::NoMemory { claimed })?;
            match dctx.decompress(out, data) {
                Ok(n) if n == len => Ok(()),
                Ok(n) => {
                    out.clear();
                    Err(length_error(codec, n, claimed))
                }
                Err(code) => {
                    out.clear();
                    let too_small =
                        zstd::zstd_safe::zstd_sys::ZSTD_ErrorCode::ZSTD_error_dstSize_tooSmall;
                    if zstd::zstd_safe::is_error_kind(code, too_small) {
                        Err(DecompressError::Longer { codec, claimed })
                    } else {
                        Err(corrupt(&zstd::zstd_safe::get_error_name(code)))
                    }
                }
            }
        }
    }
}

/// `out` resized to `len` bytes (zero-filled only where it grows): a reused buffer too small
/// for `len` is started afresh, with room for somewhat larger data still to come, instead of
/// growing (which would copy its old contents first).
fn resize_for(out: &mut Vec<u8>, len: usize) {
    if out.capacity() < len {
        out.clear();
        out.reserve_exact(len.saturating_add(len / 8));
    }
    out.resize(len, 0);
}

fn length_error(codec: Codec, actual: usize, claimed: u64) -> DecompressError {
    if actual as u64 > claimed {
        DecompressError::Longer { codec, claimed }
    } else {
        DecompressError::Shorter {
            codec,
            actual: actual as u64,
            claimed,
        }
    }
}

/// Reads exactly `len` bytes of `decoder` into `out`, then checks that nothing follows: at most
/// `len + 1` bytes are ever decoded.
fn read_exactly(
    codec: Codec,
    mut decoder: impl Read,
    len: usize,
    out: &mut Vec<u8>,
) -> Result<(), DecompressError> {
    let corrupt = |e: std::io::Error| DecompressError::Corrupt {
        codec,
        reason: e.to_string(),
    };
    resize_for(out, len);
    let mut filled = 0;
    while filled < len {
        match decoder.read(&mut out[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                out.truncate(filled);
                return Err(corrupt(e));
            }
        }
    }
    out.truncate(filled);
    if filled < len {
        return Err(length_error(codec, filled, len as u64));
    }
    let mut more = [0u8; 1];
    loop {
        match decoder.read(&mut more) {
            Ok(0) => return Ok(()),
            Ok(_) => {
                return Err(DecompressError::Longer {
                    codec,
                    claimed: len as u64,
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(corrupt(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn data() -> Vec<u8> {
        (0..5000u32).map(|i| (i % 7 + i / 900) as u8).collect()
    }

    /// `data` compressed as every codec.
    fn packed(data: &[u8]) -> Vec<(Codec, Vec<u8>)> {
        let mut lz4 = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
        lz4.write_all(data).unwrap();
        let (lz4, done) = lz4.finish();
        done.unwrap();
        vec![
            (Codec::None, data.to_vec()),
            (Codec::Lz4Frame, lz4),
            (Codec::Lz4Block, lz4_flex::block::compress(data)),
            (Codec::Zstd, zstd::encode_all(data, 1).unwrap()),
        ]
    }

    #[test]
    fn honest_data_decompresses_into_fresh_and_reused_buffers() {
        let data = data();
        for (codec, packed) in packed(&data) {
            assert_eq!(
                decompress(codec, &packed, 5000, 5000).unwrap(),
                data,
                "{codec}"
            );
            // A buffer holding more (an earlier, larger chunk) and one holding less.
            for earlier in [vec![9u8; 8000], vec![9u8; 10]] {
                let mut out = earlier;
                decompress_into(codec, &packed, 5000, 1 << 20, &mut out).unwrap();
                assert_eq!(out, data, "{codec}");
            }
        }
    }

    #[test]
    fn a_claim_other_than_the_data_is_an_error() {
        let data = data();
        for (codec, packed) in packed(&data) {
            let mut out = vec![9u8; 8000];
            let less = decompress_into(codec, &packed, 4000, 1 << 20, &mut out);
            assert_eq!(
                less,
                Err(DecompressError::Longer {
                    codec,
                    claimed: 4000
                }),
                "{codec}"
            );
            assert!(out.len() <= 4001, "{codec}: {} bytes", out.len());
            let more = decompress_into(codec, &packed, 6000, 1 << 20, &mut out);
            assert_eq!(
                more,
                Err(DecompressError::Shorter {
                    codec,
                    actual: 5000,
                    claimed: 6000
                }),
                "{codec}"
            );
        }
    }

    #[test]
    fn a_claim_past_the_bound_is_refused_before_anything_is_allocated() {
        let data = data();
        for (codec, packed) in packed(&data) {
            let mut out = Vec::new();
            let err = decompress_into(codec, &packed, 4 << 30, 1 << 20, &mut out);
            assert_eq!(
                err,
                Err(DecompressError::TooLarge {
                    claimed: 4 << 30,
                    limit: 1 << 20
                })
            );
            assert_eq!(out.capacity(), 0, "{codec}");
        }
    }

    #[test]
    fn an_implausible_claim_is_refused_or_decodes_to_what_the_data_holds() {
        let data = data();
        for (codec, packed) in packed(&data) {
            let claimed = 1u64 << 30;
            let mut out = Vec::new();
            let err = decompress_into(codec, &packed, claimed, claimed, &mut out).unwrap_err();
            match codec {
                // Refused before anything is allocated.
                Codec::Lz4Frame | Codec::Lz4Block => {
                    assert_eq!(
                        err,
                        DecompressError::Implausible {
                            codec,
                            compressed: packed.len(),
                            claimed
                        }
                    );
                    assert_eq!(out.capacity(), 0, "{codec}");
                }
                // zstd reserves the claim (address space: the pages it does not write are never
                // faulted in) and decodes what there is.
                Codec::Zstd => assert!(
                    matches!(
                        err,
                        DecompressError::Shorter { actual: 5000, .. }
                            | DecompressError::NoMemory { .. }
                    ),
                    "{err}"
                ),
                Codec::None => assert_eq!(
                    err,
                    DecompressError::Shorter {
                        codec,
                        actual: 5000,
                        claimed
                    }
                ),
            }
        }
        // A zstd frame of a long run (a few bytes that decode to 1 MiB) decodes in place, and a
        // claim of less stops it at the bound.
        let run = zstd::encode_all(&vec![7u8; 1 << 20][..], 19).unwrap();
        assert!(run.len() < 200, "{} bytes", run.len());
        let mut out = Vec::new();
        decompress_into(Codec::Zstd, &run, 1 << 20, 1 << 20, &mut out).unwrap();
        assert!(out.len() == 1 << 20 && out.iter().all(|&b| b == 7));
        let mut out = Vec::new();
        let err = decompress_into(Codec::Zstd, &run, 1000, 1 << 20, &mut out);
        assert_eq!(
            err,
            Err(DecompressError::Longer {
                codec: Codec::Zstd,
                claimed: 1000
            })
        );
        assert!(out.capacity() <= 1001, "{}", out.capacity());
    }

    #[test]
    fn truncated_or_corrupt_data_is_an_error() {
        let data = data();
        for (codec, packed) in packed(&data) {
            if codec == Codec::None {
                continue;
            }
            let cut = &packed[..packed.len() / 2];
            assert!(decompress(codec, cut, 5000, 5000).is_err(), "{codec}");
            let mut flipped = packed.clone();
            for b in flipped.iter_mut().skip(8).step_by(5) {
                *b ^= 0x5A;
            }
            assert!(
                decompress(codec, &flipped, 5000, 5000).is_err_and(|e| !e.to_string().is_empty()),
                "{codec}"
            );
            assert!(decompress(codec, &[], 5000, 5000).is_err(), "{codec}");
        }
        assert_eq!(
            Codec::of_mcap("brotli"),
            Err(DecompressError::Unknown {
                name: "brotli".into()
            })
        );
    }
}
