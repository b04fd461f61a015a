//! The ids on the wire: actors, envs, episodes, policy versions and senders.

use bytemuck::{Pod, Zeroable};

use iceoryx2::prelude::ZeroCopySend;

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
