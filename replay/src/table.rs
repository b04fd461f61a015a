//! The replay table's storage: a fixed-capacity ring of float columns that remembers which
//! transitions follow each other within an episode, so it can serve K-step windows.
//!
//! Every inserted transition gets a key, the insert count at its arrival (0, 1, 2, ...); its
//! slot is `key % capacity`, and a key is live while `key + capacity > next key` (FIFO
//! eviction). Each item remembers the key of its predecessor in the same actor, environment
//! and episode, so a window `s_{t-K+1} .. s_t, s_{t+1}` is assembled by walking back at most
//! K - 1 links; a link to another episode, another actor or an evicted item ends the walk and
//! the rest of the window is zero padding with mask 0.

use std::collections::BTreeMap;

use alsac_common::wire::{ActorId, EnvId, EpisodeId, Transition, ACTION_DIM, OBS_DIM};

/// "No predecessor".
pub const NO_KEY: u64 = u64::MAX;

/// Where an episode stream (one environment of one actor) last left off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamTail {
    /// The episode of the last item.
    pub episode: EpisodeId,
    /// Its step index.
    pub step: u32,
    /// Its key.
    pub key: u64,
    /// It ended its episode.
    pub ended: bool,
}

/// The ring of transitions.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    capacity: usize,
    /// Keys handed out so far (= total inserts).
    next_key: u64,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<u8>,
    truncations: Vec<u8>,
    costs: Vec<u8>,
    prev: Vec<u64>,
    streams: BTreeMap<(ActorId, EnvId), StreamTail>,
}

/// Writes one element per page: zeroed allocations are mapped lazily by the kernel, and a
/// plain write of zeros may be elided because the compiler knows the memory is zero.
fn resident<T: Copy + Default>(mut v: Vec<T>) -> Vec<T> {
    let per_page = (4096 / std::mem::size_of::<T>().max(1)).max(1);
    for i in (0..v.len()).step_by(per_page) {
        // SAFETY: `i < v.len()`, so the pointer is in bounds and aligned.
        unsafe { std::ptr::write_volatile(v.as_mut_ptr().add(i), T::default()) };
    }
    v
}

/// One window copied out of the table.
#[derive(Debug)]
pub struct WindowOut<'a> {
    /// `[K+1][D]` states.
    pub states: &'a mut [f32],
    /// `[K+1]` mask.
    pub mask: &'a mut [f32],
    /// `[A]` action.
    pub action: &'a mut [f32],
}

