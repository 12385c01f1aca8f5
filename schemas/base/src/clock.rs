//! The linear clock model.

use serde::{Deserialize, Serialize};

/// A clock that runs against a reference timeline with a constant offset and rate error:
///
/// `clock = reference + offset_ns + drift_ppm · 1e-6 · (reference − t0_ns)`
///
/// In the simulated lab the reference is LTC and the clock a host's (the Kinect PC's, the robot
/// PC's); the online LTC mapping uses it with the host as reference and LTC as the clock; the
/// offline alignment fits the Kinect PC clock against LTC in this form. Times are ns; arithmetic
/// wraps instead of overflowing, so any input gives an answer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinearClock {
    /// Clock reading minus reference at `t0_ns`, ns.
    pub offset_ns: i64,
    /// Rate error, parts per million (positive: the clock runs fast against the reference).
    pub drift_ppm: f64,
    /// The reference instant the offset refers to, ns.
    #[serde(alias = "t0_ltc_ns")]
    pub t0_ns: i64,
}

impl LinearClock {
    /// The clock at `offset_ns` and `drift_ppm` against a reference, referred to `t0_ns`.
    pub fn new(offset_ns: i64, drift_ppm: f64, t0_ns: i64) -> Self {
        Self {
            offset_ns,
            drift_ppm,
            t0_ns,
        }
    }

    /// The clock's reading at reference instant `reference_time_ns`.
    pub fn clock_time_ns(&self, reference_time_ns: i64) -> i64 {
        let dt = reference_time_ns.wrapping_sub(self.t0_ns) as f64;
        reference_time_ns
            .wrapping_add(self.offset_ns)
            .wrapping_add((self.drift_ppm * 1e-6 * dt).round() as i64)
    }

    /// The reference instant at which the clock reads `clock_time_ns` (the inverse of
    /// [`LinearClock::clock_time_ns`], to within 1 ns).
    pub fn reference_time_ns(&self, clock_time_ns: i64) -> i64 {
        let rel = clock_time_ns
            .wrapping_sub(self.offset_ns)
            .wrapping_sub(self.t0_ns) as f64;
        self.t0_ns
            .wrapping_add((rel / (1.0 + self.drift_ppm * 1e-6)).round() as i64)
    }

    /// Clock minus reference at `reference_time_ns`, ns: the offset the same clock has when it
    /// is referred to that instant.
    pub fn offset_at_ns(&self, reference_time_ns: i64) -> i64 {
        self.clock_time_ns(reference_time_ns)
            .wrapping_sub(reference_time_ns)
    }

    /// The same clock referred to `t0_ns` (offset taken at that instant, same drift).
    pub fn referred_to(&self, t0_ns: i64) -> Self {
        Self {
            offset_ns: self.offset_at_ns(t0_ns),
            drift_ppm: self.drift_ppm,
            t0_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_and_inverse_agree_within_a_nanosecond() {
        let c = LinearClock::new(3_250_000_000, 390.0, 1_700_000_000_000_000_000);
        for dt in [0i64, 1, 999_999_999, 3_600_000_000_000, -5_000_000_000] {
            let t = c.t0_ns + dt;
            let k = c.clock_time_ns(t);
            assert!((c.reference_time_ns(k) - t).abs() <= 1, "{dt}");
        }
        // 390 ppm over an hour is 1.404 s.
        let hour = c.t0_ns + 3_600_000_000_000;
        assert_eq!(c.offset_at_ns(hour), 3_250_000_000 + 1_404_000_000);
    }

    #[test]
    fn re_referring_keeps_the_clock() {
        let c = LinearClock::new(-12_345, -25.0, 1_000_000_000_000);
        let r = c.referred_to(c.t0_ns + 40_000_000_000);
        for t in [c.t0_ns, c.t0_ns + 40_000_000_000, c.t0_ns + 90_000_000_000] {
            assert!((c.clock_time_ns(t) - r.clock_time_ns(t)).abs() <= 1);
        }
    }

    #[test]
    fn reads_the_older_field_name() {
        let c: LinearClock =
            serde_json::from_str(r#"{"offset_ns": 5, "drift_ppm": 1.5, "t0_ltc_ns": 7}"#)
                .expect("parses");
        assert_eq!(c, LinearClock::new(5, 1.5, 7));
    }
}
