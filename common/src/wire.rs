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
//! Over 600 lines: ids, header, messages, weights and batch in one file; the split along
//! those seams (issue 17) is still to do.

use bytemuck::{Pod, Zeroable};

pub mod rollout;
pub use rollout::{RolloutHeader, RolloutSegment, RolloutSegmentMut, SegmentLayout};

use crate::transport::ZeroCopySend;

/// "ALSA" in ASCII: the first four bytes of every alsac header.
pub const WIRE_MAGIC: u32 = 0x4153_4c41;
/// Bumped whenever the meaning or layout of any message changes.
pub const WIRE_VERSION: u16 = 1;

/// Floats per observation (SPEC §2, eq. 9): 5 entities of 6 floats.
pub const OBS_DIM: usize = 30;
/// Floats per action: the end-effector displacement command.
pub const ACTION_DIM: usize = 3;
/// Floats per entity token (position and velocity).
pub const ENTITY_DIM: usize = 6;
/// Entity tokens per observation: end effector, target, three obstacles.
pub const ENTITIES: usize = OBS_DIM / ENTITY_DIM;

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The first four bytes are not [`WIRE_MAGIC`]: not an alsac message at all.
    #[error("bad magic {found:#010x} (expected {WIRE_MAGIC:#010x}): not an alsac message")]
    BadMagic {
        /// The magic that arrived.
        found: u32,
    },
    /// The sender speaks another wire version.
    #[error("wire version {found} from sender {sender} (this build speaks {WIRE_VERSION})")]
    VersionMismatch {
        /// The version that arrived.
        found: u16,
        /// Who sent it.
        sender: u32,
    },
    /// The header names another kind of message than the service carries.
    #[error("message kind {found} on a service that carries kind {expected}")]
    WrongKind {
        /// The kind that arrived.
        found: u16,
        /// The kind this service carries.
        expected: u16,
    },
    /// The payload does not have the size its header announces.
    #[error("{message}: payload of {found} bytes, header announces {expected}")]
    BadLength {
        /// Which message.
        message: &'static str,
        /// Bytes that arrived.
        found: usize,
        /// Bytes the header announces.
        expected: usize,
    },
    /// The payload's checksum does not match its header.
    #[error("{message}: checksum {found:#010x} does not match header {expected:#010x}")]
    BadChecksum {
        /// Which message.
        message: &'static str,
        /// Checksum of the bytes that arrived.
        found: u32,
        /// Checksum in the header.
        expected: u32,
    },
    /// A payload section is not aligned for its element type.
    #[error("{message}: payload is misaligned for its layout")]
    Misaligned {
        /// Which message.
        message: &'static str,
    },
    /// The header announces a shape the receiver cannot take.
    #[error("{message}: shape (steps {}, history {}) but the receiver takes steps 1..={} and history {}", found.0, found.1, expected.0, expected.1)]
    BadShape {
        /// Which message.
        message: &'static str,
        /// (steps, history) announced.
        found: (usize, usize),
        /// (most steps, history) accepted.
        expected: (usize, usize),
    },
    /// A float is NaN or infinite, or a flag is not 0 or 1.
    #[error("{message}: a value is NaN or infinite")]
    NonFinite {
        /// Which message.
        message: &'static str,
    },
}

/// Identifies a running actor process (0-based, stable across restarts).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, ZeroCopySend, Pod, Zeroable,
)]
#[type_name("alsac::ActorId")]
pub struct ActorId(pub u32);

/// Identifies one environment inside an actor's vector of environments.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, ZeroCopySend, Pod, Zeroable,
)]
#[type_name("alsac::EnvId")]
pub struct EnvId(pub u32);

/// Counts the episodes of one environment of one actor, from 0.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, ZeroCopySend, Pod, Zeroable,
)]
#[type_name("alsac::EpisodeId")]
pub struct EpisodeId(pub u64);

/// The learner's update count at which a set of weights was produced; 0 = untrained/random.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, ZeroCopySend, Pod, Zeroable,
)]
#[type_name("alsac::PolicyVersion")]
pub struct PolicyVersion(pub u64);

