//! The cross-host bridge: actors on other hosts feeding one learner host over zenoh, with
//! iceoryx2 staying the transport inside each host.
//!
//! - `envelope`: what crosses the network (header, payloads, acknowledgements, join), and the
//!   decoder of everything a remote peer sends.
//! - `keys`: the run's zenoh key expressions.
//! - `session`: the zenoh session of each side (one endpoint, no scouting, auth and TLS).
//! - `seen`: the sequence numbers already stored, per sending bridge (resends are idempotent).
//! - `listen`: the learner host's bridge (remote batches in, weights and the stop out), and
//!   `sliced`, which publishes a remote envelope locally in the actors' own batch size.
//! - `connect`: an actor host's bridge (local batches out under a credit window, weights in),
//!   and `join`, the question an actor host asks before its actors start.
//! - `ledger`: an actor host bridge's counts in a file that outlives a SIGKILL.
//! - `probe`: a stranger that sends bad input and listens for weights (the tests' tool).
//! - `cli`: the process's one entry point (`alsac-bridge`, `alsac child-bridge`).
//!
//! zenoh's API is used synchronously (`Wait`) from the bridge's one thread, which also owns
//! the iceoryx2 ports (they are not `Send`); zenoh runs its own tokio runtime underneath.

pub mod cli;
pub mod connect;
pub mod envelope;
pub mod join;
pub mod keys;
pub mod ledger;
pub mod listen;
pub mod probe;
pub mod seen;
pub mod session;
mod sliced;
pub mod stored;

use std::path::PathBuf;

use alsac_common::transport::TransportError;

/// Why a bridge stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The zenoh session could not be configured or opened.
    #[error(transparent)]
    Session(#[from] session::SessionError),
    /// A local iceoryx2 service failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// A zenoh call failed.
    #[error("zenoh: {what}: {message}")]
    Zenoh {
        /// What the bridge was doing.
        what: &'static str,
        /// What zenoh said.
        message: String,
    },
    /// The run's config does not allow what was asked.
    #[error("{0}")]
    Config(String),
    /// The learner host refused to let this host join, or never answered.
    #[error("joining {endpoint}: {reason}")]
    Join {
        /// The learner host's endpoint.
        endpoint: String,
        /// Why.
        reason: String,
    },
    /// The bridge's ledger could not be kept.
    #[error(transparent)]
    Ledger(#[from] ledger::LedgerError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// A bridge's epoch: distinct for every start of every bridge (time and process id), so
/// that a restarted bridge's sequence numbers never collide with its predecessor's.
pub fn host_epoch() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    nanos ^ (u64::from(std::process::id()) << 40)
}

/// The idle wait of a bridge's polling loop: 100 us after the first idle pass, 100 us more
/// after each further one, at most [`Idle::MAX_US`]. A bridge that polls at a fixed 200 us
/// wakes 5,000 times a second with nothing to do and takes that CPU from the actors on the
/// same cores; this one wakes about 500 times a second when idle, and a batch or a weights
/// version waits at most 2 ms for it.
#[derive(Debug, Default)]
pub(crate) struct Idle {
    passes: u64,
}

impl Idle {
    /// The longest wait, microseconds.
    pub(crate) const MAX_US: u64 = 2_000;

    /// Ends one pass of the loop: a busy one resets the wait, an idle one sleeps.
    pub(crate) fn pass(&mut self, busy: bool) {
        self.pass_at_most(busy, Self::MAX_US);
    }

    /// The same with the wait capped at `cap_us` (an actor host with batches in its window
    /// waits for their acknowledgements at a shorter interval).
    pub(crate) fn pass_at_most(&mut self, busy: bool, cap_us: u64) {
        if busy {
            self.passes = 0;
            return;
        }
        self.passes = (self.passes + 1).min(Self::MAX_US / 100);
        let us = (100 * self.passes).min(cap_us.max(100));
        std::thread::sleep(std::time::Duration::from_micros(us));
    }
}
