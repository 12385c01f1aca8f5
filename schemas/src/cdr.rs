//! CDR encoding (XCDR1, with the 4-byte encapsulation header) of ROS 2 messages.
//!
//! The body is encoded by `cdr-encoding`; this module adds and checks the encapsulation header
//! (`00 01 00 00` for little-endian CDR). Alignment is relative to the first byte after the header,
//! as ROS 2 middlewares do.

use crate::{Error, Result, RosMessage};
use byteorder::{BigEndian, LittleEndian};

/// Encapsulation header of little-endian plain CDR (`CDR_LE`), options zero.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Encodes `msg` as little-endian CDR with its encapsulation header.
pub fn encode<M: RosMessage>(msg: &M) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(64);
    encode_into(msg, &mut out)?;
    Ok(out)
}

/// Encodes `msg` into `out` (appending), header first. With a writer over a pre-allocated buffer
/// (e.g. a shared-memory sample) no intermediate copy is made.
pub fn encode_into<M: RosMessage, W: std::io::Write>(msg: &M, mut out: W) -> Result<()> {
    out.write_all(&CDR_LE_HEADER)
        .map_err(|e| Error::CdrEncode {
            type_name: M::TYPE_NAME,
            source: e.into(),
        })?;
    cdr_encoding::to_writer::<M, LittleEndian, _>(out, msg).map_err(|source| Error::CdrEncode {
        type_name: M::TYPE_NAME,
        source,
    })
}

/// Number of bytes [`encode`] produces for `msg`, without allocating the payload.
pub fn encoded_len<M: RosMessage>(msg: &M) -> Result<usize> {
    let mut counter = CountingWriter(0);
    encode_into(msg, &mut counter)?;
    Ok(counter.0)
}

struct CountingWriter(usize);

impl std::io::Write for CountingWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0 += buf.len();
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Decodes a CDR payload (header included), little- or big-endian.
pub fn decode<M: RosMessage>(bytes: &[u8]) -> Result<M> {
    match decode_borrowed::<M>(bytes, M::TYPE_NAME) {
        Err(e @ Error::CdrDecode { .. }) => M::from_earlier_layout(bytes).ok_or(e),
        other => other,
    }
}

/// Decodes a CDR payload (header included) as `T`, which may borrow from `bytes` (a `&[u8]`
/// field is a slice of the payload, not a copy). `type_name` names `T` in the error.
pub fn decode_borrowed<'de, T: serde::Deserialize<'de>>(
    bytes: &'de [u8],
    type_name: &'static str,
) -> Result<T> {
    if bytes.len() < 4 {
        return Err(Error::CdrTooShort { len: bytes.len() });
    }
    let body = &bytes[4..];
    let decoded = match u16::from_be_bytes([bytes[0], bytes[1]]) {
        0x0001 => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, BigEndian>(body),
        other => return Err(Error::CdrEncapsulation { kind: other }),
    };
    decoded
        .map(|(msg, _consumed)| msg)
        .map_err(|source| Error::CdrDecode {
            type_name,
            len: bytes.len(),
            source,
        })
}

/// Decodes a CDR payload (header included) as `T` when `T`'s encoding is the whole payload:
/// `None` when it does not decode or bytes are left over. For
/// [`RosMessage::from_earlier_layout`].
pub fn decode_whole<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Option<T> {
    let body = bytes.get(4..)?;
    let decoded = match u16::from_be_bytes([bytes[0], bytes[1]]) {
        0x0001 => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, BigEndian>(body),
        _ => return None,
    };
    decoded
        .ok()
        .filter(|(_, consumed)| *consumed == body.len())
        .map(|(msg, _)| msg)
}
