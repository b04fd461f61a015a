//! What crosses the network: one zenoh sample (or query payload) is one [`Envelope`], a small
//! header then the payload's bytes.
//!
//! Layout: a little-endian `u32` with the header's length, the [`EnvelopeHeader`] encoded with
//! bincode 2 (serde, standard config, at most [`MAX_HEADER_BYTES`]), then exactly
//! `payload_len` bytes whose CRC-32 the header carries. bincode serves the header (a run id of
//! any length, an enum, versioned fields) and the small control messages ([`Ack`], [`Hello`],
//! episode summaries); the bulk payloads (transitions, safetensors) travel as raw bytes after
//! it, since a serde sequence of bytes would be encoded one element at a time.
//!
//! The header repeats the iceoryx2 [`Header`](alsac_common::wire::Header)'s fields (magic, wire
//! version, kind, sender, sequence, policy version) and adds what the network needs: the run
//! id (a sample of another run is rejected even on a shared network), the sending bridge's
//! `host` epoch (sequence numbers restart with a bridge) and the payload's length and checksum.
//!
//! Decoding never panics and never allocates more than the sample's own length: the header's
//! decode is bounded by [`MAX_HEADER_BYTES`], the payload is borrowed from the sample, and a
//! transitions payload is copied only after its length is checked against the batch bound.
//! Transitions are `#[repr(C)]` plain data sent in the host's byte order; both hosts must be
//! little-endian (checked at compile time below).

use alsac_common::wire::{
    ActorId, EnvId, EpisodeId, EpisodeSummary, RolloutSegment, SegmentLayout, Transition,
    WIRE_MAGIC, WIRE_VERSION,
};
use serde::{Deserialize, Serialize};

#[cfg(not(target_endian = "little"))]
compile_error!("the bridge sends transitions in the host's byte order and assumes little-endian");

/// The longest header accepted (a run id is at most 40 bytes; the rest is a few integers).
pub const MAX_HEADER_BYTES: usize = 512;
/// The longest payload accepted (weights of the largest networks fit many times over).
pub const MAX_PAYLOAD_BYTES: u64 = 256 << 20;
/// Transitions in one envelope at most.
pub const MAX_TRANSITIONS: usize = 1 << 16;
/// Episode summaries in one envelope at most.
pub const MAX_EPISODES: usize = 4_096;
/// The longest control message (hello with its config, an acknowledgement).
pub const MAX_CONTROL_BYTES: usize = 1 << 20;

/// What an envelope carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RemoteKind {
    /// A batch of transitions from one remote actor (actor host -> learner host).
    Transitions,
    /// Episode summaries of the actor host's actors (actor host -> learner host).
    Episodes,
    /// A safetensors file of policy weights (learner host -> actor hosts).
    Weights,
    /// The learner host's run has ended: actor hosts stop (learner host -> actor hosts).
    Stop,
    /// An actor host has sent everything its actors published and leaves (actor host ->
    /// learner host): a stopping learner host waits for it before it stops.
    Done,
    /// One PPO rollout segment of one remote actor (actor host -> learner host): the
    /// [`SegmentMeta`] then the segment's floats ([`Envelope::rollout`]).
    Rollout,
}

/// The header of every envelope.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvelopeHeader {
    /// [`WIRE_MAGIC`].
    pub magic: u32,
    /// [`WIRE_VERSION`].
    pub wire_version: u16,
    /// What the payload is.
    pub kind: RemoteKind,
    /// The run it belongs to.
    pub run_id: String,
    /// The sending bridge's epoch (random at its start): with `sequence`, a batch's identity.
    pub host: u64,
    /// The actor (transitions) or the sending side (`u32::MAX` for a bridge itself).
    pub sender: u32,
    /// The sending bridge's count of envelopes of this kind, from 0.
    pub sequence: u64,
    /// The newest policy version in the payload (weights: their version).
    pub policy_version: u64,
    /// Bytes after the header.
    pub payload_len: u64,
    /// CRC-32 of those bytes.
    pub crc32: u32,
    /// Weights: the hash of the network config (else 0).
    pub nets_hash: u32,
}

