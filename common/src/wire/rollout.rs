//! PPO's on-policy message: one rollout segment, T consecutive steps of one env collected by
//! one policy version, published on `rollouts` as `[f32]` laid out by [`SegmentLayout`] under a
//! [`RolloutHeader`] (which carries the value of the state after the last step, the bootstrap).
//!
//! Columns in order: `states[T][K][30]` (the window each action was chosen from),
//! `mask[T][K]`, `actions[T][3]` (sampled, before the env clips them), then one float per step
//! each: `log_probs`, `values`, `rewards`, `terminals` (0/1), `truncated` (0/1), `next_values`
//! (V of the state after a truncated step, 0 elsewhere), `costs` (1 where the step ended with
//! an arm link within the collision distance of an obstacle, else 0: what PPO's Lagrangian
//! constrains, `learner::ppo::Lagrange`).

use super::{ActorId, EnvId, Header, MessageKind, WireError, WireHeader, ACTION_DIM, OBS_DIM};
use iceoryx2::prelude::ZeroCopySend;

/// The user header of a rollout segment.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::RolloutHeader")]
pub struct RolloutHeader {
    /// The common header (`policy_version`: the weights that acted).
    pub header: Header,
    /// The actor that collected it.
    pub actor: ActorId,
    /// The env within that actor.
    pub env: EnvId,
    /// T.
    pub steps: u32,
    /// K.
    pub history_len: u32,
    /// V of the state after the last step (read unless that step ended its episode).
    pub bootstrap_value: f32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl WireHeader for RolloutHeader {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

/// The shape of a segment's payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SegmentLayout {
    /// T.
    pub steps: usize,
    /// K.
    pub history_len: usize,
}

impl SegmentLayout {
    /// Floats per step: the window, its mask, the action and seven scalars.
    pub fn floats_per_step(&self) -> usize {
        self.history_len * (OBS_DIM + 1) + ACTION_DIM + 7
    }

    /// Floats of the whole payload.
    pub fn float_len(&self) -> usize {
        self.steps * self.floats_per_step()
    }

    /// Where each column ends: states, mask, actions, log_probs, values, rewards, terminals,
    /// truncated, next_values, costs.
    fn ends(&self) -> [usize; 10] {
        let (t, k) = (self.steps, self.history_len);
        let lens = [t * k * OBS_DIM, t * k, t * ACTION_DIM, t, t, t, t, t, t, t];
        let mut ends = [0usize; 10];
        let mut at = 0;
        for (e, l) in ends.iter_mut().zip(lens) {
            at += l;
            *e = at;
        }
        ends
    }
}

/// A segment's columns, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct RolloutSegment<'a> {
    /// Its shape.
    pub layout: SegmentLayout,
    /// `[T][K][30]`.
    pub states: &'a [f32],
    /// `[T][K]`.
    pub mask: &'a [f32],
    /// `[T][3]`.
    pub actions: &'a [f32],
    /// `[T]`.
    pub log_probs: &'a [f32],
    /// `[T]`.
    pub values: &'a [f32],
    /// `[T]`.
    pub rewards: &'a [f32],
    /// `[T]`, 0 or 1.
    pub terminals: &'a [f32],
    /// `[T]`, 0 or 1.
    pub truncated: &'a [f32],
    /// `[T]`.
    pub next_values: &'a [f32],
    /// `[T]`: 1 where the step collided, else 0.
    pub costs: &'a [f32],
}

/// A segment's columns, writable (the actor fills them in place).
#[derive(Debug)]
pub struct RolloutSegmentMut<'a> {
    /// `[T][K][30]`.
    pub states: &'a mut [f32],
    /// `[T][K]`.
    pub mask: &'a mut [f32],
    /// `[T][3]`.
    pub actions: &'a mut [f32],
    /// `[T]`.
    pub log_probs: &'a mut [f32],
    /// `[T]`.
    pub values: &'a mut [f32],
    /// `[T]`.
    pub rewards: &'a mut [f32],
    /// `[T]`.
    pub terminals: &'a mut [f32],
    /// `[T]`.
    pub truncated: &'a mut [f32],
    /// `[T]`.
    pub next_values: &'a mut [f32],
    /// `[T]`: 1 where the step collided, else 0.
    pub costs: &'a mut [f32],
}