/// Who sent a message: an actor id, or one of the singleton processes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, ZeroCopySend)]
#[type_name("alsac::SenderId")]
pub struct SenderId(pub u32);

impl SenderId {
    /// The replay server.
    pub const REPLAY: SenderId = SenderId(u32::MAX - 1);
    /// The learner.
    pub const LEARNER: SenderId = SenderId(u32::MAX - 2);
    /// The launcher.
    pub const LAUNCHER: SenderId = SenderId(u32::MAX - 3);

    /// The sender id of an actor.
    pub fn actor(id: ActorId) -> Self {
        SenderId(id.0)
    }
}

impl std::fmt::Display for SenderId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            SenderId::REPLAY => f.write_str("replay"),
            SenderId::LEARNER => f.write_str("learner"),
            SenderId::LAUNCHER => f.write_str("launcher"),
            SenderId(n) => write!(f, "actor-{n}"),
        }
    }
}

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

/// The guard in front of every message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("alsac::Header")]
pub struct Header {
    /// Always [`WIRE_MAGIC`].
    pub magic: u32,
    /// Always [`WIRE_VERSION`] of the sender's build.
    pub wire_version: u16,
    /// A [`MessageKind`] as `u16`.
    pub kind: u16,
    /// Who sent it.
    pub sender: SenderId,
    /// Reserved, zero.
    pub reserved: u32,
    /// Per sender and service, from 0, +1 per message: gaps or repeats reveal loss or reordering.
    pub seq: u64,
    /// The policy version the sender acted with (actors) or produced (learner).
    pub policy_version: PolicyVersion,
}

impl Header {
    /// A valid header of this build's wire version.
    pub fn new(
        kind: MessageKind,
        sender: SenderId,
        seq: u64,
        policy_version: PolicyVersion,
    ) -> Self {
        Self {
            magic: WIRE_MAGIC,
            wire_version: WIRE_VERSION,
            kind: kind as u16,
            sender,
            reserved: 0,
            seq,
            policy_version,
        }
    }

    /// Checks magic, version and kind, in that order.
    pub fn validate(&self, expected: MessageKind) -> Result<(), WireError> {
        if self.magic != WIRE_MAGIC {
            return Err(WireError::BadMagic { found: self.magic });
        }
        if self.wire_version != WIRE_VERSION {
            return Err(WireError::VersionMismatch {
                found: self.wire_version,
                sender: self.sender.0,
            });
        }
        if self.kind != expected as u16 {
            return Err(WireError::WrongKind {
                found: self.kind,
                expected: expected as u16,
            });
        }
        Ok(())
    }
}

/// Gives the transport access to the [`Header`] inside a service's user header.
pub trait WireHeader: Copy + Default + std::fmt::Debug + ZeroCopySend + 'static {
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, to stamp.
    fn header_mut(&mut self) -> &mut Header;
}

impl WireHeader for Header {
    fn header(&self) -> &Header {
        self
    }
    fn header_mut(&mut self) -> &mut Header {
        self
    }
}

/// One environment step `(s, a, r, s')`, as an actor saw it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("alsac::Transition")]
pub struct Transition {
    /// Observation before the action.
    pub obs: [f32; OBS_DIM],
    /// The action taken, in `[-1, 1]^3`.
    pub action: [f32; ACTION_DIM],
    /// The reward received.
    pub reward: f32,
    /// Observation after the action.
    pub next_obs: [f32; OBS_DIM],
    /// The actor that stepped the environment.
    pub actor: ActorId,
    /// The environment within that actor.
    pub env: EnvId,
    /// The episode within that environment.
    pub episode: EpisodeId,
    /// The step index within the episode, from 0.
    pub step: u32,
    /// 1 when `next_obs` is a true terminal state (no bootstrap), else 0.
    pub terminal: u8,
    /// 1 when the episode was cut by the time limit after this step (bootstrap still applies).
    pub truncated: u8,
    /// Reserved, zero.
    pub reserved: [u8; 2],
    /// The policy version that chose `action` (0 for warm-up random actions).
    pub policy_version: PolicyVersion,
}

