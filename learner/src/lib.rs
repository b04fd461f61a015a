//! The learner: the learning algorithms on the networks of `alsac_common::nets` ([`sac`] and
//! [`td3`] behind the [`algorithm::Algorithm`] trait; on-policy [`ppo`] on its own rollouts), exact [`checkpoint`]s, and the learner
//! process loop ([`process`]): batches from the replay server in, weights and priorities out.
#![warn(missing_docs)]

pub mod algorithm;
pub mod average;
pub mod checkpoint;
pub mod cli;
pub mod cost_critic;
pub mod error;
pub mod fused;
pub mod lagrange;
pub mod metrics;
pub mod ppo;
pub mod ppo_process;
pub mod process;
pub mod rollout_queue;
pub mod sac;
pub mod td3;

pub use algorithm::{Algorithm, AlgorithmError, AlgorithmState, TrainBatch, UpdateStats};
pub use error::LearnerError;

use alsac_common::config::{AlgorithmKind, LearnerConfig, LearnerEngine, NetsConfig};

/// The algorithm `[learner] algorithm` names, on the networks of `[nets]`.
pub fn build(
    learner: &LearnerConfig,
    nets: &NetsConfig,
    seed: u64,
) -> Result<Box<dyn Algorithm>, AlgorithmError> {
    Ok(match learner.algorithm {
        AlgorithmKind::Sac => match learner.engine {
            LearnerEngine::Fused => Box::new(fused::FusedSac::new(learner, nets, seed)?),
            LearnerEngine::Candle => Box::new(sac::Sac::new(learner, nets, seed)?),
        },
        AlgorithmKind::Td3 => Box::new(td3::Td3::new(learner, nets, seed)?),
        AlgorithmKind::Ppo => return Err(AlgorithmError::OnPolicy),
    })
}
