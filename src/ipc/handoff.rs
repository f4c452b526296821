//! The latest-frame hand-off between the frame subscriber and SLAM, and the sequence-number
//! bookkeeping that counts what the hand-off (or a dead daemon) dropped.
//!
//! When SLAM is slower than the camera, only the newest frame matters: older ones would only add
//! latency. The subscriber's own buffer is one deep with safe overflow (the publisher overwrites
//! the oldest sample, never blocks), and the daemon keeps at most one received sample in a
//! [`LatestFrame`], a fixed-capacity `heapless` slot: no queue can grow without bound anywhere
//! between camera and SLAM. Frames that were overwritten are not seen at all, so they are
//! counted from gaps in the publisher's sequence numbers by a [`SequenceTracker`].

use heapless::Deque;

/// A one-deep slot that keeps only the newest item offered.
#[derive(Debug)]
pub struct LatestFrame<T> {
    slot: Deque<T, 1>,
    superseded: u64,
}

impl<T> Default for LatestFrame<T> {
    fn default() -> Self {
        Self {
            slot: Deque::new(),
            superseded: 0,
        }
    }
}

impl<T> LatestFrame<T> {
    /// An empty slot.
    pub fn new() -> Self {
        Self::default()
    }

    /// Stores `item`, releasing (dropping) the one it replaces; returns true when one was replaced.
    pub fn offer(&mut self, item: T) -> bool {
        let replaced = self.slot.pop_front().is_some();
        if replaced {
            self.superseded += 1;
        }
        // Cannot fail: the slot was emptied just above. Handled anyway, without a panic.
        if self.slot.push_back(item).is_err() {
            tracing::error!("latest-frame slot full after emptying it");
        }
        replaced
    }

    /// Takes the item out, leaving the slot empty.
    pub fn take(&mut self) -> Option<T> {
        self.slot.pop_front()
    }

    /// Drops the held item (so its shared-memory sample goes back to the publisher).
    pub fn clear(&mut self) {
        self.slot.clear();
    }

    /// Whether an item is waiting.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn is_full(&self) -> bool {
        !self.slot.is_empty()
    }

    /// Items replaced before they were taken.
    pub fn superseded(&self) -> u64 {
        self.superseded
    }
}

/// What one received sequence number means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SequenceEvent {
    /// The first frame the daemon ever saw.
    First,
    /// The next frame of the current publisher; `dropped` frames were skipped before it.
    Next {
        /// Frames between the previous and this one that never arrived.
        dropped: u64,
    },
    /// A sequence number not above the previous one: a new publisher (a restarted driver).
    NewPublisher {
        /// Capture-time gap to the previous publisher's last frame, nanoseconds.
        gap_ns: i64,
        /// Frames missed in the gap, estimated from the previous publisher's frame interval.
        gap_frames: u64,
    },
}

/// Follows one stream of (sequence number, capture time) pairs.
#[derive(Debug, Clone, Default)]
pub struct SequenceTracker {
    last: Option<(u64, i64)>,
    /// Mean capture interval of the current publisher per sequence step, nanoseconds.
    interval_ns: Option<f64>,
    dropped: u64,
    publishers: u64,
    last_gap_ns: i64,
    last_gap_frames: u64,
}

