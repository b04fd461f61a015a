//! The learner: the learning algorithms on the networks of `alsac_common::nets` ([`sac`] and
//! [`td3`] behind the [`algorithm::Algorithm`] trait; on-policy [`ppo`] on its own rollouts), exact [`checkpoint`]s, and the learner
//! process loop ([`process`]): batches from the replay server in, weights and priorities out.
#![warn(missing_docs)]

pub mod algorithm;
pub mod checkpoint;
pub mod fused;
pub mod ppo;
pub mod ppo_process;
pub mod process;
pub mod rollout_queue;
pub mod sac;
pub mod td3;

pub use algorithm::{Algorithm, AlgorithmError, AlgorithmState, TrainBatch, UpdateStats};