impl EnvelopeHeader {
    /// A header for `payload` (length and checksum filled in).
    pub fn new(kind: RemoteKind, run_id: &str, host: u64, sender: u32, payload: &[u8]) -> Self {
        Self {
            magic: WIRE_MAGIC,
            wire_version: WIRE_VERSION,
            kind,
            run_id: run_id.to_string(),
            host,
            sender,
            sequence: 0,
            policy_version: 0,
            payload_len: payload.len() as u64,
            crc32: crc32fast::hash(payload),
            nets_hash: 0,
        }
    }
}

/// A decoded envelope; the payload is borrowed from the received bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Envelope<'a> {
    /// The header.
    pub header: EnvelopeHeader,
    /// The payload, checked against the header's length and checksum.
    pub payload: &'a [u8],
}

/// Why a received sample was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EnvelopeError {
    /// Fewer bytes than the length prefix and the header it announces.
    #[error("envelope of {found} bytes is shorter than its header ({needed} bytes)")]
    Truncated {
        /// Bytes received.
        found: usize,
        /// Bytes the prefix announces.
        needed: usize,
    },
    /// The header's length prefix passes [`MAX_HEADER_BYTES`].
    #[error("envelope header of {0} bytes (at most {MAX_HEADER_BYTES})")]
    HeaderTooLong(usize),
    /// The header is not a bincode `EnvelopeHeader`, or has bytes left over.
    #[error("envelope header does not decode: {0}")]
    Header(String),
    /// Not an alsac envelope.
    #[error("bad magic {0:#010x} (expected {WIRE_MAGIC:#010x}): not an alsac message")]
    BadMagic(u32),
    /// Another wire version.
    #[error("wire version {found} (this build speaks {WIRE_VERSION})")]
    Version {
        /// The version the sender speaks.
        found: u16,
    },
    /// An envelope of another run.
    #[error("envelope of run {found:?} reached run {expected:?}")]
    WrongRun {
        /// The sender's run.
        found: String,
        /// Ours.
        expected: String,
    },
    /// A kind this endpoint does not take.
    #[error("envelope kind {found:?} where {expected:?} is taken")]
    WrongKind {
        /// What came.
        found: RemoteKind,
        /// What this endpoint takes.
        expected: RemoteKind,
    },
    /// The payload's length differs from the header's, or passes the bound.
    #[error("payload of {found} bytes, header announces {expected} (at most {MAX_PAYLOAD_BYTES})")]
    PayloadLength {
        /// Bytes after the header.
        found: u64,
        /// Bytes announced.
        expected: u64,
    },
    /// The payload's checksum differs from the header's.
    #[error("payload checksum {found:#010x} does not match header {expected:#010x}")]
    Checksum {
        /// Computed.
        found: u32,
        /// Announced.
        expected: u32,
    },
    /// The payload is not what its kind says.
    #[error("{kind:?} payload: {reason}")]
    Payload {
        /// The envelope's kind.
        kind: RemoteKind,
        /// What is wrong with it.
        reason: String,
    },
}

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_CONTROL_BYTES>()
}

/// Encodes a control message (acknowledgement, hello, episode summaries) with bincode.
pub fn encode_control<T: Serialize>(value: &T) -> Vec<u8> {
    // Encoding plain structs into a Vec cannot fail but for the size limit, which control
    // messages stay far below; an empty vector then fails the receiver's decode loudly.
    bincode::serde::encode_to_vec(value, bincode_config()).unwrap_or_default()
}

/// Decodes a control message, refusing trailing bytes and anything past the size limit.
pub fn decode_control<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, String> {
    if bytes.len() > MAX_CONTROL_BYTES {
        return Err(format!(
            "{} bytes (at most {MAX_CONTROL_BYTES})",
            bytes.len()
        ));
    }
    let (value, used) =
        bincode::serde::decode_from_slice(bytes, bincode_config()).map_err(|e| e.to_string())?;
    if used != bytes.len() {
        return Err(format!("{} bytes left over", bytes.len() - used));
    }
    Ok(value)
}

