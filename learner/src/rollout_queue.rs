//! PPO's rollout queue, inside the learner process: rollout segments from the actors are
//! checked, held until an iteration's worth has arrived, handed to the update once, then
//! dropped. A segment collected by a policy more than `max_policy_lag` iterations older than
//! the learner's is dropped as stale, on arrival or when an update makes it so. Nothing is
//! lost silently: the counters say how many segments were received, used, dropped as stale
//! or rejected (bad header, shape or values).

use std::collections::VecDeque;

use alsac_common::wire::{RolloutHeader, RolloutSegment, SegmentLayout, WireError};

use crate::ppo::RolloutBatch;

/// What the queue did with segments, since the run began (restored from checkpoints).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QueueCounters {
    /// Segments that arrived with a valid header.
    pub received: u64,
    /// Segments handed to an update.
    pub used: u64,
    /// Segments dropped because their policy was too old.
    pub stale: u64,
    /// Segments refused: wrong shape, a non-finite value, a flag other than 0 or 1.
    pub rejected: u64,
}

/// What [`RolloutQueue::offer`] did with one segment.
#[derive(Debug, Clone, PartialEq)]
pub enum Offer {
    /// Queued for the next iteration.
    Queued,
    /// Dropped: collected by policy `version`, too old for the learner's.
    Stale {
        /// The segment's policy version.
        version: u64,
    },
    /// Refused, and why.
    Rejected(WireError),
}

struct Held {
    version: u64,
    floats: Vec<f32>,
    bootstrap: f32,
}

/// One iteration's rollout in plain columns (owned), as [`RolloutBatch`] borrows them.
#[derive(Debug, Clone, Default)]
pub struct Rollout {
    /// N.
    pub segments: usize,
    /// T.
    pub steps: usize,
    /// K.
    pub history_len: usize,
    /// `[N][T][K][30]`.
    pub states: Vec<f32>,
    /// `[N][T][K]`.
    pub mask: Vec<f32>,
    /// `[N][T][3]`.
    pub actions: Vec<f32>,
    /// `[N][T]`.
    pub log_probs: Vec<f32>,
    /// `[N][T]`.
    pub values: Vec<f32>,
    /// `[N][T]`.
    pub rewards: Vec<f32>,
    /// `[N][T]`.
    pub terminals: Vec<f32>,
    /// `[N][T]`.
    pub truncated: Vec<f32>,
    /// `[N][T]`.
    pub next_values: Vec<f32>,
    /// `[N][T]`: 1 where the step collided.
    pub costs: Vec<f32>,
    /// `[N]`.
    pub bootstrap: Vec<f32>,
    /// `[N]`: each segment's policy version.
    pub versions: Vec<u64>,
}

impl Rollout {
    /// The columns as the update reads them.
    pub fn batch(&self) -> RolloutBatch<'_> {
        RolloutBatch {
            segments: self.segments,
            steps: self.steps,
            history_len: self.history_len,
            states: &self.states,
            mask: &self.mask,
            actions: &self.actions,
            log_probs: &self.log_probs,
            values: &self.values,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncated: &self.truncated,
            next_values: &self.next_values,
            costs: &self.costs,
            bootstrap: &self.bootstrap,
        }
    }

    fn clear(&mut self) {
        self.segments = 0;
        for c in [
            &mut self.states,
            &mut self.mask,
            &mut self.actions,
            &mut self.log_probs,
            &mut self.values,
            &mut self.rewards,
            &mut self.terminals,
            &mut self.truncated,
            &mut self.next_values,
            &mut self.costs,
            &mut self.bootstrap,
        ] {
            c.clear();
        }
        self.versions.clear();
    }
}

/// The queue of checked segments waiting for the next iteration.
pub struct RolloutQueue {
    layout: SegmentLayout,
    max_lag: u64,
    held: VecDeque<Held>,
    /// Buffers of used segments, reused for new arrivals.
    spare: Vec<Vec<f32>>,
    /// What happened to every segment.
    pub counters: QueueCounters,
}

