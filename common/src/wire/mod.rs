//! Every message that crosses a process boundary, and the header that guards it.
//!
//! Each message is a `#[repr(C)]` value placed straight into iceoryx2 shared memory. Every
//! sample on every service carries a [`Header`] (as the iceoryx2 user header) with a magic
//! number, the wire-format version, the message kind, the sender, a per-sender sequence number
//! and the policy version. Receivers check it with [`Header::validate`] before touching the
//! payload, so a peer built from another wire version is rejected and counted, never misread.
//!
//! | message | service | payload |
//! |---|---|---|
//! | [`Transition`] | `transitions` | `[Transition]`, a batch from one actor |
//! | [`EpisodeSummary`] | `episodes` | one summary per finished episode |
//! | [`PolicyWeights`] | `weights` | `[u8]`: safetensors bytes, header [`PolicyWeightsHeader`] |
//! | [`SampleRequest`] | `samples` (request) | one request |
//! | [`SampledBatch`] | `samples` (response) | `[u8]` laid out by [`BatchLayout`], header [`SampledBatchHeader`] |
//! | [`PriorityUpdate`] | `priorities` | `[PriorityUpdate]` |
//! | [`ReplayStats`] | `replay_stats` | one value, latest wins |
//! | [`LearnerStats`] | `learner_stats` | one value, latest wins |
//! | [`RolloutSegment`] (PPO) | `rollouts` | `[f32]` laid out by [`SegmentLayout`], header [`RolloutHeader`] |
//!
//! This file keeps the dimensions and [`MessageKind`]; the rest are in `ids` (the id newtypes),
//! `header` ([`Header`], its validation, [`WireError`]), `messages` ([`Transition`],
//! [`EpisodeSummary`], the statistics), `weights` ([`PolicyWeights`]), `batch` (the `samples`
//! request, the sampled batch's layout, priority updates) and `rollout` (PPO's segment).
//!
//! The wire types derive iceoryx2's `ZeroCopySend` here, from iceoryx2's own trait, not from
//! `transport`: the derive checks at compile time that every field is itself safe to share
//! (`#[repr(C)]`, no pointers), which a hand-written `unsafe impl` in `transport` would not.
//! So `wire` depends on iceoryx2's marker trait and `transport` on `wire`, never the reverse.

mod batch;
mod header;
mod ids;
mod messages;
pub mod rollout;
mod weights;

pub use batch::{
    BatchColumns, BatchLayout, OwnedBatch, PriorityUpdate, SampleRequest, SampleStatus,
    SampledBatch, SampledBatchHeader, SampledBatchMut,
};
pub use header::{Header, WireError, WireHeader, WIRE_MAGIC, WIRE_VERSION};
pub use ids::{ActorId, EnvId, EpisodeId, PolicyVersion, SenderId};
pub use messages::{EpisodeSummary, LearnerStats, ReplayStats, Transition};
pub use rollout::{RolloutHeader, RolloutSegment, RolloutSegmentMut, SegmentLayout};
pub use weights::{PolicyWeights, PolicyWeightsHeader};

/// Floats per observation (SPEC §2, eq. 9): 5 entities of 6 floats.
pub const OBS_DIM: usize = 30;
/// Floats per action: the end-effector displacement command.
pub const ACTION_DIM: usize = 3;
/// Floats per entity token (position and velocity).
pub const ENTITY_DIM: usize = 6;
/// Entity tokens per observation: end effector, target, three obstacles.
pub const ENTITIES: usize = OBS_DIM / ENTITY_DIM;

/// What a message is; written into every header and checked on receipt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum MessageKind {
    /// A batch of [`Transition`]s.
    Transitions = 1,
    /// An [`EpisodeSummary`].
    EpisodeSummary = 2,
    /// [`PolicyWeights`].
    PolicyWeights = 3,
    /// A [`SampleRequest`].
    SampleRequest = 4,
    /// A [`SampledBatch`].
    SampledBatch = 5,
    /// A batch of [`PriorityUpdate`]s.
    PriorityUpdates = 6,
    /// [`ReplayStats`].
    ReplayStats = 7,
    /// [`LearnerStats`].
    LearnerStats = 8,
    /// A [`RolloutSegment`] (PPO).
    RolloutSegment = 9,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_are_fixed() {
        // Both ends of a service must agree on these sizes; a change needs a WIRE_VERSION bump.
        assert_eq!(std::mem::size_of::<Header>(), 32);
        assert_eq!(std::mem::size_of::<Transition>(), 288);
        assert_eq!(std::mem::align_of::<Transition>(), 8);
    }
}
