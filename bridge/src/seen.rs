//! Which sequence numbers of one sending bridge were already stored, so that a resend (the
//! acknowledgement was lost, or came after the sender's timeout) is acknowledged again but
//! never stored twice.
//!
//! A sender has at most `remote.window_batches` batches unacknowledged, so everything below
//! the lowest of them is settled: the set keeps a floor (every sequence below it seen) and the
//! seen ones above it, which stay fewer than the window. A number below the floor is a
//! duplicate; a sender that skips numbers (never, by construction) would grow the set to at
//! most [`MAX_ABOVE_FLOOR`], after which the floor moves up and the oldest gaps count as seen.

use std::collections::BTreeSet;

/// Seen numbers held above the floor at most.
pub const MAX_ABOVE_FLOOR: usize = 1 << 16;

/// The sequence numbers one sender had stored.
#[derive(Debug, Default, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Seen {
    floor: u64,
    above: BTreeSet<u64>,
}

impl Seen {
    /// Whether `seq` was recorded.
    pub fn contains(&self, seq: u64) -> bool {
        seq < self.floor || self.above.contains(&seq)
    }

    /// Records `seq` as stored.
    pub fn insert(&mut self, seq: u64) {
        if seq < self.floor {
            return;
        }
        self.above.insert(seq);
        while self.above.remove(&self.floor) {
            self.floor += 1;
        }
        while self.above.len() > MAX_ABOVE_FLOOR {
            if let Some(lowest) = self.above.pop_first() {
                self.floor = lowest + 1;
            }
        }
    }

    /// Numbers held above the floor (for tests and reports).
    pub fn pending(&self) -> usize {
        self.above.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_order_numbers_settle_into_the_floor() {
        let mut s = Seen::default();
        for q in [2, 0, 3] {
            assert!(!s.contains(q));
            s.insert(q);
            assert!(s.contains(q));
        }
        assert!(!s.contains(1));
        assert_eq!(s.pending(), 2);
        s.insert(1);
        assert_eq!(s.pending(), 0);
        assert!((0..4).all(|q| s.contains(q)));
        assert!(!s.contains(4));
    }

    #[test]
    fn a_sender_that_skips_numbers_cannot_grow_the_set_without_bound() {
        let mut s = Seen::default();
        for q in (1..(3 * MAX_ABOVE_FLOOR as u64)).step_by(2) {
            s.insert(q);
        }
        assert!(s.pending() <= MAX_ABOVE_FLOOR);
    }
}
