//! Proximal Policy Optimization (Schulman et al. 2017) with the details that decide whether it
//! works (Huang et al. 2022, "The 37 implementation details of PPO"; Stable-Baselines3's
//! defaults): the clipped surrogate, GAE(lambda), an optional clipped value loss, an entropy
//! bonus, advantages normalised per minibatch, several epochs of shuffled minibatches over each
//! rollout, the global gradient norm clipped, and an early stop when the approximate KL
//! divergence from the iteration's starting policy passes 1.5 x `target_kl`.
//!
//! The actors collect the next rollout while the learner trains on the last (`max_policy_lag`
//! 1), so a rollout's collecting ("behaviour") policy is one iteration older than the policy an
//! iteration starts from. The update is decoupled PPO (Hilton et al. 2021, "Batch size-
//! invariance for policy optimization"): the ratio that is clipped and the KL that stops the
//! epochs are taken against the *proximal* policy, the one the iteration starts from, and each
//! item's surrogate is weighted by `pi_prox / pi_behaviour` (not truncated: with a lag of one
//! iteration the weights stay near 1; `lag_kl` in the statistics says how near). Without the
//! lag the two policies are one and this is the ordinary PPO update. Measured against the
//! behaviour policy instead (the first version), the KL of the lag alone passed the stop on
//! about half of the iterations before their first minibatch, so those iterations trained
//! neither network.
//!
//! The networks are `common::nets::onpolicy`'s (a diagonal Gaussian policy with a learned
//! log-std, and a value network), each on its own encoder of `[nets]`, so PPO runs over the
//! same `[B, K, 30]` windows as SAC: with the lstm and attn-lstm encoders the recurrent state
//! is rebuilt from each step's window of K states within its episode (the mask zeroes what lies
//! before the episode's start), never carried across episodes. Both networks live in one
//! `VarMap` (`policy.*`, `value.*`), the weights an actor needs to act and to value its steps.
//!
//! Hyperparameters: `[ppo]` ([`PpoConfig`], re-exported here): SB3's PPO defaults (learning
//! rate 3e-4, gamma 0.99, lambda 0.95, clip 0.2, 10 epochs of minibatches of 64, value weight
//! 0.5, gradient norm 0.5, entropy weight 0, log-std 0 at the start) plus a KL stop at 0.015
//! and the value clip off by default (its field says why).
//!
//! With `[ppo.lagrangian]` it is PPO-Lagrangian: each iteration first updates a multiplier on
//! the collision cost from the rollout's share of colliding steps, then trains on `reward -
//! multiplier x cost` (`lagrange`).
//!
//! The arithmetic free of the networks (GAE, the losses, the gradient clip) is in `math`, the
//! observation normaliser's running statistics in `obs_stats`, the multiplier in `lagrange`;
//! all are re-exported here.

use std::collections::{BTreeMap, HashMap};

use alsac_common::config::NetsConfig;
pub use alsac_common::config::PpoConfig;
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Tensor};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::onpolicy::{
    diag_gaussian_entropy, diag_gaussian_log_prob, DiagGaussianPolicy, ValueNetwork,
    OBS_NORM_TENSORS,
};
use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};

mod math;
mod obs_stats;

pub use crate::lagrange::Lagrange;
use crate::lagrange::LAGRANGE_PREFIX;
pub use math::{clip_grad_norm, decoupled_surrogate_loss, explained_variance, gae, value_loss};
pub use obs_stats::ObsStats;
use obs_stats::OBS_STATS_PREFIX;

use crate::algorithm::{
    adam_states, check_vars, export, export_adam, finite, group, load_adams, load_vars,
    normal_values, AlgorithmError, AlgorithmState, CandleError,
};

/// Windows per forward pass when the proximal log-probabilities are computed.
const LOG_PROB_CHUNK: usize = 1024;

