//! The refresh schedule: present instants on a grid of the refresh period on the host clock,
//! and what was measured of the presents (interval, phase against LTC, dropped refreshes).

use std::collections::VecDeque;

/// Presents within this many periods of their slot count as on time; later ones drop the
/// slots they missed.
const LATE_LIMIT_PERIODS: f64 = 0.5;
/// Intervals kept for the measured refresh interval (about a second at 60 Hz).
const INTERVALS_KEPT: usize = 64;

/// The present schedule of a display refreshing every `period_ns`.
#[derive(Debug, Clone)]
pub struct RefreshClock {
    period_ns: f64,
    /// Host time of slot 0, ns.
    origin_ns: i64,
    /// The next slot to present.
    next_slot: i64,
    dropped: u64,
    presented: u64,
    last_present_ns: Option<i64>,
    intervals_ns: VecDeque<i64>,
    late_ns: VecDeque<i64>,
}

/// What the schedule measured, for the status line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefreshStats {
    /// The scheduled refresh period, ms.
    pub period_ms: f64,
    /// Mean measured interval between presents, ms (`None` before two presents).
    pub interval_ms: Option<f64>,
    /// Largest deviation of a measured interval from the mean, ms.
    pub jitter_ms: Option<f64>,
    /// Mean lateness of the presents against their slots, ms.
    pub late_ms: Option<f64>,
    /// Refreshes presented.
    pub presented: u64,
    /// Slots skipped because a present came too late for them.
    pub dropped: u64,
}

impl RefreshClock {
    /// A schedule of period `1 / refresh_hz` whose first slot is one period after `now_ns`.
    pub fn new(refresh_hz: f64, now_ns: i64) -> Self {
        let period_ns = 1e9 / refresh_hz;
        RefreshClock {
            period_ns,
            origin_ns: now_ns + period_ns.round() as i64,
            next_slot: 0,
            dropped: 0,
            presented: 0,
            last_present_ns: None,
            intervals_ns: VecDeque::with_capacity(INTERVALS_KEPT),
            late_ns: VecDeque::with_capacity(INTERVALS_KEPT),
        }
    }

    /// The refresh period, ns.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// Host time of slot `slot`, ns.
    fn slot_ns(&self, slot: i64) -> i64 {
        self.origin_ns + (slot as f64 * self.period_ns).round() as i64
    }

    /// The next slot's present instant, ns, after skipping (and counting as dropped) every
    /// slot that `now_ns` is already too late for.
    pub fn next_present_ns(&mut self, now_ns: i64) -> i64 {
        let late_limit = (LATE_LIMIT_PERIODS * self.period_ns) as i64;
        while now_ns > self.slot_ns(self.next_slot) + late_limit {
            self.next_slot += 1;
            if self.presented > 0 {
                self.dropped += 1;
            }
        }
        self.slot_ns(self.next_slot)
    }

    /// Records that the next slot was presented at `present_ns`.
    pub fn presented(&mut self, present_ns: i64) {
        let slot_ns = self.slot_ns(self.next_slot);
        push_bounded(&mut self.late_ns, present_ns - slot_ns);
        if let Some(last) = self.last_present_ns {
            push_bounded(&mut self.intervals_ns, present_ns - last);
        }
        self.last_present_ns = Some(present_ns);
        self.presented += 1;
        self.next_slot += 1;
    }

    /// The measured figures.
    pub fn stats(&self) -> RefreshStats {
        let mean = |v: &VecDeque<i64>| {
            (!v.is_empty()).then(|| v.iter().sum::<i64>() as f64 / v.len() as f64 / 1e6)
        };
        let interval_ms = mean(&self.intervals_ns);
        let jitter_ms = interval_ms.map(|m| {
            self.intervals_ns
                .iter()
                .map(|&i| (i as f64 / 1e6 - m).abs())
                .fold(0.0, f64::max)
        });
        RefreshStats {
            period_ms: self.period_ns / 1e6,
            interval_ms,
            jitter_ms,
            late_ms: mean(&self.late_ns),
            presented: self.presented,
            dropped: self.dropped,
        }
    }
}

fn push_bounded(v: &mut VecDeque<i64>, x: i64) {
    if v.len() == INTERVALS_KEPT {
        v.pop_front();
    }
    v.push_back(x);
}

/// The refresh phase: where in the refresh period (ms) the present at LTC time `ltc_ns` falls,
/// counted from the LTC second.
pub fn refresh_phase_ms(ltc_ns: i64, period_ns: f64) -> f64 {
    let within_s = ltc_ns.rem_euclid(1_000_000_000) as f64;
    within_s.rem_euclid(period_ns) / 1e6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_follow_the_period_and_late_presents_drop_the_slots_they_missed() {
        let mut c = RefreshClock::new(100.0, 0);
        let t0 = c.next_present_ns(0);
        assert_eq!(t0, 10_000_000);
        c.presented(t0 + 200_000);
        let t1 = c.next_present_ns(t0 + 1_000_000);
        assert_eq!(t1, 20_000_000);
        c.presented(t1 + 200_000);
        // Woken 2.6 periods after slot 2: slots 2, 3 and 4 are gone.
        let t = c.next_present_ns(30_000_000 + 26_000_000);
        assert_eq!(t, 60_000_000);
        let s = c.stats();
        assert_eq!((s.dropped, s.presented), (3, 2));
        assert!((s.interval_ms.unwrap() - 10.0).abs() < 1e-9);
        assert!((s.late_ms.unwrap() - 0.2).abs() < 1e-9);
        assert!((refresh_phase_ms(1_000_000_000 + 25_000_000, 10e6) - 5.0).abs() < 1e-9);
    }
}
