//! [`ActingPolicy`]: the policy an actor (or `alsac eval`) runs, for each algorithm.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::{onpolicy, DeterministicPolicy, GaussianPolicy};
use crate::config::NetsConfig;

/// The policy an actor runs: SAC's squashed Gaussian or TD3's deterministic actor, with the
/// same parameter names as the learner's actor so the weights message loads into it.
#[derive(Debug, Clone)]
pub enum ActingPolicy {
    /// SAC: explores by sampling the squashed Gaussian.
    Gaussian(GaussianPolicy),
    /// TD3: explores with Gaussian noise of this std on the deterministic action.
    Deterministic(DeterministicPolicy, f64),
    /// PPO: the diagonal Gaussian (`policy.*`); explores by sampling, clipped to the action
    /// box. Its value network's variables (`value.*`, part of the weights PPO broadcasts) are
    /// created in the same `VarMap` so that the weights load, and not kept.
    Ppo(onpolicy::DiagGaussianPolicy),
}

impl ActingPolicy {
    /// The policy of `algorithm` on `cfg`, its variables in `varmap`.
    pub fn new(
        algorithm: crate::config::AlgorithmKind,
        exploration_std: f64,
        cfg: &NetsConfig,
        varmap: &VarMap,
    ) -> Result<Self> {
        let vb = VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu);
        Ok(match algorithm {
            crate::config::AlgorithmKind::Sac => {
                ActingPolicy::Gaussian(GaussianPolicy::new(cfg, vb)?)
            }
            crate::config::AlgorithmKind::Td3 => {
                ActingPolicy::Deterministic(DeterministicPolicy::new(cfg, vb)?, exploration_std)
            }
            crate::config::AlgorithmKind::Ppo => {
                onpolicy::ValueNetwork::new(cfg, vb.pp("value"))?;
                ActingPolicy::Ppo(onpolicy::DiagGaussianPolicy::new(
                    cfg,
                    vb.pp("policy"),
                    0.0,
                )?)
            }
        })
    }

    /// Exploratory actions `[B, 3]` from standard-normal `noise` `[B, 3]`.
    pub fn explore(&self, states: &Tensor, mask: &Tensor, noise: &Tensor) -> Result<Tensor> {
        match self {
            ActingPolicy::Gaussian(p) => Ok(p.sample(states, mask, noise)?.action),
            ActingPolicy::Deterministic(p, std) => {
                (p.act(states, mask)? + (noise * *std)?)?.clamp(-1.0, 1.0)
            }
            ActingPolicy::Ppo(p) => {
                let (mean, log_std) = p.distribution(states, mask)?;
                (mean + noise.broadcast_mul(&log_std.exp()?)?)?.clamp(-1.0, 1.0)
            }
        }
    }

    /// The deterministic actions `[B, 3]` (evaluation).
    pub fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        match self {
            ActingPolicy::Gaussian(p) => p.act(states, mask),
            ActingPolicy::Deterministic(p, _) => p.act(states, mask),
            ActingPolicy::Ppo(p) => p.act(states, mask),
        }
    }
}
