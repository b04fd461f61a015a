//! The `samples` service's messages: [`SampleRequest`], [`SampleStatus`],
//! [`SampledBatchHeader`], the sampled batch's column layout ([`BatchLayout`]) read and written
//! in place ([`SampledBatch`], [`SampledBatchMut`]), and the [`PriorityUpdate`]s that come back
//! for its keys.

use super::{Header, WireError, WireHeader};
use iceoryx2::prelude::ZeroCopySend;

/// Asks the replay server for a batch.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::SampleRequest")]
pub struct SampleRequest {
    /// The common header.
    pub header: Header,
    /// Transitions wanted.
    pub batch_size: u32,
    /// Importance-sampling exponent beta for prioritized replay (ignored by uniform sampling).
    pub beta: f32,
    /// How long the server may hold the request while the rate limiter blocks sampling, ms.
    pub max_wait_ms: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// How the replay server answered a [`SampleRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum SampleStatus {
    /// The payload holds the batch.
    Ok = 0,
    /// The table holds fewer items than its minimum size; try again later.
    NotReady = 1,
    /// The rate limiter kept the request waiting for `max_wait_ms`; try again.
    RateLimited = 2,
    /// The request asks for more than the table can ever hold, or for nothing.
    BadRequest = 3,
}

impl SampleStatus {
    /// Decodes the `status` field of a [`SampledBatchHeader`].
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Ok),
            1 => Some(Self::NotReady),
            2 => Some(Self::RateLimited),
            3 => Some(Self::BadRequest),
            _ => None,
        }
    }
}

/// The header of a sampled batch; the payload is laid out by [`BatchLayout`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("alsac::SampledBatchHeader")]
pub struct SampledBatchHeader {
    /// The common header.
    pub header: Header,
    /// A [`SampleStatus`] as `u32`.
    pub status: u32,
    /// Transitions in the batch (0 unless `status` is Ok).
    pub batch_size: u32,
    /// History length K: each item holds K + 1 consecutive states.
    pub history_len: u32,
    /// Floats per state.
    pub obs_dim: u32,
    /// Floats per action.
    pub action_dim: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Items in the table when the batch was drawn.
    pub table_size: u64,
    /// Items the table must hold before it serves samples.
    pub min_size: u64,
}

impl WireHeader for SampledBatchHeader {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

impl WireHeader for SampleRequest {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

/// Where each named column of a [`SampledBatch`] lies in the payload bytes.
///
/// Sections in order: `keys: u64[B]`, then f32 columns `states[B][K+1][D]`,
/// `mask[B][K+1]`, `actions[B][A]`, `rewards[B]`, `terminals[B]`, `truncations[B]`,
/// `costs[B]`, `weights[B]`. The keys come first so every section is aligned for its element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLayout {
    /// B: transitions in the batch.
    pub batch_size: usize,
    /// K: history length.
    pub history_len: usize,
    /// D: floats per state.
    pub obs_dim: usize,
    /// A: floats per action.
    pub action_dim: usize,
}

impl BatchLayout {
    /// States per item: the K states ending at t, and t + 1.
    pub fn window(&self) -> usize {
        self.history_len + 1
    }

    fn float_counts(&self) -> [usize; 8] {
        let b = self.batch_size;
        [
            b * self.window() * self.obs_dim,
            b * self.window(),
            b * self.action_dim,
            b,
            b,
            b,
            b,
            b,
        ]
    }

    /// Total payload bytes.
    pub fn byte_len(&self) -> usize {
        self.batch_size * 8 + self.float_counts().iter().sum::<usize>() * 4
    }

