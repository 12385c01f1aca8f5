//! The per-sample header that travels in shared memory in front of every payload.

use iceoryx2::prelude::ZeroCopySend;

/// The version of the device contract (`docs/device-contract.md`): what a process built outside
/// this workspace must do to publish into a session, from the session document it is handed,
/// through the bus services and this header's layout, to the payload's encoding. Raised whenever
/// any of it changes in a way such a process would notice; every recording names it in its
/// `flexrec.device_contract` metadata record.
pub const DEVICE_CONTRACT_VERSION: &str = "2";

/// `flags` bit: `log_time_ns` holds a session-timebase time.
pub const FLAG_LOG_TIME_VALID: u32 = 1;

/// `flags` bit: `source_seq` holds the sequence number the sample had in the recording it is
/// replayed from.
pub const FLAG_SOURCE_SEQ_VALID: u32 = 2;

/// The bits of `flags` the bus itself uses; the upper 16 bits are free for the application
/// ([`SampleTimes::with_user_flags`]).
pub const BUS_FLAGS_MASK: u32 = 0xffff;

/// The per-sample header. `#[repr(C)]` and free of pointers, so it lives in shared memory next to the payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("flexrec_bus::header::SampleHeader")]
pub struct SampleHeader {
    /// Stream sequence number: per publisher, starts at 0, +1 per sample sent.
    pub seq: u64,
    /// The sample's time on the device's own clock, in nanoseconds.
    pub device_time_ns: i64,
    /// The sample's time on the session timebase in nanoseconds, if `flags & FLAG_LOG_TIME_VALID`; else 0.
    pub log_time_ns: i64,
    /// Meaningful payload bytes (the loaned slice may be longer when the payload was serialised in place).
    pub payload_len: u64,
    /// Bit flags: the lower 16 bits are the bus's (`FLAG_*`), the upper 16 the application's.
    pub flags: u32,
    /// The sample's sequence number in the recording it is replayed from (an MCAP message
    /// sequence, 32 bits), if `flags & FLAG_SOURCE_SEQ_VALID`; else 0.
    pub source_seq: u32,
    /// Wall clock (`CLOCK_REALTIME`, ns since the Unix epoch) when the publisher sent the sample
    /// (stamped again at the send, after the payload was written into the loan): for measuring
    /// publish-to-written latency, not a capture time.
    pub publish_wall_ns: i64,
}

impl SampleHeader {
    /// The session-timebase time, if the device knew it.
    pub fn log_time_ns(&self) -> Option<i64> {
        (self.flags & FLAG_LOG_TIME_VALID != 0).then_some(self.log_time_ns)
    }

    /// The application's 16 flag bits.
    pub fn user_flags(&self) -> u16 {
        (self.flags >> 16) as u16
    }

    /// The sequence number in the recording the sample is replayed from, if it is a replay.
    pub fn source_seq(&self) -> Option<u32> {
        (self.flags & FLAG_SOURCE_SEQ_VALID != 0).then_some(self.source_seq)
    }
}

/// The name iceoryx2 knows [`SampleHeader`] by, which the user header of every topic's service
/// is declared with and a publisher of another language must declare too. Set explicitly on the
/// type (`#[type_name]`), so it stays whatever module the struct is in and whatever name the
/// compiler gives it.
pub const SAMPLE_HEADER_TYPE_NAME: &str = "flexrec_bus::header::SampleHeader";

/// [`SAMPLE_HEADER_TYPE_NAME`], as the `ZeroCopySend` implementation gives it to iceoryx2.
#[allow(unsafe_code)]
pub fn sample_header_type_name() -> &'static str {
    // SAFETY: `ZeroCopySend::type_name` is unsafe only because whoever relies on the name must
    // guarantee that every definition of that name has the same memory layout; reading the name
    // requires nothing. The layout is the one `docs/device-contract.md` gives, pinned by the
    // test `the_header_layout_is_the_device_contracts`.
    unsafe { <SampleHeader as ZeroCopySend>::type_name() }
}

/// The meaningful payload of a received sample: the first `header.payload_len` bytes of the
/// loaned `slice`, or `None` when the header claims more than the slice holds (a sample of
/// another build or a foreign publisher; the receiver skips it and counts it `malformed`).
pub(crate) fn payload_of<'a>(header: &SampleHeader, slice: &'a [u8]) -> Option<&'a [u8]> {
    usize::try_from(header.payload_len)
        .ok()
        .and_then(|len| slice.get(..len))
}

