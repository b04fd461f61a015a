//! The guard in front of every message: the magic and wire version, [`Header`] and its
//! validation, [`WireError`] (why a message was refused), and [`WireHeader`], the header inside
//! each service's user header.

use super::{MessageKind, PolicyVersion, SenderId};
use iceoryx2::prelude::ZeroCopySend;

/// "ALSA" in ASCII: the first four bytes of every alsac header.
pub const WIRE_MAGIC: u32 = 0x4153_4c41;
/// Bumped whenever the meaning or layout of any message changes.
pub const WIRE_VERSION: u16 = 3;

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
}