    /// The layout a header announces.
    pub fn of(header: &SampledBatchHeader) -> Self {
        Self {
            batch_size: header.batch_size as usize,
            history_len: header.history_len as usize,
            obs_dim: header.obs_dim as usize,
            action_dim: header.action_dim as usize,
        }
    }
}

/// A sampled batch's named columns over any storage, never a tuple: borrowed from shared
/// memory ([`SampledBatch`]), writable over the server's loaned response ([`SampledBatchMut`]),
/// or owned ([`OwnedBatch`], a copy a learner keeps while its next batch is drawn). One
/// declaration of the columns serves all three.
///
/// Item `i`'s window is `states[i]`, K + 1 states `s_{t-K+1} .. s_t, s_{t+1}`; the state window
/// is its first K, the next-state window its last K. `mask` is 1 for real states and 0 for the
/// zero padding before an episode's start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchColumns<K, F> {
    /// The shape of every column.
    pub layout: BatchLayout,
    /// Table keys of the items, for priority updates.
    pub keys: K,
    /// `[B][K+1][D]` state windows.
    pub states: F,
    /// `[B][K+1]`: 1 for a real state, 0 for padding.
    pub mask: F,
    /// `[B][A]` actions taken at `s_t`.
    pub actions: F,
    /// `[B]` rewards.
    pub rewards: F,
    /// `[B]` 1.0 where `s_{t+1}` is terminal.
    pub terminals: F,
    /// `[B]` 1.0 where the episode was truncated after `t`.
    pub truncations: F,
    /// `[B]` 1.0 where the step collided (the constraint's cost, [`Transition::cost`]).
    ///
    /// [`Transition::cost`]: crate::wire::Transition::cost
    pub costs: F,
    /// `[B]` importance-sampling weights (all 1 for uniform sampling).
    pub weights: F,
}

/// A sampled batch borrowed from shared memory.
pub type SampledBatch<'a> = BatchColumns<&'a [u64], &'a [f32]>;

/// The writable form of a [`SampledBatch`], over the server's loaned response memory.
pub type SampledBatchMut<'a> = BatchColumns<&'a mut [u64], &'a mut [f32]>;

/// A sampled batch in its own memory.
pub type OwnedBatch = BatchColumns<Vec<u64>, Vec<f32>>;

impl OwnedBatch {
    /// Zeroed columns of `layout`'s sizes.
    pub fn zeroed(layout: BatchLayout) -> Self {
        let [states, mask, actions, rewards, terminals, truncations, costs, weights] =
            layout.float_counts().map(|n| vec![0.0f32; n]);
        Self {
            layout,
            keys: vec![0; layout.batch_size],
            states,
            mask,
            actions,
            rewards,
            terminals,
            truncations,
            costs,
            weights,
        }
    }

    /// Copies `b` into these columns, reusing their memory (no allocation once they are as
    /// large as `b`).
    pub fn copy_from(&mut self, b: &SampledBatch<'_>) {
        fn copy<T: Copy>(dst: &mut Vec<T>, src: &[T]) {
            dst.clear();
            dst.extend_from_slice(src);
        }
        self.layout = b.layout;
        copy(&mut self.keys, b.keys);
        copy(&mut self.states, b.states);
        copy(&mut self.mask, b.mask);
        copy(&mut self.actions, b.actions);
        copy(&mut self.rewards, b.rewards);
        copy(&mut self.terminals, b.terminals);
        copy(&mut self.truncations, b.truncations);
        copy(&mut self.costs, b.costs);
        copy(&mut self.weights, b.weights);
    }

    /// The columns, borrowed.
    pub fn view(&self) -> SampledBatch<'_> {
        BatchColumns {
            layout: self.layout,
            keys: &self.keys,
            states: &self.states,
            mask: &self.mask,
            actions: &self.actions,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncations: &self.truncations,
            costs: &self.costs,
            weights: &self.weights,
        }
    }

    /// The columns, writable.
    pub fn view_mut(&mut self) -> SampledBatchMut<'_> {
        BatchColumns {
            layout: self.layout,
            keys: &mut self.keys,
            states: &mut self.states,
            mask: &mut self.mask,
            actions: &mut self.actions,
            rewards: &mut self.rewards,
            terminals: &mut self.terminals,
            truncations: &mut self.truncations,
            costs: &mut self.costs,
            weights: &mut self.weights,
        }
    }
}

impl BatchLayout {
    /// Checks that `len` payload bytes fit this layout; the byte offset of the float columns.
    fn check(&self, len: usize) -> Result<usize, WireError> {
        let expected = self.byte_len();
        if len != expected {
            return Err(WireError::BadLength {
                message: "SampledBatch",
                found: len,
                expected,
            });
        }
        Ok(self.batch_size * 8)
    }

    /// Ends of the float columns in the float section: states, mask, actions, rewards,
    /// terminals, truncations, costs (weights run to the end).
    fn float_ends(&self) -> [usize; 7] {
        let c = self.float_counts();
        let mut ends = [0; 7];
        let mut at = 0;
        for (e, n) in ends.iter_mut().zip(c) {
            at += n;
            *e = at;
        }
        ends
    }
}