impl RolloutQueue {
    /// A queue for segments of `steps` steps with windows of `history_len` states, dropping
    /// those more than `max_lag` policy versions old.
    pub fn new(steps: usize, history_len: usize, max_lag: u64, counters: QueueCounters) -> Self {
        Self {
            layout: SegmentLayout { steps, history_len },
            max_lag,
            held: VecDeque::new(),
            spare: Vec::new(),
            counters,
        }
    }

    /// Segments waiting.
    pub fn len(&self) -> usize {
        self.held.len()
    }

    /// True when no segment waits.
    pub fn is_empty(&self) -> bool {
        self.held.is_empty()
    }

    fn is_stale(&self, version: u64, learner: u64) -> bool {
        version.saturating_add(self.max_lag) < learner
    }

    /// Checks one arrived segment and queues it, unless it is malformed or stale for the
    /// learner's policy version `learner`.
    pub fn offer(&mut self, header: &RolloutHeader, floats: &[f32], learner: u64) -> Offer {
        self.counters.received += 1;
        let version = header.header.policy_version.0;
        if let Err(e) =
            RolloutSegment::parse(header, floats, self.layout.history_len, self.layout.steps)
                .and_then(|s| {
                    if s.layout.steps == self.layout.steps {
                        Ok(())
                    } else {
                        Err(WireError::BadShape {
                            message: "RolloutSegment",
                            found: (s.layout.steps, s.layout.history_len),
                            expected: (self.layout.steps, self.layout.history_len),
                        })
                    }
                })
        {
            self.counters.rejected += 1;
            return Offer::Rejected(e);
        }
        if self.is_stale(version, learner) {
            self.counters.stale += 1;
            return Offer::Stale { version };
        }
        let mut buf = self.spare.pop().unwrap_or_default();
        buf.clear();
        buf.extend_from_slice(floats);
        self.held.push_back(Held {
            version,
            floats: buf,
            bootstrap: header.bootstrap_value,
        });
        Offer::Queued
    }

    /// Drops the queued segments that are stale for the learner's new version `learner`;
    /// returns how many.
    pub fn drop_stale(&mut self, learner: u64) -> u64 {
        let before = self.held.len();
        let max_lag = self.max_lag;
        let mut dropped = Vec::new();
        self.held.retain_mut(|h| {
            let keep = h.version.saturating_add(max_lag) >= learner;
            if !keep {
                dropped.push(std::mem::take(&mut h.floats));
            }
            keep
        });
        self.spare.extend(dropped);
        let n = (before - self.held.len()) as u64;
        self.counters.stale += n;
        n
    }

    /// Moves the `n` oldest segments into `out` (replacing what it held), or returns false and
    /// leaves everything as it was when fewer than `n` wait.
    pub fn take(&mut self, n: usize, out: &mut Rollout) -> bool {
        if n == 0 || self.held.len() < n {
            return false;
        }
        out.clear();
        let (t, k) = (self.layout.steps, self.layout.history_len);
        out.steps = t;
        out.history_len = k;
        for _ in 0..n {
            let Some(h) = self.held.pop_front() else {
                break;
            };
            // Shape and values were checked by `offer`.
            if let Ok(s) = RolloutSegment::parse_checked(self.layout, &h.floats) {
                out.states.extend_from_slice(s.states);
                out.mask.extend_from_slice(s.mask);
                out.actions.extend_from_slice(s.actions);
                out.log_probs.extend_from_slice(s.log_probs);
                out.values.extend_from_slice(s.values);
                out.rewards.extend_from_slice(s.rewards);
                out.terminals.extend_from_slice(s.terminals);
                out.truncated.extend_from_slice(s.truncated);
                out.next_values.extend_from_slice(s.next_values);
                out.costs.extend_from_slice(s.costs);
                out.bootstrap.push(h.bootstrap);
                out.versions.push(h.version);
                out.segments += 1;
            }
            self.spare.push(h.floats);
        }
        self.counters.used += out.segments as u64;
        out.segments == n
    }
}