/// One iteration's data: N segments of T consecutive steps of one env each, collected by the
/// policy whose log-probabilities and values they carry. Every column is segment-major.
#[derive(Debug, Clone, Copy)]
pub struct RolloutBatch<'a> {
    /// N.
    pub segments: usize,
    /// T.
    pub steps: usize,
    /// K.
    pub history_len: usize,
    /// `[N][T][K][30]`: the window each action was chosen from.
    pub states: &'a [f32],
    /// `[N][T][K]`.
    pub mask: &'a [f32],
    /// `[N][T][3]`: the sampled actions, before the env clips them.
    pub actions: &'a [f32],
    /// `[N][T]`: their log-probabilities under the collecting policy.
    pub log_probs: &'a [f32],
    /// `[N][T]`: the collecting value of each state.
    pub values: &'a [f32],
    /// `[N][T]`.
    pub rewards: &'a [f32],
    /// `[N][T]`: 1 where the step ended its episode in a terminal state (no bootstrap).
    pub terminals: &'a [f32],
    /// `[N][T]`: 1 where the step ended its episode at the time limit (bootstrap from
    /// `next_values`).
    pub truncated: &'a [f32],
    /// `[N][T]`: V of the state after the step, read where `truncated` is 1.
    pub next_values: &'a [f32],
    /// `[N][T]`: 1 where the step collided (what `[ppo.lagrangian]` constrains), else 0.
    pub costs: &'a [f32],
    /// `[N]`: V of the state after each segment's last step (read unless that step ended the
    /// episode).
    pub bootstrap: &'a [f32],
}

impl RolloutBatch<'_> {
    /// Fails unless every column has the length N, T and K imply.
    pub fn check(&self) -> Result<(), AlgorithmError> {
        let (n, t, k) = (self.segments, self.steps, self.history_len);
        if n == 0 || t == 0 || k == 0 {
            return Err(AlgorithmError::Batch {
                what: "segments, steps and history_len",
                len: 0,
                want: 1,
            });
        }
        let columns: [(&'static str, usize, usize); 11] = [
            ("states", self.states.len(), n * t * k * OBS_DIM),
            ("mask", self.mask.len(), n * t * k),
            ("actions", self.actions.len(), n * t * ACTION_DIM),
            ("log_probs", self.log_probs.len(), n * t),
            ("values", self.values.len(), n * t),
            ("rewards", self.rewards.len(), n * t),
            ("terminals", self.terminals.len(), n * t),
            ("truncated", self.truncated.len(), n * t),
            ("next_values", self.next_values.len(), n * t),
            ("costs", self.costs.len(), n * t),
            ("bootstrap", self.bootstrap.len(), n),
        ];
        for (what, len, want) in columns {
            if len != want {
                return Err(AlgorithmError::Batch { what, len, want });
            }
        }
        Ok(())
    }
}

/// What one iteration's epochs measured (means over the minibatches that stepped).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    /// The clipped surrogate loss.
    pub policy_loss: f32,
    /// The value loss.
    pub value_loss: f32,
    /// The policy's entropy.
    pub entropy: f32,
    /// The approximate KL from the iteration's starting (proximal) policy, `mean((r - 1) - ln r)`,
    /// of the last minibatch looked at.
    pub approx_kl: f32,
    /// The approximate KL from the collecting (behaviour) policy to the proximal one over the
    /// whole rollout, `mean((w - 1) - ln w)`: what the policy lag cost. 0 without a lag.
    pub lag_kl: f32,
    /// Share of items whose ratio left [1 - eps, 1 + eps].
    pub clip_fraction: f32,
    /// Optimiser steps this iteration.
    pub minibatch_steps: u32,
    /// Epochs begun (fewer than configured after a KL stop).
    pub epochs: u32,
    /// Whether the KL stop ended the iteration early.
    pub kl_stopped: bool,
    /// `1 - Var(R - V) / Var(R)` of the collecting values.
    pub explained_variance: f32,
    /// The rollout's share of colliding steps.
    pub cost_rate: f32,
    /// The collision cost's multiplier the iteration trained with (0 without
    /// `[ppo.lagrangian]`).
    pub multiplier: f32,
}

/// An action drawn for each window, with what the rollout must keep.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Acted {
    /// `[B][3]`: the sampled actions (unclipped).
    pub actions: Vec<f32>,
    /// `[B]`: their log-probabilities.
    pub log_probs: Vec<f32>,
    /// `[B]`: V of each window.
    pub values: Vec<f32>,
}