impl Default for Transition {
    fn default() -> Self {
        Self {
            obs: [0.0; OBS_DIM],
            action: [0.0; ACTION_DIM],
            reward: 0.0,
            next_obs: [0.0; OBS_DIM],
            actor: ActorId(0),
            env: EnvId(0),
            episode: EpisodeId(0),
            step: 0,
            terminal: 0,
            truncated: 0,
            reserved: [0; 2],
            policy_version: PolicyVersion(0),
        }
    }
}

impl Transition {
    /// True when every float (observations, action, reward) is finite.
    pub fn is_finite(&self) -> bool {
        self.obs.iter().all(|v| v.is_finite())
            && self.next_obs.iter().all(|v| v.is_finite())
            && self.action.iter().all(|v| v.is_finite())
            && self.reward.is_finite()
    }

    /// The episode ended here: terminal or truncated.
    pub fn ends_episode(&self) -> bool {
        self.terminal != 0 || self.truncated != 0
    }
}

/// The metrics of one finished episode (SPEC §2, eq. 18-19).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::EpisodeSummary")]
pub struct EpisodeSummary {
    /// The actor that ran it.
    pub actor: ActorId,
    /// The environment within that actor.
    pub env: EnvId,
    /// The episode within that environment.
    pub episode: EpisodeId,
    /// Undiscounted sum of rewards.
    pub episode_return: f64,
    /// Steps with d_t < delta, divided by the episode's step limit.
    pub success_rate: f32,
    /// 1 - steps with d_o < the collision distance, divided by the step limit.
    pub safety_rate: f32,
    /// Steps in collision.
    pub collision_steps: u32,
    /// Steps taken.
    pub length_steps: u32,
    /// End-effector-to-target distance at the last step, metres.
    pub final_distance_m: f32,
    /// Times the simulation diverged (non-finite state) and was reset during this episode.
    pub diverged_resets: u32,
}

/// The header of a weights message; the payload is the safetensors file as bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("alsac::PolicyWeightsHeader")]
pub struct PolicyWeightsHeader {
    /// The common header; `policy_version` is the learner's update count.
    pub header: Header,
    /// Length of the safetensors bytes.
    pub byte_len: u64,
    /// CRC-32 of the safetensors bytes.
    pub crc32: u32,
    /// Hash of the network config, so an actor never loads weights of another shape.
    pub nets_hash: u32,
}

impl WireHeader for PolicyWeightsHeader {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

/// A received set of policy weights.
#[derive(Debug, Clone, Copy)]
pub struct PolicyWeights<'a> {
    /// Version, sizes and checksum.
    pub header: PolicyWeightsHeader,
    /// A safetensors file, as bytes.
    pub safetensors: &'a [u8],
}