impl SequenceTracker {
    /// A tracker that has seen nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records the frame with `sequence` captured at `timestamp_ns`.
    pub fn observe(&mut self, sequence: u64, timestamp_ns: i64) -> SequenceEvent {
        let event = match self.last {
            None => {
                self.publishers = 1;
                SequenceEvent::First
            }
            Some((prev_seq, prev_ts)) if sequence > prev_seq => {
                let steps = sequence - prev_seq;
                let dropped = steps - 1;
                self.dropped += dropped;
                let dt = timestamp_ns.saturating_sub(prev_ts);
                if dt > 0 {
                    let per_step = dt as f64 / steps as f64;
                    // Running mean with a short memory: the camera's rate may drift.
                    self.interval_ns = Some(match self.interval_ns {
                        Some(m) => 0.8 * m + 0.2 * per_step,
                        None => per_step,
                    });
                }
                SequenceEvent::Next { dropped }
            }
            Some((_, prev_ts)) => {
                self.publishers += 1;
                let gap_ns = timestamp_ns.saturating_sub(prev_ts);
                let gap_frames = match self.interval_ns {
                    // Frames that would have come strictly between the two.
                    Some(m) if m > 0.0 && gap_ns > 0 => {
                        ((gap_ns as f64 / m).round() as u64).saturating_sub(1)
                    }
                    _ => 0,
                };
                self.last_gap_ns = gap_ns;
                self.last_gap_frames = gap_frames;
                self.interval_ns = None;
                SequenceEvent::NewPublisher { gap_ns, gap_frames }
            }
        };
        self.last = Some((sequence, timestamp_ns));
        event
    }

    /// Frames counted as dropped from sequence gaps.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Publishers seen (0 before the first frame).
    pub fn publishers(&self) -> u64 {
        self.publishers
    }

    /// The last publisher change's capture-time gap, nanoseconds (0 before one).
    pub fn last_gap_ns(&self) -> i64 {
        self.last_gap_ns
    }

    /// The last publisher change's estimated missed frames (0 before one).
    pub fn last_gap_frames(&self) -> u64 {
        self.last_gap_frames
    }

    /// The last sequence number seen.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last.map(|(s, _)| s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::rc::Rc;

    #[test]
    fn latest_frame_keeps_only_the_newest_and_releases_the_rest() {
        let mut slot = LatestFrame::new();
        let a = Rc::new(1);
        let b = Rc::new(2);
        assert!(!slot.offer(Rc::clone(&a)));
        assert!(slot.offer(Rc::clone(&b)));
        // The replaced item was released, not kept.
        assert_eq!(Rc::strong_count(&a), 1);
        assert_eq!(slot.superseded(), 1);
        assert_eq!(slot.take().as_deref(), Some(&2));
        assert!(slot.take().is_none());
        slot.offer(a);
        slot.clear();
        assert!(!slot.is_full());
    }

    #[test]
    fn gaps_count_drops_and_resets_start_a_new_publisher() {
        let mut t = SequenceTracker::new();
        let ms = 1_000_000i64;
        assert_eq!(t.observe(0, 0), SequenceEvent::First);
        assert_eq!(t.observe(1, 100 * ms), SequenceEvent::Next { dropped: 0 });
        assert_eq!(t.observe(4, 400 * ms), SequenceEvent::Next { dropped: 2 });
        assert_eq!(t.observe(5, 500 * ms), SequenceEvent::Next { dropped: 0 });
        assert_eq!(t.dropped(), 2);
        assert_eq!(t.publishers(), 1);
        // Restart at a later frame: sequence back to 0, capture time 3 s later. At 10 Hz the
        // frames at 0.6 .. 3.4 s (29 of them) were missed.
        assert_eq!(
            t.observe(0, 3500 * ms),
            SequenceEvent::NewPublisher {
                gap_ns: 3000 * ms,
                gap_frames: 29
            }
        );
        assert_eq!(t.publishers(), 2);
        assert_eq!((t.last_gap_ns(), t.last_gap_frames()), (3000 * ms, 29));
        // The new publisher's own gaps count from its numbers; drops keep accumulating.
        assert_eq!(t.observe(2, 3700 * ms), SequenceEvent::Next { dropped: 1 });
        assert_eq!(t.dropped(), 3);
        // A repeated number is a new publisher too (a driver restarted at the same number); with
        // no interval known yet the frame estimate is 0.
        let mut u = SequenceTracker::new();
        u.observe(7, 0);
        assert_eq!(
            u.observe(7, 50),
            SequenceEvent::NewPublisher {
                gap_ns: 50,
                gap_frames: 0
            }
        );
    }
}
