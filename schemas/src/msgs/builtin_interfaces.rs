//! `builtin_interfaces`: time.

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the Unix epoch (or of a clock).
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
pub struct Time {
    /// Whole seconds.
    pub sec: i32,
    /// Nanoseconds within the second, `0..1_000_000_000`.
    pub nanosec: u32,
}

impl Time {
    /// The time `time_ns` nanoseconds after the clock's epoch (negative values allowed).
    pub fn from_ns(time_ns: i64) -> Self {
        let sec = time_ns.div_euclid(1_000_000_000);
        let nanosec = time_ns.rem_euclid(1_000_000_000) as u32;
        Self {
            sec: sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
            nanosec,
        }
    }

    /// Nanoseconds since the clock's epoch.
    pub fn to_ns(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

super::ros_message!(Time, "builtin_interfaces/msg/Time");