impl<'a> PolicyWeights<'a> {
    /// Checks the length and checksum that the header announces.
    pub fn verify(header: PolicyWeightsHeader, bytes: &'a [u8]) -> Result<Self, WireError> {
        if bytes.len() as u64 != header.byte_len {
            return Err(WireError::BadLength {
                message: "PolicyWeights",
                found: bytes.len(),
                expected: header.byte_len as usize,
            });
        }
        let crc = crc32fast::hash(bytes);
        if crc != header.crc32 {
            return Err(WireError::BadChecksum {
                message: "PolicyWeights",
                found: crc,
                expected: header.crc32,
            });
        }
        Ok(Self {
            header,
            safetensors: bytes,
        })
    }
}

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
/// `weights[B]`. The keys come first so every section is aligned for its element type.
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

    fn float_counts(&self) -> [usize; 7] {
        let b = self.batch_size;
        [
            b * self.window() * self.obs_dim,
            b * self.window(),
            b * self.action_dim,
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

/// A sampled batch, borrowed from shared memory: named columns, never a tuple.
///
/// Item `i`'s window is `states[i]`, K + 1 states `s_{t-K+1} .. s_t, s_{t+1}`; the state window
/// is its first K, the next-state window its last K. `mask` is 1 for real states and 0 for the
/// zero padding before an episode's start.
#[derive(Debug, Clone, Copy)]
pub struct SampledBatch<'a> {
    /// The shape of every column.
    pub layout: BatchLayout,
    /// Table keys of the items, for priority updates.
    pub keys: &'a [u64],
    /// `[B][K+1][D]` state windows.
    pub states: &'a [f32],
    /// `[B][K+1]`: 1 for a real state, 0 for padding.
    pub mask: &'a [f32],
    /// `[B][A]` actions taken at `s_t`.
    pub actions: &'a [f32],
    /// `[B]` rewards.
    pub rewards: &'a [f32],
    /// `[B]` 1.0 where `s_{t+1}` is terminal.
    pub terminals: &'a [f32],
    /// `[B]` 1.0 where the episode was truncated after `t`.
    pub truncations: &'a [f32],
    /// `[B]` importance-sampling weights (all 1 for uniform sampling).
    pub weights: &'a [f32],
}

/// The writable form of a [`SampledBatch`], over the server's loaned response memory.
#[derive(Debug)]
pub struct SampledBatchMut<'a> {
    /// The shape of every column.
    pub layout: BatchLayout,
    /// See [`SampledBatch::keys`].
    pub keys: &'a mut [u64],
    /// See [`SampledBatch::states`].
    pub states: &'a mut [f32],
    /// See [`SampledBatch::mask`].
    pub mask: &'a mut [f32],
    /// See [`SampledBatch::actions`].
    pub actions: &'a mut [f32],
    /// See [`SampledBatch::rewards`].
    pub rewards: &'a mut [f32],
    /// See [`SampledBatch::terminals`].
    pub terminals: &'a mut [f32],
    /// See [`SampledBatch::truncations`].
    pub truncations: &'a mut [f32],
    /// See [`SampledBatch::weights`].
    pub weights: &'a mut [f32],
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
    /// terminals, truncations (weights run to the end).
    fn float_ends(&self) -> [usize; 6] {
        let c = self.float_counts();
        let mut ends = [0; 6];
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

impl<'a> SampledBatch<'a> {
    /// Reads the columns out of payload bytes laid out by `layout`.
    pub fn parse(layout: BatchLayout, bytes: &'a [u8]) -> Result<Self, WireError> {
        let (key_bytes, rest) = bytes.split_at(layout.check(bytes.len())?);
        let keys: &[u64] = bytemuck::try_cast_slice(key_bytes).map_err(|_| MISALIGNED)?;
        let floats: &[f32] = bytemuck::try_cast_slice(rest).map_err(|_| MISALIGNED)?;
        let [e0, e1, e2, e3, e4, e5] = layout.float_ends();
        Ok(Self {
            layout,
            keys,
            states: &floats[..e0],
            mask: &floats[e0..e1],
            actions: &floats[e1..e2],
            rewards: &floats[e2..e3],
            terminals: &floats[e3..e4],
            truncations: &floats[e4..e5],
            weights: &floats[e5..],
        })
    }
}

impl<'a> SampledBatchMut<'a> {
    /// Splits payload bytes laid out by `layout` into writable columns.
    pub fn parse(layout: BatchLayout, bytes: &'a mut [u8]) -> Result<Self, WireError> {
        let (key_bytes, rest) = bytes.split_at_mut(layout.check(bytes.len())?);
        let keys: &mut [u64] = bytemuck::try_cast_slice_mut(key_bytes).map_err(|_| MISALIGNED)?;
        let floats: &mut [f32] = bytemuck::try_cast_slice_mut(rest).map_err(|_| MISALIGNED)?;
        let [e0, e1, e2, e3, e4, e5] = layout.float_ends();
        let (states, rest) = floats.split_at_mut(e0);
        let (mask, rest) = rest.split_at_mut(e1 - e0);
        let (actions, rest) = rest.split_at_mut(e2 - e1);
        let (rewards, rest) = rest.split_at_mut(e3 - e2);
        let (terminals, rest) = rest.split_at_mut(e4 - e3);
        let (truncations, weights) = rest.split_at_mut(e5 - e4);
        Ok(Self {
            layout,
            keys,
            states,
            mask,
            actions,
            rewards,
            terminals,
            truncations,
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

/// What the replay server reports about itself, for the launcher.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::ReplayStats")]
pub struct ReplayStats {
    /// Items held now.
    pub size: u64,
    /// Items the table can hold.
    pub capacity: u64,
    /// Transitions inserted since the run began (snapshots included).
    pub inserted_total: u64,
    /// Transitions sampled since the run began.
    pub sampled_total: u64,
    /// Recent insert rate, transitions per second.
    pub inserts_per_sec: f32,
    /// Recent sample rate, transitions per second.
    pub samples_per_sec: f32,
    /// 1 while the rate limiter holds inserts back.
    pub inserts_blocked: u32,
    /// 1 while the rate limiter holds samples back.
    pub samples_blocked: u32,
    /// Transitions dropped because they held NaN or infinite values.
    pub rejected_non_finite: u64,
    /// Messages rejected by header validation.
    pub rejected_wire: u64,
}

/// What the learner reports about itself, for the launcher.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::LearnerStats")]
pub struct LearnerStats {
    /// Updates done since the run began.
    pub updates: u64,
    /// Recent update rate.
    pub updates_per_sec: f32,
    /// Last critic loss.
    pub critic_loss: f32,
    /// Last actor loss.
    pub actor_loss: f32,
    /// Current entropy temperature alpha.
    pub alpha: f32,
    /// Mean policy entropy estimate of the last batch.
    pub entropy: f32,
    /// Mean Q of the last batch.
    pub mean_q: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_validation_rejects_each_kind_of_mismatch() {
        let good = Header::new(MessageKind::Transitions, SenderId(3), 7, PolicyVersion(2));
        assert_eq!(good.validate(MessageKind::Transitions), Ok(()));

        let mut bad_magic = good;
        bad_magic.magic = 0xdead_beef;
        assert!(matches!(
            bad_magic.validate(MessageKind::Transitions),
            Err(WireError::BadMagic { found: 0xdead_beef })
        ));

        let mut old = good;
        old.wire_version = WIRE_VERSION + 1;
        assert!(matches!(
            old.validate(MessageKind::Transitions),
            Err(WireError::VersionMismatch { .. })
        ));

        assert!(matches!(
            good.validate(MessageKind::PolicyWeights),
            Err(WireError::WrongKind { .. })
        ));
    }

    #[test]
    fn layouts_are_fixed() {
        // Both ends of a service must agree on these sizes; a change needs a WIRE_VERSION bump.
        assert_eq!(std::mem::size_of::<Header>(), 32);
        assert_eq!(std::mem::size_of::<Transition>(), 288);
        assert_eq!(std::mem::align_of::<Transition>(), 8);
    }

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
        }
        let b = SampledBatch::parse(layout, bytes).expect("layout fits");
        assert_eq!(b.keys[2], u64::MAX - 5);
        assert_eq!(b.weights[2], 0.25);
        assert_eq!(b.actions[8], -1.0);
        assert!(matches!(
            SampledBatch::parse(layout, &bytes[..bytes.len() - 4]),
            Err(WireError::BadLength { .. })
        ));
    }

    #[test]
    fn weights_checksum_catches_corruption() {
        let bytes = b"not really safetensors".to_vec();
        let header = PolicyWeightsHeader {
            header: Header::new(
                MessageKind::PolicyWeights,
                SenderId::LEARNER,
                0,
                PolicyVersion(9),
            ),
            byte_len: bytes.len() as u64,
            crc32: crc32fast::hash(&bytes),
            nets_hash: 0,
        };
        assert!(PolicyWeights::verify(header, &bytes).is_ok());
        let mut flipped = bytes.clone();
        flipped[3] ^= 1;
        assert!(matches!(
            PolicyWeights::verify(header, &flipped),
            Err(WireError::BadChecksum { .. })
        ));
        assert!(matches!(
            PolicyWeights::verify(header, &bytes[1..]),
            Err(WireError::BadLength { .. })
        ));
    }
}