const MISALIGNED: WireError = WireError::Misaligned {
    message: "SampledBatch",
};

impl<'a> BatchColumns<&'a [u64], &'a [f32]> {
    /// Reads the columns out of payload bytes laid out by `layout`.
    pub fn parse(layout: BatchLayout, bytes: &'a [u8]) -> Result<Self, WireError> {
        let (key_bytes, rest) = bytes.split_at(layout.check(bytes.len())?);
        let keys: &[u64] = bytemuck::try_cast_slice(key_bytes).map_err(|_| MISALIGNED)?;
        let floats: &[f32] = bytemuck::try_cast_slice(rest).map_err(|_| MISALIGNED)?;
        let [e0, e1, e2, e3, e4, e5, e6] = layout.float_ends();
        Ok(Self {
            layout,
            keys,
            states: &floats[..e0],
            mask: &floats[e0..e1],
            actions: &floats[e1..e2],
            rewards: &floats[e2..e3],
            terminals: &floats[e3..e4],
            truncations: &floats[e4..e5],
            costs: &floats[e5..e6],
            weights: &floats[e6..],
        })
    }
}

impl<'a> BatchColumns<&'a mut [u64], &'a mut [f32]> {
    /// Splits payload bytes laid out by `layout` into writable columns.
    pub fn parse(layout: BatchLayout, bytes: &'a mut [u8]) -> Result<Self, WireError> {
        let (key_bytes, rest) = bytes.split_at_mut(layout.check(bytes.len())?);
        let keys: &mut [u64] = bytemuck::try_cast_slice_mut(key_bytes).map_err(|_| MISALIGNED)?;
        let floats: &mut [f32] = bytemuck::try_cast_slice_mut(rest).map_err(|_| MISALIGNED)?;
        let [e0, e1, e2, e3, e4, e5, e6] = layout.float_ends();
        let (states, rest) = floats.split_at_mut(e0);
        let (mask, rest) = rest.split_at_mut(e1 - e0);
        let (actions, rest) = rest.split_at_mut(e2 - e1);
        let (rewards, rest) = rest.split_at_mut(e3 - e2);
        let (terminals, rest) = rest.split_at_mut(e4 - e3);
        let (truncations, rest) = rest.split_at_mut(e5 - e4);
        let (costs, weights) = rest.split_at_mut(e6 - e5);
        Ok(Self {
            layout,
            keys,
            states,
            mask,
            actions,
            rewards,
            terminals,
            truncations,
            costs,
            weights,
        })
    }
}

/// A new priority for one sampled item (prioritized replay).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::PriorityUpdate")]
pub struct PriorityUpdate {
    /// The item's table key, from [`SampledBatch::keys`].
    pub key: u64,
    /// The new priority (typically |TD error| + epsilon), before the exponent alpha.
    pub priority: f32,
    /// Reserved, zero.
    pub reserved: u32,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{ACTION_DIM, OBS_DIM};

    #[test]
    fn batch_layout_round_trips_named_columns() {
        let layout = BatchLayout {
            batch_size: 3,
            history_len: 2,
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
        };
        let mut storage = vec![0u64; layout.byte_len().div_ceil(8)];
        let bytes = &mut bytemuck::cast_slice_mut::<u64, u8>(&mut storage)[..layout.byte_len()];
        {
            let b = SampledBatchMut::parse(layout, bytes).expect("layout fits");
            assert_eq!(b.states.len(), 3 * 3 * OBS_DIM);
            assert_eq!(b.mask.len(), 9);
            b.keys[2] = u64::MAX - 5;
            b.weights[2] = 0.25;
            b.actions[8] = -1.0;
            b.truncations[0] = 1.0;
            b.costs[1] = 1.0;
        }
        let b = SampledBatch::parse(layout, bytes).expect("layout fits");
        assert_eq!(b.keys[2], u64::MAX - 5);
        assert_eq!(b.weights[2], 0.25);
        assert_eq!(b.actions[8], -1.0);
        assert_eq!(
            (b.truncations, b.costs),
            (&[1.0, 0.0, 0.0][..], &[0.0, 1.0, 0.0][..])
        );
        assert_eq!(b.weights[..2], [0.0, 0.0]);
        assert!(matches!(
            SampledBatch::parse(layout, &bytes[..bytes.len() - 4]),
            Err(WireError::BadLength { .. })
        ));
    }
}