/// Writes `header` (its length and checksum must describe `payload`) and `payload` into one
/// buffer.
pub fn encode(header: &EnvelopeHeader, payload: &[u8]) -> Vec<u8> {
    let head = encode_control(header);
    let mut out = Vec::with_capacity(4 + head.len() + payload.len());
    out.extend_from_slice(&(head.len() as u32).to_le_bytes());
    out.extend_from_slice(&head);
    out.extend_from_slice(payload);
    out
}

/// Reads an envelope of run `run_id`, checking its framing, magic, version, run, length and
/// checksum (not its kind: [`Envelope::expect`]).
pub fn decode<'a>(bytes: &'a [u8], run_id: &str) -> Result<Envelope<'a>, EnvelopeError> {
    let Some(prefix) = bytes.get(..4) else {
        return Err(EnvelopeError::Truncated {
            found: bytes.len(),
            needed: 4,
        });
    };
    let head_len = u32::from_le_bytes([prefix[0], prefix[1], prefix[2], prefix[3]]) as usize;
    if head_len > MAX_HEADER_BYTES {
        return Err(EnvelopeError::HeaderTooLong(head_len));
    }
    let Some(head) = bytes.get(4..4 + head_len) else {
        return Err(EnvelopeError::Truncated {
            found: bytes.len(),
            needed: 4 + head_len,
        });
    };
    let header: EnvelopeHeader = decode_control(head).map_err(EnvelopeError::Header)?;
    if header.magic != WIRE_MAGIC {
        return Err(EnvelopeError::BadMagic(header.magic));
    }
    if header.wire_version != WIRE_VERSION {
        return Err(EnvelopeError::Version {
            found: header.wire_version,
        });
    }
    if header.run_id != run_id {
        return Err(EnvelopeError::WrongRun {
            found: header.run_id,
            expected: run_id.to_string(),
        });
    }
    let payload = &bytes[4 + head_len..];
    if payload.len() as u64 != header.payload_len || header.payload_len > MAX_PAYLOAD_BYTES {
        return Err(EnvelopeError::PayloadLength {
            found: payload.len() as u64,
            expected: header.payload_len,
        });
    }
    let crc = crc32fast::hash(payload);
    if crc != header.crc32 {
        return Err(EnvelopeError::Checksum {
            found: crc,
            expected: header.crc32,
        });
    }
    Ok(Envelope { header, payload })
}

impl Envelope<'_> {
    /// Refuses an envelope of another kind.
    pub fn expect(&self, kind: RemoteKind) -> Result<(), EnvelopeError> {
        if self.header.kind == kind {
            Ok(())
        } else {
            Err(EnvelopeError::WrongKind {
                found: self.header.kind,
                expected: kind,
            })
        }
    }

    /// The transitions of a `Transitions` envelope: a whole number of them, at most
    /// [`MAX_TRANSITIONS`], every one of actor `sender` with finite numbers and 0/1 flags.
    pub fn transitions(&self) -> Result<Vec<Transition>, EnvelopeError> {
        self.expect(RemoteKind::Transitions)?;
        let bad = |reason: String| EnvelopeError::Payload {
            kind: RemoteKind::Transitions,
            reason,
        };
        let size = std::mem::size_of::<Transition>();
        let n = self.payload.len() / size;
        if self.payload.len() % size != 0 || n == 0 || n > MAX_TRANSITIONS {
            return Err(bad(format!(
                "{} bytes is not 1..={MAX_TRANSITIONS} transitions of {size} bytes",
                self.payload.len()
            )));
        }
        // Copied, not cast: the payload need not be aligned for `Transition`.
        let mut batch = vec![Transition::default(); n];
        bytemuck::cast_slice_mut::<Transition, u8>(&mut batch).copy_from_slice(self.payload);
        for (i, t) in batch.iter().enumerate() {
            if t.actor != ActorId(self.header.sender) {
                return Err(bad(format!(
                    "transition {i} is of actor {} in an envelope of actor {}",
                    t.actor.0, self.header.sender
                )));
            }
            let finite = t
                .obs
                .iter()
                .chain(&t.next_obs)
                .chain(&t.action)
                .all(|v| v.is_finite())
                && t.reward.is_finite();
            if !finite {
                return Err(bad(format!("transition {i} holds a NaN or infinity")));
            }
            if t.terminal > 1 || t.truncated > 1 || t.cost > 1 {
                return Err(bad(format!("transition {i} has a flag other than 0 or 1")));
            }
        }
        Ok(batch)
    }

    /// The summaries of an `Episodes` envelope.
    pub fn episodes(&self) -> Result<Vec<RemoteEpisode>, EnvelopeError> {
        self.expect(RemoteKind::Episodes)?;
        let bad = |reason: String| EnvelopeError::Payload {
            kind: RemoteKind::Episodes,
            reason,
        };
        let episodes: Vec<RemoteEpisode> = decode_control(self.payload).map_err(bad)?;
        if episodes.is_empty() || episodes.len() > MAX_EPISODES {
            return Err(bad(format!(
                "{} summaries (1..={MAX_EPISODES})",
                episodes.len()
            )));
        }
        if let Some(e) = episodes.iter().find(|e| !e.is_sane()) {
            return Err(bad(format!(
                "summary of actor {} episode {} is out of range",
                e.actor, e.episode
            )));
        }
        Ok(episodes)
    }
}

