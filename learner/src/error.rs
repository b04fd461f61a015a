//! Why a learner loop (`process` for SAC and TD3, `ppo_process` for PPO) stopped with an
//! error. In its own module so that the loops and the metrics file (`metrics`) share it
//! without importing each other.

use std::path::PathBuf;

use alsac_common::nets::WeightsError;
use alsac_common::transport::TransportError;

use crate::algorithm::AlgorithmError;
use crate::checkpoint::CheckpointError;

/// Why the learner stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// Writing or reading a checkpoint failed.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The newest checkpoint does not fit the configured networks.
    #[error("checkpoint {path}: {source}")]
    Restore {
        /// The checkpoint.
        path: PathBuf,
        /// What does not fit.
        source: AlgorithmError,
    },
    /// An update failed.
    #[error(transparent)]
    Algorithm(#[from] AlgorithmError),
    /// Exporting the weights failed.
    #[error("exporting weights: {0}")]
    Weights(#[from] WeightsError),
    /// The metrics file could not be written.
    #[error("{path}: {source}")]
    Metrics {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The metrics file has other columns than this build writes (and not an older build's
    /// prefix of them).
    #[error("{path}: its columns are `{found}`, this build writes `{expected}`; move the file away to start a new one")]
    MetricsColumns {
        /// The file.
        path: PathBuf,
        /// Its header.
        found: String,
        /// This build's header.
        expected: String,
    },
    /// The replay server sent a batch of another shape than the config says.
    #[error("service samples: the batch has history {found}, the config says {expected}")]
    BatchShape {
        /// The config's K.
        expected: u32,
        /// The batch's.
        found: u32,
    },
}
