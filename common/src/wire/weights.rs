//! The weights message: [`PolicyWeightsHeader`] and [`PolicyWeights`], safetensors bytes with
//! their length and checksum checked on receipt.

use super::{Header, WireError, WireHeader};
use iceoryx2::prelude::ZeroCopySend;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{MessageKind, PolicyVersion, SenderId};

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