/// What a rollout envelope says of its segment besides the floats (the fields of the
/// iceoryx2 `RolloutHeader` that the envelope header does not carry: its actor is the
/// envelope's `sender`, its policy version the envelope's). 16 bytes, little-endian, before
/// the floats.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentMeta {
    /// The env within the actor.
    pub env: u32,
    /// T.
    pub steps: u32,
    /// K.
    pub history_len: u32,
    /// V of the state after the last step.
    pub bootstrap_value: f32,
}

impl SegmentMeta {
    /// Bytes before the floats.
    pub const BYTES: usize = 16;

    /// The rollout payload: this meta, then `floats`.
    pub fn payload(&self, floats: &[f32]) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::BYTES + std::mem::size_of_val(floats));
        for w in [
            self.env,
            self.steps,
            self.history_len,
            self.bootstrap_value.to_bits(),
        ] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.extend_from_slice(bytemuck::cast_slice(floats));
        out
    }
}

impl Envelope<'_> {
    /// The segment of a `Rollout` envelope, checked as the learner checks a local one
    /// ([`RolloutSegment::parse`]: K must be `history_len`, T at most `max_steps`, the floats
    /// exactly the layout's, every one finite, every flag and mask 0 or 1) before anything is
    /// allocated for it.
    pub fn rollout(
        &self,
        history_len: usize,
        max_steps: usize,
    ) -> Result<(SegmentMeta, Vec<f32>), EnvelopeError> {
        self.expect(RemoteKind::Rollout)?;
        let bad = |reason: String| EnvelopeError::Payload {
            kind: RemoteKind::Rollout,
            reason,
        };
        let Some((head, body)) = self.payload.split_at_checked(SegmentMeta::BYTES) else {
            return Err(bad(format!(
                "{} bytes, shorter than its meta",
                self.payload.len()
            )));
        };
        let word = |i: usize| u32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
        let meta = SegmentMeta {
            env: word(0),
            steps: word(4),
            history_len: word(8),
            bootstrap_value: f32::from_bits(word(12)),
        };
        let layout = SegmentLayout {
            steps: meta.steps as usize,
            history_len: meta.history_len as usize,
        };
        if layout.history_len != history_len || layout.steps == 0 || layout.steps > max_steps {
            return Err(bad(format!(
                "a segment of T = {} and K = {} (this run: T <= {max_steps}, K = {history_len})",
                meta.steps, meta.history_len
            )));
        }
        if body.len() != layout.float_len() * 4 {
            return Err(bad(format!(
                "{} bytes of floats, its shape needs {}",
                body.len(),
                layout.float_len() * 4
            )));
        }
        // Copied, not cast: the payload need not be aligned for `f32`.
        let mut floats = vec![0.0f32; layout.float_len()];
        bytemuck::cast_slice_mut::<f32, u8>(&mut floats).copy_from_slice(body);
        let header = alsac_common::wire::RolloutHeader {
            header: alsac_common::wire::Header::new(
                alsac_common::wire::MessageKind::RolloutSegment,
                alsac_common::wire::SenderId::actor(ActorId(self.header.sender)),
                0,
                alsac_common::wire::PolicyVersion(self.header.policy_version),
            ),
            actor: ActorId(self.header.sender),
            env: EnvId(meta.env),
            steps: meta.steps,
            history_len: meta.history_len,
            bootstrap_value: meta.bootstrap_value,
            reserved: 0,
        };
        RolloutSegment::parse(&header, &floats, history_len, max_steps)
            .map_err(|e| bad(e.to_string()))?;
        Ok((meta, floats))
    }
}

