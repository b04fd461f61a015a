//! PPO's networks: a diagonal Gaussian policy and a state-value network, each with its own
//! encoder (any of `[nets] encoder`), so the same windows `[B, K, 30]` feed them as feed SAC.
//!
//! The policy is the one Stable-Baselines3's PPO uses for continuous actions: a mean head on
//! the trunk and a log-std that is a learned vector, not a function of the state, with the
//! actions unsquashed (the env clips them to [-1, 1]). Unsquashed, the log-probability of a
//! stored action needs no atanh and the entropy is exact, which PPO's ratio and entropy bonus
//! both rely on. Parameter names: `encoder.*`, `trunk.*`, `mean.*`, `log_std` for the policy;
//! `encoder.*`, `head.*` for the value network.
//!
//! Each network starts with an [`ObsNorm`] (`obs_norm.mean`, `obs_norm.inv_std`: `(x - mean) *
//! inv_std` per feature, no gradient), set by the learner from its running statistics when
//! `ppo.normalize_observations` is on and the identity otherwise. It lives among the weights,
//! so the actors act with the statistics the learner trained with.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{linear, Init, Linear, VarBuilder};

use super::{encoder_and_trunk, Encoder, Mlp};
use crate::config::NetsConfig;
use crate::wire::{ACTION_DIM, OBS_DIM};

/// `0.5 ln(2 pi)`.
const HALF_LN_TAU: f64 = 0.918_938_533_204_672_7;

/// The names of the normalizer's two tensors, as suffixes: weights from before the normalizer
/// lack them, and loading those keeps the identity ([`super::import_safetensors`]).
pub const OBS_NORM_TENSORS: [&str; 2] = ["obs_norm.mean", "obs_norm.inv_std"];

/// A fixed per-feature affine map of the observations, `(x - mean) * inv_std`, over the last
/// axis of `[B, K, 30]` windows; its tensors are variables only so that they travel and are
/// saved with the weights, and it passes no gradient to them. Not clipped: the identity is
/// exact, and the relative observation is bounded by the workspace.
#[derive(Debug, Clone)]
pub struct ObsNorm {
    mean: Tensor,
    inv_std: Tensor,
}

impl ObsNorm {
    /// The identity, as `obs_norm.mean` (zeros) and `obs_norm.inv_std` (ones) under `vb`.
    pub fn new(vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            mean: vb.get_with_hints(OBS_DIM, "obs_norm.mean", Init::Const(0.0))?,
            inv_std: vb.get_with_hints(OBS_DIM, "obs_norm.inv_std", Init::Const(1.0))?,
        })
    }

    /// The windows, normalised.
    pub fn forward(&self, states: &Tensor) -> Result<Tensor> {
        states
            .broadcast_sub(&self.mean.detach())?
            .broadcast_mul(&self.inv_std.detach())
    }
}

/// PPO's actor: encoder, MLP trunk, mean head, a state-independent log-std.
#[derive(Debug, Clone)]
pub struct DiagGaussianPolicy {
    norm: ObsNorm,
    encoder: Encoder,
    trunk: Mlp,
    mean: Linear,
    log_std: Tensor,
    log_std_min: f64,
    log_std_max: f64,
}

impl DiagGaussianPolicy {
    /// The actor of `cfg` under `vb`; the log-std starts at `log_std_init` (SB3: 0).
    pub fn new(cfg: &NetsConfig, vb: VarBuilder, log_std_init: f64) -> Result<Self> {
        let (encoder, trunk, last) = encoder_and_trunk(cfg, &vb)?;
        Ok(Self {
            norm: ObsNorm::new(&vb)?,
            encoder,
            trunk,
            mean: linear(last, ACTION_DIM, vb.pp("mean"))?,
            log_std: vb.get_with_hints(ACTION_DIM, "log_std", Init::Const(log_std_init))?,
            log_std_min: f64::from(cfg.log_std_min),
            log_std_max: f64::from(cfg.log_std_max),
        })
    }

    /// Mean `[B, 3]` and the clamped log-std `[3]` of each window's action distribution.
    pub fn distribution(&self, states: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let z = self
            .trunk
            .forward(&self.encoder.forward(&self.norm.forward(states)?, mask)?)?;
        let mean = self.mean.forward(&z)?;
        let log_std = self.log_std.clamp(self.log_std_min, self.log_std_max)?;
        Ok((mean, log_std))
    }

    /// The deterministic action: the mean, clipped to the action box as the env would.
    pub fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.distribution(states, mask)?.0.clamp(-1.0, 1.0)
    }
}

/// `[B]` log-density of `actions` `[B, 3]` under N(mean `[B, 3]`, exp(log_std `[3]`)).
pub fn diag_gaussian_log_prob(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let z = actions.sub(mean)?.broadcast_div(&log_std.exp()?)?;
    let per_dim = (z.sqr()? * -0.5)?.broadcast_sub(log_std)?;
    per_dim
        .sum(D::Minus1)?
        .affine(1.0, -(ACTION_DIM as f64) * HALF_LN_TAU)
}

/// The entropy of the diagonal Gaussian with `log_std` `[3]`: `sum(log_std) + 3 (0.5 + 0.5 ln 2 pi)`.
pub fn diag_gaussian_entropy(log_std: &Tensor) -> Result<Tensor> {
    log_std
        .sum_all()?
        .affine(1.0, ACTION_DIM as f64 * (0.5 + HALF_LN_TAU))
}

/// PPO's critic: its own encoder and an MLP to one value.
#[derive(Debug, Clone)]
pub struct ValueNetwork {
    norm: ObsNorm,
    encoder: Encoder,
    head: Mlp,
}

impl ValueNetwork {
    /// The value network of `cfg` under `vb`.
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        let mut widths: Vec<usize> = cfg.hidden.iter().map(|w| *w as usize).collect();
        widths.push(1);
        Ok(Self {
            norm: ObsNorm::new(&vb)?,
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            head: Mlp::new(Encoder::out_dim(cfg), &widths, false, vb.pp("head"))?,
        })
    }

    /// V of each window, `[B]`.
    pub fn value(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.head
            .forward(&self.encoder.forward(&self.norm.forward(states)?, mask)?)?
            .squeeze(D::Minus1)
    }
}