impl Table {
    /// An empty table of `capacity` transitions; all memory is allocated and made resident
    /// here, so the process's memory use is `capacity x BYTES_PER_ITEM` from the start and
    /// inserts never page-fault.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            next_key: 0,
            obs: resident(vec![0.0; capacity * OBS_DIM]),
            next_obs: resident(vec![0.0; capacity * OBS_DIM]),
            actions: resident(vec![0.0; capacity * ACTION_DIM]),
            rewards: resident(vec![0.0; capacity]),
            terminals: resident(vec![0; capacity]),
            truncations: resident(vec![0; capacity]),
            costs: resident(vec![0; capacity]),
            prev: vec![NO_KEY; capacity],
            streams: BTreeMap::new(),
        }
    }

    /// Bytes held per transition slot.
    pub const BYTES_PER_ITEM: usize = (2 * OBS_DIM + ACTION_DIM + 1) * 4 + 3 + 8;

    /// Bytes held by the columns.
    pub fn bytes(&self) -> usize {
        self.capacity * Self::BYTES_PER_ITEM
    }

    /// Transitions the table can hold.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions held now.
    pub fn len(&self) -> usize {
        (self.next_key as usize).min(self.capacity)
    }

    /// True when nothing was inserted.
    pub fn is_empty(&self) -> bool {
        self.next_key == 0
    }

    /// Total inserts since the table was created (snapshots included).
    pub fn inserted(&self) -> u64 {
        self.next_key
    }

    /// True while `key` is held (not yet evicted, already inserted).
    pub fn is_live(&self, key: u64) -> bool {
        key < self.next_key && key + self.capacity as u64 >= self.next_key
    }

    /// The key held in `slot` (slots are `0..len()`).
    pub fn key_at(&self, slot: usize) -> u64 {
        let slot = slot as u64;
        let cap = self.capacity as u64;
        if self.next_key <= cap {
            slot
        } else {
            // The newest key in this slot.
            let base = (self.next_key - 1) / cap * cap + slot;
            if base < self.next_key {
                base
            } else {
                base - cap
            }
        }
    }

    fn slot(&self, key: u64) -> usize {
        (key % self.capacity as u64) as usize
    }

    /// Stores `t` (the oldest item is evicted when full) and returns its key.
    pub fn insert(&mut self, t: &Transition) -> u64 {
        let key = self.next_key;
        let s = self.slot(key);
        let stream = (t.actor, t.env);
        let prev = match self.streams.get(&stream) {
            Some(tail)
                if !tail.ended
                    && tail.episode == t.episode
                    && tail.step.checked_add(1) == Some(t.step)
                    && self.is_live(tail.key) =>
            {
                tail.key
            }
            _ => NO_KEY,
        };
        self.obs[s * OBS_DIM..(s + 1) * OBS_DIM].copy_from_slice(&t.obs);
        self.next_obs[s * OBS_DIM..(s + 1) * OBS_DIM].copy_from_slice(&t.next_obs);
        self.actions[s * ACTION_DIM..(s + 1) * ACTION_DIM].copy_from_slice(&t.action);
        self.rewards[s] = t.reward;
        self.terminals[s] = t.terminal;
        self.truncations[s] = t.truncated;
        self.costs[s] = t.cost;
        self.prev[s] = prev;
        self.streams.insert(
            stream,
            StreamTail {
                episode: t.episode,
                step: t.step,
                key,
                ended: t.ends_episode(),
            },
        );
        self.next_key += 1;
        key
    }

    /// Reward, terminal, truncation and cost flags of a live key.
    pub fn scalars(&self, key: u64) -> Scalars {
        let s = self.slot(key);
        Scalars {
            reward: self.rewards[s],
            terminal: self.terminals[s] != 0,
            truncated: self.truncations[s] != 0,
            cost: self.costs[s] != 0,
        }
    }

    /// Writes the window of `key` (history `k`): `states[0..k]` are `s_{t-k+1} .. s_t`,
    /// `states[k]` is `s_{t+1}`; padding before the episode start is zero with mask 0.
    pub fn write_window(&self, key: u64, k: usize, out: WindowOut<'_>) {
        debug_assert!(self.is_live(key));
        debug_assert_eq!(out.states.len(), (k + 1) * OBS_DIM);
        let s = self.slot(key);
        out.states[k * OBS_DIM..].copy_from_slice(&self.next_obs[s * OBS_DIM..(s + 1) * OBS_DIM]);
        out.mask[k] = 1.0;
        out.action
            .copy_from_slice(&self.actions[s * ACTION_DIM..(s + 1) * ACTION_DIM]);
        let mut cursor = Some(key);
        for j in (0..k).rev() {
            let dst = &mut out.states[j * OBS_DIM..(j + 1) * OBS_DIM];
            match cursor {
                Some(c) => {
                    let cs = self.slot(c);
                    dst.copy_from_slice(&self.obs[cs * OBS_DIM..(cs + 1) * OBS_DIM]);
                    out.mask[j] = 1.0;
                    let p = self.prev[cs];
                    cursor = (p != NO_KEY && self.is_live(p)).then_some(p);
                }
                None => {
                    dst.fill(0.0);
                    out.mask[j] = 0.0;
                }
            }
        }
    }

    /// The raw columns, for snapshots.
    pub(crate) fn parts(&self) -> TableParts<'_> {
        TableParts {
            capacity: self.capacity,
            next_key: self.next_key,
            obs: &self.obs,
            next_obs: &self.next_obs,
            actions: &self.actions,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncations: &self.truncations,
            costs: &self.costs,
            prev: &self.prev,
            streams: &self.streams,
        }
    }

    /// Rebuilds a table from snapshot columns.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        capacity: usize,
        next_key: u64,
        obs: Vec<f32>,
        next_obs: Vec<f32>,
        actions: Vec<f32>,
        rewards: Vec<f32>,
        terminals: Vec<u8>,
        truncations: Vec<u8>,
        costs: Vec<u8>,
        prev: Vec<u64>,
        streams: BTreeMap<(ActorId, EnvId), StreamTail>,
    ) -> Self {
        Self {
            capacity,
            next_key,
            obs,
            next_obs,
            actions,
            rewards,
            terminals,
            truncations,
            costs,
            prev,
            streams,
        }
    }
}

/// The one-float columns of an item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scalars {
    /// The reward received.
    pub reward: f32,
    /// `next_obs` is terminal.
    pub terminal: bool,
    /// The episode was cut by the time limit after this step.
    pub truncated: bool,
    /// The step collided (the constraint's cost).
    pub cost: bool,
}