/// An episode summary as it crosses the network (the fields of [`EpisodeSummary`]) with the
/// policy version it was collected at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RemoteEpisode {
    /// `EpisodeSummary::actor`.
    pub actor: u32,
    /// `EpisodeSummary::env`.
    pub env: u32,
    /// `EpisodeSummary::episode`.
    pub episode: u64,
    /// `EpisodeSummary::episode_return`.
    pub episode_return: f64,
    /// `EpisodeSummary::success_rate`.
    pub success_rate: f32,
    /// `EpisodeSummary::safety_rate`.
    pub safety_rate: f32,
    /// `EpisodeSummary::collision_steps`.
    pub collision_steps: u32,
    /// `EpisodeSummary::length_steps`.
    pub length_steps: u32,
    /// `EpisodeSummary::final_distance_m`.
    pub final_distance_m: f32,
    /// `EpisodeSummary::diverged_resets`.
    pub diverged_resets: u32,
    /// The policy version of the summary's header.
    pub policy_version: u64,
}

impl RemoteEpisode {
    /// From a summary and its header's policy version.
    pub fn of(s: &EpisodeSummary, policy_version: u64) -> Self {
        Self {
            actor: s.actor.0,
            env: s.env.0,
            episode: s.episode.0,
            episode_return: s.episode_return,
            success_rate: s.success_rate,
            safety_rate: s.safety_rate,
            collision_steps: s.collision_steps,
            length_steps: s.length_steps,
            final_distance_m: s.final_distance_m,
            diverged_resets: s.diverged_resets,
            policy_version,
        }
    }

    /// Back to the iceoryx2 message.
    pub fn summary(&self) -> EpisodeSummary {
        EpisodeSummary {
            actor: ActorId(self.actor),
            env: EnvId(self.env),
            episode: EpisodeId(self.episode),
            episode_return: self.episode_return,
            success_rate: self.success_rate,
            safety_rate: self.safety_rate,
            collision_steps: self.collision_steps,
            length_steps: self.length_steps,
            final_distance_m: self.final_distance_m,
            diverged_resets: self.diverged_resets,
        }
    }

    fn is_sane(&self) -> bool {
        let rate = |r: f32| (0.0..=1.0).contains(&r);
        self.episode_return.is_finite()
            && rate(self.success_rate)
            && rate(self.safety_rate)
            && self.final_distance_m.is_finite()
            && self.collision_steps <= self.length_steps
            && self.length_steps <= 1_000_000
    }
}

/// The learner host's answer to one batch (a query's reply).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Ack {
    /// Published into the local services.
    Stored,
    /// Already stored (a resend after a lost acknowledgement): not stored again.
    Duplicate,
    /// Refused: the reason. The sender does not send it again.
    Rejected(String),
}

/// The learner host's description of its run, for an actor host joining it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    /// [`WIRE_VERSION`] of the learner host.
    pub wire_version: u16,
    /// The run's id (part of every key expression).
    pub run_id: String,
    /// The first remote actor id this host may use.
    pub first_actor: u32,
    /// Remote actor ids the learner host accepts.
    pub actors: u32,
    /// The run's resolved config (TOML): the actor host's actors run exactly it.
    pub config_toml: String,
}

/// A joining actor host's request for actor ids. The learner host gives each name one block
/// of ids for the whole run, so a restarted actor host (same name) gets its ids back.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Join {
    /// [`WIRE_VERSION`] of the actor host.
    pub wire_version: u16,
    /// The actor host's name (its host name unless given).
    pub name: String,
    /// How many actors it runs.
    pub actors: u32,
}