/// The times (and application flags) a publisher attaches to one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SampleTimes {
    /// The sample's time on the device's own clock, in nanoseconds.
    pub device_time_ns: i64,
    /// The sample's time on the session timebase in nanoseconds, if the device knows it.
    pub log_time_ns: Option<i64>,
    /// The application's 16 flag bits.
    pub user_flags: u16,
    /// The sequence number in the recording the sample is replayed from.
    pub source_seq: Option<u32>,
}

impl SampleTimes {
    /// A sample stamped only with the device clock.
    pub fn device(device_time_ns: i64) -> Self {
        Self {
            device_time_ns,
            log_time_ns: None,
            user_flags: 0,
            source_seq: None,
        }
    }

    /// Adds the session-timebase time. Default: none.
    pub fn with_log_time(mut self, log_time_ns: i64) -> Self {
        self.log_time_ns = Some(log_time_ns);
        self
    }

    /// Marks the sample as replayed from a recording where it had sequence number `seq`.
    /// Default: none (a live sample).
    pub fn with_source_seq(mut self, seq: u32) -> Self {
        self.source_seq = Some(seq);
        self
    }

    /// Sets the application's 16 flag bits. Default: 0.
    pub fn with_user_flags(mut self, flags: u16) -> Self {
        self.user_flags = flags;
        self
    }

    pub(crate) fn header(&self, seq: u64, payload_len: usize) -> SampleHeader {
        let mut flags = u32::from(self.user_flags) << 16;
        if self.log_time_ns.is_some() {
            flags |= FLAG_LOG_TIME_VALID;
        }
        if self.source_seq.is_some() {
            flags |= FLAG_SOURCE_SEQ_VALID;
        }
        SampleHeader {
            seq,
            device_time_ns: self.device_time_ns,
            log_time_ns: self.log_time_ns.unwrap_or(0),
            payload_len: payload_len as u64,
            flags,
            source_seq: self.source_seq.unwrap_or(0),
            publish_wall_ns: wall_now_ns(),
        }
    }
}

/// `CLOCK_REALTIME` now, ns since the Unix epoch (0 if the clock is before the epoch).
pub fn wall_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_carries_times_and_flags() {
        let h = SampleTimes::device(-5)
            .with_log_time(77)
            .with_user_flags(0xbeef)
            .header(9, 100);
        assert_eq!((h.seq, h.device_time_ns, h.payload_len), (9, -5, 100));
        assert_eq!(h.log_time_ns(), Some(77));
        assert_eq!(h.user_flags(), 0xbeef);
        let h = SampleTimes::device(1).header(0, 0);
        assert_eq!(h.log_time_ns(), None);
        assert_eq!(h.log_time_ns, 0);
        assert_eq!(h.source_seq(), None);
        let h = SampleTimes::device(1).with_source_seq(41).header(3, 0);
        assert_eq!((h.seq, h.source_seq()), (3, Some(41)));
        assert_eq!(std::mem::size_of::<SampleHeader>(), 48);
        assert!(h.publish_wall_ns > 1_700_000_000_000_000_000);
    }

    /// The layout `docs/device-contract.md` gives for device contract 2 (the same as 1's): a
    /// change here is a change of the contract, and of its version.
    #[test]
    fn the_header_layout_is_the_device_contracts() {
        use std::mem::{align_of, offset_of, size_of};
        assert_eq!(DEVICE_CONTRACT_VERSION, "2");
        assert_eq!(sample_header_type_name(), SAMPLE_HEADER_TYPE_NAME);
        assert_eq!(
            sample_header_type_name(),
            "flexrec_bus::header::SampleHeader"
        );
        assert_eq!(
            (size_of::<SampleHeader>(), align_of::<SampleHeader>()),
            (48, 8)
        );
        assert_eq!(
            [
                offset_of!(SampleHeader, seq),
                offset_of!(SampleHeader, device_time_ns),
                offset_of!(SampleHeader, log_time_ns),
                offset_of!(SampleHeader, payload_len),
                offset_of!(SampleHeader, flags),
                offset_of!(SampleHeader, source_seq),
                offset_of!(SampleHeader, publish_wall_ns),
            ],
            [0, 8, 16, 24, 32, 36, 40]
        );
        assert_eq!((FLAG_LOG_TIME_VALID, FLAG_SOURCE_SEQ_VALID), (1, 2));
    }
}
