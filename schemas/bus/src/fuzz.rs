//! Entry point of the `bus_sample` fuzz target (`fuzz/`), also replayed over its corpus by the
//! test suite: what a receiver does with the header and payload of a sample it did not write.

use crate::header::{SampleHeader, payload_of};
use crate::stats::{SeqTracker, TopicStats};

/// Bytes per sample in the fuzz input: publisher (1), header ([`SampleHeader`], 48, native
/// byte order as in shared memory), loaned slice length (2).
pub const SAMPLE_BYTES: usize = 51;

/// Splits `data` into samples as a receiver meets them (a publisher id, the header as it lies in
/// shared memory, a loaned slice of some length) and runs each through the receiver's checks
/// and sequence accounting; `on_sample` gets every accepted one, as the writer would. Returns
/// the topic's counters.
pub fn samples(data: &[u8], mut on_sample: impl FnMut(&SampleHeader, &[u8])) -> TopicStats {
    let mut stats = TopicStats::new("/fuzz", 8);
    let mut tracker = SeqTracker::<u8>::default();
    static SLICE: [u8; 1 << 16] = [0; 1 << 16];
    let slice = &SLICE;
    for chunk in data.chunks_exact(SAMPLE_BYTES) {
        let origin = chunk[0];
        let header = header_from(&chunk[1..49]);
        let len = usize::from(u16::from_le_bytes([chunk[49], chunk[50]]));
        // A publisher that leaves and rejoins starts its sequence again.
        if origin & 0x80 != 0 {
            tracker.forget(origin & 0x7f);
        }
        let Some(payload) = payload_of(&header, &slice[..len]) else {
            stats.malformed += 1;
            continue;
        };
        tracker.observe(&mut stats, origin & 0x7f, header.seq, payload.len());
        on_sample(&header, payload);
    }
    stats
}

fn header_from(b: &[u8]) -> SampleHeader {
    let u64_at = |i: usize| u64::from_ne_bytes(b[i..i + 8].try_into().expect("8 bytes"));
    let u32_at = |i: usize| u32::from_ne_bytes(b[i..i + 4].try_into().expect("4 bytes"));
    SampleHeader {
        seq: u64_at(0),
        device_time_ns: u64_at(8) as i64,
        log_time_ns: u64_at(16) as i64,
        payload_len: u64_at(24),
        flags: u32_at(32),
        source_seq: u32_at(36),
        publish_wall_ns: u64_at(40) as i64,
    }
}

/// The bytes of `header` as [`samples`] reads them (for building seeds).
pub fn header_bytes(header: &SampleHeader) -> [u8; 48] {
    let mut b = [0u8; 48];
    b[0..8].copy_from_slice(&header.seq.to_ne_bytes());
    b[8..16].copy_from_slice(&header.device_time_ns.to_ne_bytes());
    b[16..24].copy_from_slice(&header.log_time_ns.to_ne_bytes());
    b[24..32].copy_from_slice(&header.payload_len.to_ne_bytes());
    b[32..36].copy_from_slice(&header.flags.to_ne_bytes());
    b[36..40].copy_from_slice(&header.source_seq.to_ne_bytes());
    b[40..48].copy_from_slice(&header.publish_wall_ns.to_ne_bytes());
    b
}