/// Borrowed columns of a [`Table`].
pub(crate) struct TableParts<'a> {
    pub capacity: usize,
    pub next_key: u64,
    pub obs: &'a [f32],
    pub next_obs: &'a [f32],
    pub actions: &'a [f32],
    pub rewards: &'a [f32],
    pub terminals: &'a [u8],
    pub truncations: &'a [u8],
    pub costs: &'a [u8],
    pub prev: &'a [u64],
    pub streams: &'a BTreeMap<(ActorId, EnvId), StreamTail>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(actor: u32, env: u32, episode: u64, step: u32, tag: f32) -> Transition {
        let mut t = Transition {
            actor: ActorId(actor),
            env: EnvId(env),
            episode: EpisodeId(episode),
            step,
            ..Transition::default()
        };
        t.obs = [tag; OBS_DIM];
        t.next_obs = [tag + 0.5; OBS_DIM];
        t.action = [tag; ACTION_DIM];
        t
    }

    fn window(table: &Table, key: u64, k: usize) -> (Vec<f32>, Vec<f32>) {
        let mut states = vec![-1.0; (k + 1) * OBS_DIM];
        let mut mask = vec![-1.0; k + 1];
        let mut action = vec![0.0; ACTION_DIM];
        table.write_window(
            key,
            k,
            WindowOut {
                states: &mut states,
                mask: &mut mask,
                action: &mut action,
            },
        );
        // One float per state is enough to identify it.
        (states.chunks(OBS_DIM).map(|s| s[0]).collect(), mask)
    }

    #[test]
    fn windows_follow_one_episode_and_pad_its_start() {
        let mut table = Table::new(100);
        // Two actors interleaved; actor 0's episode 0 has 3 steps, then episode 1 starts.
        let k0 = table.insert(&t(0, 0, 0, 0, 1.0));
        table.insert(&t(1, 0, 0, 0, 100.0));
        let k1 = table.insert(&t(0, 0, 0, 1, 2.0));
        table.insert(&t(1, 0, 0, 1, 101.0));
        let mut last = t(0, 0, 0, 2, 3.0);
        last.truncated = 1;
        let k2 = table.insert(&last);
        let k3 = table.insert(&t(0, 0, 1, 0, 10.0));
        let k4 = table.insert(&t(0, 0, 1, 1, 11.0));

        assert_eq!(
            window(&table, k0, 3),
            (vec![0.0, 0.0, 1.0, 1.5], vec![0.0, 0.0, 1.0, 1.0])
        );
        assert_eq!(
            window(&table, k1, 3),
            (vec![0.0, 1.0, 2.0, 2.5], vec![0.0, 1.0, 1.0, 1.0])
        );
        assert_eq!(
            window(&table, k2, 3),
            (vec![1.0, 2.0, 3.0, 3.5], vec![1.0; 4])
        );
        // A new episode of the same env never reaches back into the old one.
        assert_eq!(
            window(&table, k3, 3),
            (vec![0.0, 0.0, 10.0, 10.5], vec![0.0, 0.0, 1.0, 1.0])
        );
        assert_eq!(
            window(&table, k4, 3),
            (vec![0.0, 10.0, 11.0, 11.5], vec![0.0, 1.0, 1.0, 1.0])
        );
        // The next-state window is the state window shifted by one: states[1..] of k1 are
        // s_1 .. s_2 of k2's window.
        let (w1, _) = window(&table, k1, 3);
        let (w2, _) = window(&table, k2, 3);
        assert_eq!(w1[2], w2[1]);
    }

    #[test]
    fn a_gap_in_steps_breaks_the_chain() {
        let mut table = Table::new(10);
        table.insert(&t(0, 0, 0, 0, 1.0));
        let k = table.insert(&t(0, 0, 0, 2, 3.0)); // step 1 never arrived
        assert_eq!(
            window(&table, k, 2),
            (vec![0.0, 3.0, 3.5], vec![0.0, 1.0, 1.0])
        );
    }

    #[test]
    fn eviction_is_fifo_and_evicted_predecessors_become_padding() {
        let mut table = Table::new(3);
        for step in 0..5 {
            table.insert(&t(0, 0, 0, step, step as f32));
        }
        assert_eq!(table.len(), 3);
        assert!(!table.is_live(1) && table.is_live(2) && table.is_live(4));
        let keys: Vec<u64> = (0..3).map(|s| table.key_at(s)).collect();
        assert_eq!(keys, vec![3, 4, 2]);
        // Key 2's predecessor (key 1) was evicted: padding, not stale data.
        assert_eq!(
            window(&table, 2, 3),
            (vec![0.0, 0.0, 2.0, 2.5], vec![0.0, 0.0, 1.0, 1.0])
        );
        assert_eq!(
            window(&table, 4, 3),
            (vec![2.0, 3.0, 4.0, 4.5], vec![1.0; 4])
        );
    }
}
