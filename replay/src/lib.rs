//! The replay server: a sequence-aware table of transitions with uniform and prioritized
//! sampling, a samples-per-insert rate limiter and atomic snapshots, served over shared
//! memory. Its model is DeepMind Reverb's table (sampler, remover, rate limiter, checkpoints),
//! built for one machine.
#![warn(missing_docs)]

pub mod cli;
pub mod log;
pub mod rate_limiter;
pub mod sampler;
pub mod server;
pub mod snapshot;
pub mod table;

use std::path::PathBuf;

use alsac_common::config::{ReplayConfig, SamplerKind};
use alsac_common::wire::{SampledBatchMut, Transition, OBS_DIM};

use rate_limiter::{RateLimiter, RateLimiterError};
use sampler::{PriorityTree, Rng};
use table::{Table, WindowOut};

/// Why the replay server failed; every variant names the file or service.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The rate limiter settings cannot work.
    #[error("replay config: {0}")]
    RateLimiter(#[from] RateLimiterError),
    /// A snapshot could not be written.
    #[error("writing replay snapshot {path}: {source}")]
    WriteSnapshot {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A snapshot could not be read or is corrupt.
    #[error("reading replay snapshot {path}: {reason}")]
    ReadSnapshot {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A snapshot was made with another capacity or sampler than the config asks for.
    #[error("replay snapshot {path} holds {found}, but the config asks for {expected}")]
    SnapshotMismatch {
        /// The file.
        path: PathBuf,
        /// What the snapshot holds.
        found: String,
        /// What the config asks for.
        expected: String,
    },
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] alsac_common::transport::TransportError),
    /// Another I/O failure (run directory, signals).
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// The table, its sampler and its rate limiter: everything a snapshot holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayTable {
    /// The stored transitions.
    pub table: Table,
    /// Priorities (prioritized sampling only).
    pub priorities: Option<PriorityTree>,
    /// The rate limiter and its counters.
    pub limiter: RateLimiter,
    /// The sampling generator.
    pub rng: Rng,
    /// Transitions dropped for NaN or infinite values.
    pub rejected_non_finite: u64,
    /// Sampled transitions in total.
    pub sampled: u64,
}

impl ReplayTable {
    /// An empty table as the config says; `batch_size` is the learner's batch, which the rate
    /// limiter's error buffer must be able to hold.
    pub fn new(config: &ReplayConfig, batch_size: usize, seed: u64) -> Result<Self, ReplayError> {
        let capacity = config.capacity as usize;
        Ok(Self {
            table: Table::new(capacity),
            priorities: match config.sampler {
                SamplerKind::Uniform => None,
                SamplerKind::Prioritized => {
                    Some(PriorityTree::new(capacity, config.priority_exponent as f64))
                }
            },
            limiter: RateLimiter::new(
                config.samples_per_insert,
                config.min_size,
                config.samples_per_insert_error_buffer,
                batch_size,
            )?,
            rng: Rng::new(seed ^ 0x5245_504c_4159),
            rejected_non_finite: 0,
            sampled: 0,
        })
    }

    /// Items held.
    pub fn len(&self) -> usize {
        self.table.len()
    }

    /// True when nothing is held.
    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    /// Stores `t` unless it holds a NaN or infinity (then it is dropped and counted).
    /// Returns the key, if stored.
    pub fn insert(&mut self, t: &Transition) -> Option<u64> {
        if !t.is_finite() {
            self.rejected_non_finite += 1;
            return None;
        }
        let key = self.table.insert(t);
        if let Some(p) = self.priorities.as_mut() {
            p.on_insert((key % self.table.capacity() as u64) as usize);
        }
        self.limiter.on_insert();
        Some(key)
    }

    /// Fills `out` with a batch of `out.layout.batch_size` items (importance exponent `beta`
    /// for prioritized sampling) and counts it with the rate limiter. The caller checks
    /// [`RateLimiter::can_sample`] first.
    pub fn sample_into(&mut self, out: SampledBatchMut<'_>, beta: f64) {
        let layout = out.layout;
        let (b, k) = (layout.batch_size, layout.history_len);
        let n = self.table.len();
        let window = (k + 1) * OBS_DIM;
        let mut slots = [0usize; 64];
        let mut start = 0;
        while start < b {
            let chunk = (b - start).min(slots.len());
            let slots = &mut slots[..chunk];
            let weights = &mut out.weights[start..start + chunk];
            match self.priorities.as_ref() {
                Some(tree) => tree.sample(&mut self.rng, n, beta, slots, weights),
                None => {
                    for s in slots.iter_mut() {
                        *s = self.rng.below(n as u64) as usize;
                    }
                    weights.fill(1.0);
                }
            }
            for (j, &slot) in slots.iter().enumerate() {
                let i = start + j;
                let key = self.table.key_at(slot);
                out.keys[i] = key;
                self.table.write_window(
                    key,
                    k,
                    WindowOut {
                        states: &mut out.states[i * window..(i + 1) * window],
                        mask: &mut out.mask[i * (k + 1)..(i + 1) * (k + 1)],
                        action: &mut out.actions
                            [i * layout.action_dim..(i + 1) * layout.action_dim],
                    },
                );
                let one = self.table.scalars(key);
                out.rewards[i] = one.reward;
                out.terminals[i] = f32::from(u8::from(one.terminal));
                out.truncations[i] = f32::from(u8::from(one.truncated));
                out.costs[i] = f32::from(u8::from(one.cost));
            }
            start += chunk;
        }
        self.limiter.on_sample(b);
        self.sampled += b as u64;
    }

    /// Sets new priorities; keys that were evicted meanwhile are ignored. Returns how many
    /// were applied.
    pub fn update_priorities(&mut self, updates: &[alsac_common::wire::PriorityUpdate]) -> usize {
        let Some(tree) = self.priorities.as_mut() else {
            return 0;
        };
        let cap = self.table.capacity() as u64;
        let mut applied = 0;
        for u in updates {
            if self.table.is_live(u.key) {
                tree.update((u.key % cap) as usize, u.priority as f64);
                applied += 1;
            }
        }
        applied
    }
}