/// The PPO learner state.
pub struct Ppo {
    device: Device,
    vars: VarMap,
    policy: DiagGaussianPolicy,
    value: ValueNetwork,
    opt: Adam,
    cfg: PpoConfig,
    rng: Rng,
    iterations: u64,
    // Reused per iteration.
    advantages: Vec<f32>,
    returns: Vec<f32>,
    order: Vec<u32>,
    noise: Vec<f32>,
    weights: Vec<f32>,
    shaped: Vec<f32>,
    obs_stats: ObsStats,
    lagrange: Option<Lagrange>,
}

impl Ppo {
    /// Fresh networks (seeded; the mean head scaled by 0.01 so the first actions centre on 0,
    /// as SB3's orthogonal init with gain 0.01 does) and optimiser.
    pub fn new(cfg: &PpoConfig, nets: &NetsConfig, seed: u64) -> Result<Self, CandleError> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &device);
        let policy = DiagGaussianPolicy::new(nets, vb.pp("policy"), cfg.log_std_init)?;
        let value = ValueNetwork::new(nets, vb.pp("value"))?;
        alsac_common::nets::init_seeded(&vars, seed ^ 0x9907)?;
        {
            let data = vars
                .data()
                .lock()
                .map_err(|_| CandleError::Msg("VarMap lock poisoned".into()))?;
            let get = |name: &str| {
                data.get(name)
                    .ok_or_else(|| CandleError::Msg(format!("PPO policy has no {name}")))
            };
            let log_std = get("policy.log_std")?;
            log_std.set(
                &log_std
                    .as_tensor()
                    .ones_like()?
                    .affine(0.0, cfg.log_std_init)?,
            )?;
            let w = get("policy.mean.weight")?;
            w.set(&(w.as_tensor() * 0.01)?)?;
            let b = get("policy.mean.bias")?;
            b.set(&b.as_tensor().zeros_like()?)?;
        }
        Ok(Self {
            opt: Adam::new(&vars, cfg.learning_rate)?,
            device,
            vars,
            policy,
            value,
            cfg: cfg.clone(),
            rng: Rng::new(seed),
            iterations: 0,
            advantages: Vec::new(),
            returns: Vec::new(),
            order: Vec::new(),
            noise: Vec::new(),
            weights: Vec::new(),
            shaped: Vec::new(),
            obs_stats: ObsStats::default(),
            lagrange: cfg.lagrangian.as_ref().map(Lagrange::new),
        })
    }

    /// `ppo`.
    pub fn name(&self) -> &'static str {
        "ppo"
    }

    /// Iterations done.
    pub fn iterations(&self) -> u64 {
        self.iterations
    }

    /// The hyperparameters.
    pub fn config(&self) -> &PpoConfig {
        &self.cfg
    }

    /// Both networks' variables: the weights an actor needs.
    pub fn vars(&self) -> &VarMap {
        &self.vars
    }

    /// The deterministic action of each window `[B, K, 30]`, `[B, K]` -> `[B, 3]` (the mean,
    /// clipped to the action box).
    pub fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        Ok(self.policy.act(states, mask)?)
    }

    /// V of each window, `[B]`.
    pub fn value(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        Ok(self.value.value(states, mask)?)
    }

    /// An action for each window drawn from this learner's generator, with its log-probability
    /// and the window's value.
    pub fn explore(&mut self, states: &Tensor, mask: &Tensor) -> Result<Acted, AlgorithmError> {
        let (mean, log_std) = self.policy.distribution(states, mask)?;
        let rows = mean.dims()[0];
        normal_values(&mut self.rng, rows, 1.0, &mut self.noise);
        let noise = Tensor::from_slice(&self.noise, (rows, ACTION_DIM), &self.device)?;
        let actions = (&mean + noise.broadcast_mul(&log_std.exp()?)?)?;
        let log_probs = diag_gaussian_log_prob(&mean, &log_std, &actions)?;
        Ok(Acted {
            actions: actions.flatten_all()?.to_vec1()?,
            log_probs: log_probs.to_vec1()?,
            values: self.value.value(states, mask)?.to_vec1()?,
        })
    }

    /// One iteration: advantages of the whole rollout, then `epochs` passes of shuffled
    /// minibatches, stopped early by the KL bound.
    pub fn update(&mut self, batch: &RolloutBatch) -> Result<PpoStats, AlgorithmError> {
        batch.check()?;
        let (n, t, k) = (batch.segments, batch.steps, batch.history_len);
        let total = n * t;
        self.advantages.resize(total, 0.0);
        self.returns.resize(total, 0.0);
        let cost_rate = batch.costs.iter().map(|&c| f64::from(c)).sum::<f64>() / total as f64;
        let mut multiplier = 0.0;
        let rewards = match &mut self.lagrange {
            Some(l) => {
                multiplier = l.observe(cost_rate);
                l.shape(batch.rewards, batch.costs, &mut self.shaped);
                &self.shaped[..]
            }
            None => batch.rewards,
        };
        for s in 0..n {
            let r = s * t..(s + 1) * t;
            gae(
                &rewards[r.clone()],
                &batch.values[r.clone()],
                &batch.terminals[r.clone()],
                &batch.truncated[r.clone()],
                &batch.next_values[r.clone()],
                batch.bootstrap[s],
                self.cfg.gamma,
                self.cfg.gae_lambda,
                &mut self.advantages[r.clone()],
                &mut self.returns[r],
            );
        }
        let mut stats = PpoStats {
            explained_variance: explained_variance(&self.returns, batch.values),
            cost_rate: cost_rate as f32,
            multiplier: multiplier as f32,
            ..PpoStats::default()
        };
        let dev = &self.device.clone();
        let states = Tensor::from_slice(batch.states, (total, k, OBS_DIM), dev)?;
        let mask = Tensor::from_slice(batch.mask, (total, k), dev)?;
        let actions = Tensor::from_slice(batch.actions, (total, ACTION_DIM), dev)?;
        if self.cfg.normalize_observations {
            // Each window's newest state is the step's own observation.
            self.obs_stats.add(
                batch
                    .states
                    .chunks_exact(k * OBS_DIM)
                    .map(|w| &w[(k - 1) * OBS_DIM..]),
            );
            self.set_obs_norm()?;
        }
        let prox = self.log_probs_of(&states, &mask, &actions)?;
        let mut lag_kl = 0.0f64;
        self.weights.clear();
        for (p, b) in prox.iter().zip(batch.log_probs) {
            let log_w = f64::from(p - b);
            let w = log_w.exp();
            lag_kl += (w - 1.0) - log_w;
            self.weights.push(w as f32);
        }
        stats.lag_kl = finite(
            (lag_kl / total as f64) as f32,
            "PPO's policy-lag KL",
            self.iterations,
        )?;
        let prox_log_probs = Tensor::from_slice(&prox, total, dev)?;
        let weights = Tensor::from_slice(&self.weights, total, dev)?;
        let old_values = Tensor::from_slice(batch.values, total, dev)?;
        let advantages = Tensor::from_slice(&self.advantages, total, dev)?;
        let returns = Tensor::from_slice(&self.returns, total, dev)?;
        let mb = (self.cfg.minibatch_size as usize).clamp(1, total);
        let clip = self.cfg.clip_range;
        let (mut policy_sum, mut value_sum, mut entropy_sum, mut clipped_sum) =
            (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        'epochs: for _ in 0..self.cfg.epochs {
            stats.epochs += 1;
            self.shuffle(total);
            for chunk in self.order.chunks(mb) {
                let idx = Tensor::from_slice(chunk, chunk.len(), dev)?;
                let s = states.index_select(&idx, 0)?;
                let m = mask.index_select(&idx, 0)?;
                let (mean, log_std) = self.policy.distribution(&s, &m)?;
                let log_prob =
                    diag_gaussian_log_prob(&mean, &log_std, &actions.index_select(&idx, 0)?)?;
                let log_ratio = (log_prob - prox_log_probs.index_select(&idx, 0)?)?;
                let ratio = log_ratio.exp()?;
                let kl = ((&ratio - 1.0)? - &log_ratio)?
                    .mean_all()?
                    .to_scalar::<f32>()?;
                stats.approx_kl = finite(kl, "PPO's approximate KL", self.iterations)?;
                if let Some(target) = self.cfg.target_kl {
                    if f64::from(kl) > 1.5 * target {
                        stats.kl_stopped = true;
                        break 'epochs;
                    }
                }
                let mut adv = advantages.index_select(&idx, 0)?;
                if self.cfg.normalize_advantages && chunk.len() > 1 {
                    let mu = adv.mean_all()?;
                    let centred = adv.broadcast_sub(&mu)?;
                    let std = (centred.sqr()?.sum_all()? / (chunk.len() - 1) as f64)?.sqrt()?;
                    adv = centred.broadcast_div(&(std + 1e-8)?)?;
                }
                let policy_loss =
                    decoupled_surrogate_loss(&ratio, &weights.index_select(&idx, 0)?, &adv, clip)?;
                let v = self.value.value(&s, &m)?;
                let v_loss = value_loss(
                    &v,
                    &old_values.index_select(&idx, 0)?,
                    &returns.index_select(&idx, 0)?,
                    self.cfg.clip_range_vf,
                )?;
                let entropy = diag_gaussian_entropy(&log_std)?;
                let loss = ((&policy_loss - (&entropy * self.cfg.ent_coef)?)?
                    + (&v_loss * self.cfg.vf_coef)?)?;
                let loss_value = loss.to_scalar::<f32>()?;
                finite(loss_value, "PPO's loss", self.iterations)?;
                let mut grads = loss.backward()?;
                clip_grad_norm(&self.vars, &mut grads, self.cfg.max_grad_norm)?;
                self.opt.step(&grads)?;
                stats.minibatch_steps += 1;
                policy_sum += f64::from(policy_loss.to_scalar::<f32>()?);
                value_sum += f64::from(v_loss.to_scalar::<f32>()?);
                entropy_sum += f64::from(entropy.to_scalar::<f32>()?);
                let outside = (ratio - 1.0)?
                    .abs()?
                    .gt(clip)?
                    .to_dtype(DType::F32)?
                    .mean_all()?
                    .to_scalar::<f32>()?;
                clipped_sum += f64::from(outside);
            }
        }
        let steps = f64::from(stats.minibatch_steps.max(1));
        stats.policy_loss = (policy_sum / steps) as f32;
        stats.value_loss = (value_sum / steps) as f32;
        stats.entropy = (entropy_sum / steps) as f32;
        stats.clip_fraction = (clipped_sum / steps) as f32;
        self.iterations += 1;
        Ok(stats)
    }

    /// Writes the running statistics into both networks' normalisers.
    fn set_obs_norm(&self) -> Result<(), AlgorithmError> {
        let (mean, inv_std) = self.obs_stats.affine();
        let data = self
            .vars
            .data()
            .lock()
            .map_err(|_| CandleError::Msg("VarMap lock poisoned".into()))?;
        for net in ["policy", "value"] {
            for (name, v) in OBS_NORM_TENSORS.iter().zip([&mean, &inv_std]) {
                let key = format!("{net}.{name}");
                let var = data
                    .get(&key)
                    .ok_or_else(|| CandleError::Msg(format!("PPO has no {key}")))?;
                var.set(&Tensor::from_slice(v, OBS_DIM, &self.device)?)?;
            }
        }
        Ok(())
    }

    /// The log-probability of each action under the current policy (no gradient), in chunks
    /// of `LOG_PROB_CHUNK` windows so that a long rollout's forward pass stays small.
    fn log_probs_of(
        &self,
        states: &Tensor,
        mask: &Tensor,
        actions: &Tensor,
    ) -> Result<Vec<f32>, AlgorithmError> {
        let total = actions.dims()[0];
        let mut out = Vec::with_capacity(total);
        let mut start = 0;
        while start < total {
            let len = LOG_PROB_CHUNK.min(total - start);
            let (mean, log_std) = self.policy.distribution(
                &states.narrow(0, start, len)?.detach(),
                &mask.narrow(0, start, len)?,
            )?;
            let lp = diag_gaussian_log_prob(&mean, &log_std, &actions.narrow(0, start, len)?)?;
            out.extend(lp.detach().to_vec1::<f32>()?);
            start += len;
        }
        Ok(out)
    }

    /// A fresh permutation of `0..total` (Fisher-Yates from the learner's generator).
    fn shuffle(&mut self, total: usize) {
        self.order.clear();
        self.order.extend(0..total as u32);
        for i in (1..total).rev() {
            let j = self.rng.below(i as u64 + 1) as usize;
            self.order.swap(i, j);
        }
    }

    /// Everything needed to continue exactly: `actor` (both networks), `optimizer`, the
    /// iteration count and the generator.
    pub fn state(&self) -> Result<AlgorithmState, AlgorithmError> {
        let mut groups = BTreeMap::new();
        let mut policy = HashMap::new();
        export(&self.vars, "", &mut policy)?;
        // `actor`, like SAC's and TD3's actor group, so that evaluation and shipped policy
        // folders read `actor.safetensors` whatever the algorithm.
        groups.insert("actor".to_string(), policy);
        let mut opt = HashMap::new();
        export_adam(&[("", &self.opt)], &mut opt)?;
        // The observation statistics are training state like Adam's moments: in the same group
        // (a checkpoint holds a fixed set of groups), under their own prefix.
        for (name, t) in self.obs_stats.tensors(&self.device)? {
            opt.insert(format!("{OBS_STATS_PREFIX}{name}"), t);
        }
        if let Some(l) = &self.lagrange {
            l.insert_into(&mut opt, &self.device)?;
        }
        groups.insert("optimizer".to_string(), opt);
        Ok(AlgorithmState {
            algorithm: self.name().into(),
            groups,
            updates: self.iterations,
            rng: self.rng.state(),
            log_alpha: None,
        })
    }

    /// Continues from `state`; nothing changes unless every tensor fits.
    pub fn restore(&mut self, state: &AlgorithmState) -> Result<(), AlgorithmError> {
        if state.algorithm != self.name() {
            return Err(AlgorithmError::WrongAlgorithm {
                expected: self.name(),
                found: state.algorithm.clone(),
            });
        }
        let policy = group(state, "actor")?;
        check_vars("actor", policy, &[("", &self.vars)])?;
        let (stats, rest): (HashMap<String, Tensor>, HashMap<String, Tensor>) =
            group(state, "optimizer")?
                .iter()
                .map(|(k, t)| (k.clone(), t.clone()))
                .partition(|(k, _)| k.starts_with(OBS_STATS_PREFIX));
        let (lagrange, adam): (HashMap<String, Tensor>, HashMap<String, Tensor>) = rest
            .into_iter()
            .partition(|(k, _)| k.starts_with(LAGRANGE_PREFIX));
        // Without a multiplier in the checkpoint (a run from before `[ppo.lagrangian]` was
        // added to its config) the constraint starts from `multiplier_init`.
        let lagrange = self
            .cfg
            .lagrangian
            .as_ref()
            .map(|cfg| Lagrange::from_group(cfg, Some(&lagrange)))
            .transpose()?;
        // A checkpoint from before the normaliser has no statistics: it never normalised.
        let obs_stats = if stats.is_empty() {
            ObsStats::default()
        } else {
            let stats = stats
                .into_iter()
                .map(|(k, t)| (k[OBS_STATS_PREFIX.len()..].to_string(), t))
                .collect();
            ObsStats::from_tensors(&stats)?
        };
        let opt = adam_states(&adam, &[""]);
        load_adams(&mut [("", &mut self.opt)], &opt)?;
        load_vars(policy, &[("", &self.vars)])?;
        self.obs_stats = obs_stats;
        self.lagrange = lagrange;
        self.iterations = state.updates;
        self.rng = Rng::from_state(state.rng);
        Ok(())
    }
}
