//! Per-topic counters and the sequence-gap accounting behind them.

/// Counters of one publisher.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PublisherStats {
    /// Samples sent (equals the next sequence number).
    pub published: u64,
    /// Payload bytes sent.
    pub bytes: u64,
    /// Samples sent while no receiver was connected (nobody got them).
    pub sent_without_receiver: u64,
    /// Times a reliable sample was given up for a receiver whose queue stayed full past the topic's
    /// block timeout (that receiver sees a sequence gap).
    pub delivery_timeouts: u64,
}

/// Counters of one topic on the receiving side.
///
/// Drop accounting works on sequence numbers: every publisher numbers its samples 0, 1, 2, ...; a jump from
/// `n` to `n + k` means `k - 1` samples were lost (overwritten in a full best-effort queue). Samples a publisher
/// sent before the first one this receiver got (`missed_at_start`) are counted as dropped too: from the
/// recording's point of view they are missing. So for a finished stream whose last sample arrived,
/// `published_seen - received == dropped()` exactly.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TopicStats {
    /// The topic name.
    pub topic: String,
    /// Samples delivered to the receiver's handler.
    pub received: u64,
    /// Payload bytes delivered.
    pub bytes: u64,
    /// Samples lost between received ones (sum of sequence jumps).
    pub gaps: u64,
    /// Gap events (how many times the sequence jumped).
    pub gap_events: u64,
    /// Samples publishers had sent before the first one received from them.
    pub missed_at_start: u64,
    /// Samples whose sequence number went backwards for the same publisher (never expected; counted, not dropped).
    pub out_of_order: u64,
    /// Samples whose header claimed more payload than the slice holds (skipped).
    pub malformed: u64,
    /// Samples the publishers had sent as of the newest received (sum over publishers of newest seq + 1).
    pub published_seen: u64,
    /// The newest sequence number received (of any publisher).
    pub last_seq: Option<u64>,
    /// The receiver queue capacity in samples.
    pub queue_capacity: usize,
    /// The most samples found queued in one drain pass (a high-water mark of the queue depth).
    pub queue_high_water: usize,
    /// Publishers currently connected.
    pub publishers_alive: usize,
    /// Publishers whose process died while connected.
    pub publishers_died: u64,
    /// Publishers that joined continuing the numbering of one before them (a device restarted
    /// during the session): the samples between the two are counted in `gaps`, not as missed.
    pub resumed: u64,
}

impl TopicStats {
    pub(crate) fn new(topic: &str, queue_capacity: usize) -> Self {
        Self {
            topic: topic.to_owned(),
            queue_capacity,
            ..Self::default()
        }
    }

    /// Samples published but not received: `gaps + missed_at_start`.
    pub fn dropped(&self) -> u64 {
        self.gaps.saturating_add(self.missed_at_start)
    }
}

/// Tracks the next expected sequence number per publisher of a topic.
#[derive(Debug)]
pub(crate) struct SeqTracker<Id: PartialEq + Copy> {
    next: Vec<(Id, u64)>,
    /// The next sequence number after the newest sample of any publisher seen so far.
    topic_next: Option<u64>,
}

impl<Id: PartialEq + Copy> Default for SeqTracker<Id> {
    fn default() -> Self {
        Self {
            next: Vec::new(),
            topic_next: None,
        }
    }
}

impl<Id: PartialEq + Copy> SeqTracker<Id> {
    /// Accounts one received sample.
    ///
    /// The sequence number comes from another process: any `u64` is counted without overflow
    /// (the counters saturate).
    pub(crate) fn observe(&mut self, stats: &mut TopicStats, origin: Id, seq: u64, len: usize) {
        stats.received = stats.received.saturating_add(1);
        stats.bytes = stats.bytes.saturating_add(len as u64);
        stats.last_seq = Some(seq);
        let after = seq.saturating_add(1);
        let topic_next = self
            .topic_next
            .replace(self.topic_next.map_or(after, |n| n.max(after)));
        match self.next.iter_mut().find(|(id, _)| *id == origin) {
            // A new publisher that continues the topic's numbering (a restarted device): what
            // lies between its first sample and the last one of its predecessor is a gap.
            None if topic_next.is_some_and(|n| n > 0 && seq >= n) => {
                let lost = seq - topic_next.unwrap_or(0);
                if lost > 0 {
                    stats.gaps = stats.gaps.saturating_add(lost);
                    stats.gap_events += 1;
                }
                stats.resumed += 1;
                stats.published_seen = stats.published_seen.saturating_add(lost + 1);
                self.next.push((origin, after));
            }
            None => {
                stats.missed_at_start = stats.missed_at_start.saturating_add(seq);
                stats.published_seen = stats.published_seen.saturating_add(seq).saturating_add(1);
                self.next.push((origin, after));
            }
            Some((_, next)) => {
                if seq >= *next {
                    let lost = seq - *next;
                    if lost > 0 {
                        stats.gaps = stats.gaps.saturating_add(lost);
                        stats.gap_events += 1;
                    }
                    stats.published_seen = stats.published_seen.saturating_add(lost + 1);
                    *next = seq.saturating_add(1);
                } else {
                    stats.out_of_order += 1;
                }
            }
        }
    }

    /// Forgets a publisher that left or died.
    pub(crate) fn forget(&mut self, origin: Id) {
        self.next.retain(|(id, _)| *id != origin);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_and_late_start_are_counted_exactly() {
        let mut s = TopicStats::new("/t", 4);
        let mut t = SeqTracker::<u8>::default();
        for seq in [3, 4, 7, 8, 12] {
            t.observe(&mut s, 1, seq, 10);
        }
        assert_eq!(s.received, 5);
        assert_eq!(s.missed_at_start, 3);
        assert_eq!((s.gaps, s.gap_events), (2 + 3, 2));
        assert_eq!(s.published_seen, 13);
        assert_eq!(s.published_seen - s.received, s.dropped());
        t.observe(&mut s, 1, 5, 10);
        assert_eq!(s.out_of_order, 1);
        // a second publisher is tracked on its own
        t.observe(&mut s, 2, 0, 1);
        t.observe(&mut s, 2, 1, 1);
        assert_eq!(s.published_seen, 15);
        assert_eq!(s.dropped(), 8);
        t.forget(2);
        t.observe(&mut s, 2, 0, 1);
        assert_eq!(s.published_seen, 16);
    }

    #[test]
    fn a_restarted_publisher_continuing_the_numbering_leaves_a_gap_not_a_late_start() {
        let mut s = TopicStats::new("/t", 4);
        let mut t = SeqTracker::<u8>::default();
        for seq in 0..10 {
            t.observe(&mut s, 1, seq, 10);
        }
        // The device died after sample 9 (sample 10 was lost with it) and its restarted
        // process numbers on from where the session stood when it joined.
        t.forget(1);
        for seq in 40..45 {
            t.observe(&mut s, 2, seq, 10);
        }
        assert_eq!(s.resumed, 1);
        assert_eq!((s.gaps, s.gap_events, s.missed_at_start), (30, 1, 0));
        assert_eq!(s.published_seen, 45);
        assert_eq!(s.published_seen - s.received, s.dropped());
        // Before its death is noticed, the restarted one is still told apart.
        let mut s = TopicStats::new("/t", 4);
        let mut t = SeqTracker::<u8>::default();
        t.observe(&mut s, 1, 0, 1);
        t.observe(&mut s, 1, 1, 1);
        t.observe(&mut s, 2, 5, 1);
        assert_eq!((s.resumed, s.gaps, s.missed_at_start), (1, 3, 0));
    }
}