fn malformed(found: usize, expected: usize) -> WireError {
    WireError::BadLength {
        message: "RolloutSegment",
        found: found * 4,
        expected: expected * 4,
    }
}

impl<'a> RolloutSegment<'a> {
    /// Checks a received segment: its header (magic, version, kind), its shape against the
    /// learner's K and the largest T it accepts, the payload's length, and that every float is
    /// finite and every flag and mask entry is 0 or 1. Nothing is read before the header passes.
    pub fn parse(
        header: &RolloutHeader,
        floats: &'a [f32],
        history_len: usize,
        max_steps: usize,
    ) -> Result<Self, WireError> {
        header.header.validate(MessageKind::RolloutSegment)?;
        let layout = SegmentLayout {
            steps: header.steps as usize,
            history_len: header.history_len as usize,
        };
        if layout.history_len != history_len || layout.steps == 0 || layout.steps > max_steps {
            return Err(WireError::BadShape {
                message: "RolloutSegment",
                found: (layout.steps, layout.history_len),
                expected: (max_steps, history_len),
            });
        }
        if !header.bootstrap_value.is_finite() || floats.iter().any(|v| !v.is_finite()) {
            return Err(WireError::NonFinite {
                message: "RolloutSegment",
            });
        }
        let seg = Self::parse_checked(layout, floats)?;
        let binary = |v: &f32| *v == 0.0 || *v == 1.0;
        if !(seg.mask.iter().all(binary)
            && seg.terminals.iter().all(binary)
            && seg.truncated.iter().all(binary)
            && seg.costs.iter().all(binary))
        {
            return Err(WireError::NonFinite {
                message: "RolloutSegment (a mask or flag other than 0 or 1)",
            });
        }
        Ok(seg)
    }

    /// Splits a payload of `layout.float_len()` floats into its columns, checking only the
    /// length (for payloads [`RolloutSegment::parse`] already passed).
    pub fn parse_checked(layout: SegmentLayout, floats: &'a [f32]) -> Result<Self, WireError> {
        if floats.len() != layout.float_len() {
            return Err(malformed(floats.len(), layout.float_len()));
        }
        let [e0, e1, e2, e3, e4, e5, e6, e7, e8, _] = layout.ends();
        Ok(Self {
            layout,
            states: &floats[..e0],
            mask: &floats[e0..e1],
            actions: &floats[e1..e2],
            log_probs: &floats[e2..e3],
            values: &floats[e3..e4],
            rewards: &floats[e4..e5],
            terminals: &floats[e5..e6],
            truncated: &floats[e6..e7],
            next_values: &floats[e7..e8],
            costs: &floats[e8..],
        })
    }
}

impl<'a> RolloutSegmentMut<'a> {
    /// Splits a payload of `layout.float_len()` floats into its columns.
    pub fn split(layout: SegmentLayout, floats: &'a mut [f32]) -> Result<Self, WireError> {
        if floats.len() != layout.float_len() {
            return Err(malformed(floats.len(), layout.float_len()));
        }
        let [e0, e1, e2, e3, e4, e5, e6, e7, e8, _] = layout.ends();
        let (states, rest) = floats.split_at_mut(e0);
        let (mask, rest) = rest.split_at_mut(e1 - e0);
        let (actions, rest) = rest.split_at_mut(e2 - e1);
        let (log_probs, rest) = rest.split_at_mut(e3 - e2);
        let (values, rest) = rest.split_at_mut(e4 - e3);
        let (rewards, rest) = rest.split_at_mut(e5 - e4);
        let (terminals, rest) = rest.split_at_mut(e6 - e5);
        let (truncated, rest) = rest.split_at_mut(e7 - e6);
        let (next_values, costs) = rest.split_at_mut(e8 - e7);
        Ok(Self {
            states,
            mask,
            actions,
            log_probs,
            values,
            rewards,
            terminals,
            truncated,
            next_values,
            costs,
        })
    }
}
