//! Soft Actor-Critic (Haarnoja et al. 2018; the paper's Algorithm 1): twin Q critics with
//! Polyak-averaged targets, a tanh-Gaussian actor, automatic entropy temperature. The encoder
//! of `[nets]` makes it SAC (mlp), LSTM-SAC (lstm) or AL-SAC (attn-lstm).
//!
//! Hyperparameters (paper Table 1, `[learner]`): learning rates 5e-4, batch 256, gamma 0.99,
//! tau 0.005, target entropy -|A| = -3. Time-limit truncations bootstrap; true terminals do not.

use alsac_common::config::{LearnerConfig, NetsConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Result, Tensor, Var, D};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::{GaussianPolicy, TwinQ};
use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};

/// A training batch in plain floats: windows of K + 1 states (the state window is the first K,
/// the next-state window the last K).
#[derive(Debug, Clone, Copy)]
pub struct TrainBatch<'a> {
    /// B.
    pub batch_size: usize,
    /// K.
    pub history_len: usize,
    /// `[B][K+1][30]`.
    pub states: &'a [f32],
    /// `[B][K+1]`.
    pub mask: &'a [f32],
    /// `[B][3]`.
    pub actions: &'a [f32],
    /// `[B]`.
    pub rewards: &'a [f32],
    /// `[B]` 1 where the next state is terminal.
    pub terminals: &'a [f32],
    /// `[B]` importance weights (1 for uniform sampling).
    pub weights: &'a [f32],
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    /// Critic loss (both critics).
    pub critic_loss: f32,
    /// Actor loss.
    pub actor_loss: f32,
    /// Temperature after the update.
    pub alpha: f32,
    /// Mean -log pi of the batch (an entropy estimate).
    pub entropy: f32,
    /// Mean Q of the batch.
    pub mean_q: f32,
}

/// The SAC learner state.
pub struct Sac {
    device: Device,
    actor_vars: VarMap,
    actor: GaussianPolicy,
    critic: TwinQ,
    target: TwinQ,
    /// (online, target) critic variables, paired once by name for the Polyak update.
    target_pairs: Vec<(Var, Var)>,
    log_alpha: Var,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    gamma: f64,
    tau: f64,
    target_entropy: f64,
    rng: Rng,
    /// New priorities of the last batch: |TD error| of the first critic.
    pub priorities: Vec<f32>,
}

fn pairs(a: &VarMap, b: &VarMap) -> Result<Vec<(Var, Var)>> {
    let a = a
        .data()
        .lock()
        .map_err(|_| alsac_common::nets::candle::Error::Msg("lock".into()))?;
    let b = b
        .data()
        .lock()
        .map_err(|_| alsac_common::nets::candle::Error::Msg("lock".into()))?;
    let mut out = Vec::with_capacity(a.len());
    for (name, va) in a.iter() {
        let vb = b.get(name).ok_or_else(|| {
            alsac_common::nets::candle::Error::Msg(format!("target has no {name}"))
        })?;
        out.push((va.clone(), vb.clone()));
    }
    Ok(out)
}

impl Sac {
    /// Fresh networks (seeded) and optimisers.
    pub fn new(learner: &LearnerConfig, nets: &NetsConfig, seed: u64) -> Result<Self> {
        let device = Device::Cpu;
        let actor_vars = VarMap::new();
        let actor = GaussianPolicy::new(
            nets,
            VarBuilder::from_varmap(&actor_vars, DType::F32, &device),
        )?;
        let critic_vars = VarMap::new();
        let critic = TwinQ::new(
            nets,
            VarBuilder::from_varmap(&critic_vars, DType::F32, &device),
        )?;
        let target_vars = VarMap::new();
        let target = TwinQ::new(
            nets,
            VarBuilder::from_varmap(&target_vars, DType::F32, &device),
        )?;
        alsac_common::nets::init_seeded(&actor_vars, seed ^ 0xac70)?;
        alsac_common::nets::init_seeded(&critic_vars, seed ^ 0xc217)?;
        let target_pairs = pairs(&critic_vars, &target_vars)?;
        for (src, dst) in &target_pairs {
            dst.set(src.as_tensor())?;
        }
        let alpha_vars = VarMap::new();
        alpha_vars.get(
            1,
            "log_alpha",
            alsac_common::nets::candle_nn::Init::Const(learner.initial_alpha.ln()),
            DType::F32,
            &device,
        )?;
        let log_alpha = alpha_vars
            .data()
            .lock()
            .map_err(|_| alsac_common::nets::candle::Error::Msg("lock".into()))?
            .get("log_alpha")
            .cloned()
            .ok_or_else(|| alsac_common::nets::candle::Error::Msg("log_alpha".into()))?;
        Ok(Self {
            actor_opt: Adam::new(&actor_vars, learner.actor_lr)?,
            critic_opt: Adam::new(&critic_vars, learner.critic_lr)?,
            alpha_opt: Adam::new(&alpha_vars, learner.alpha_lr)?,
            device,
            actor_vars,
            actor,
            critic,
            target_pairs,
            target,
            log_alpha,
            gamma: learner.gamma,
            tau: learner.tau,
            target_entropy: if learner.target_entropy == 0.0 {
                -(ACTION_DIM as f64)
            } else {
                learner.target_entropy
            },
            rng: Rng::new(seed),
            priorities: Vec::new(),
        })
    }

    fn noise(&mut self, b: usize) -> Result<Tensor> {
        let mut v = Vec::with_capacity(b * ACTION_DIM);
        while v.len() < b * ACTION_DIM {
            let u1 = self.rng.next_f64().max(1e-12);
            let u2 = self.rng.next_f64();
            let r = (-2.0 * u1.ln()).sqrt();
            v.push((r * (std::f64::consts::TAU * u2).cos()) as f32);
            v.push((r * (std::f64::consts::TAU * u2).sin()) as f32);
        }
        v.truncate(b * ACTION_DIM);
        Tensor::from_vec(v, (b, ACTION_DIM), &self.device)
    }

    /// The actor, for acting.
    pub fn actor(&self) -> &GaussianPolicy {
        &self.actor
    }

    /// An exploratory action for each window, drawn with this learner's seeded generator.
    pub fn explore(&mut self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let noise = self.noise(states.dim(0)?)?;
        Ok(self.actor.sample(states, mask, &noise)?.action)
    }

    /// The actor's variables (the weights broadcast to actors).
    pub fn actor_vars(&self) -> &VarMap {
        &self.actor_vars
    }

    /// The current temperature.
    pub fn alpha(&self) -> Result<f32> {
        self.log_alpha
            .as_tensor()
            .exp()?
            .flatten_all()?
            .to_vec1::<f32>()
            .map(|v| v[0])
    }

    /// One gradient step of critics, actor and temperature, then the target update.
    pub fn update(&mut self, batch: &TrainBatch) -> Result<UpdateStats> {
        let (b, k) = (batch.batch_size, batch.history_len);
        let states = Tensor::from_slice(batch.states, (b, k + 1, OBS_DIM), &self.device)?;
        let mask = Tensor::from_slice(batch.mask, (b, k + 1), &self.device)?;
        let (s, s_mask) = (states.narrow(1, 0, k)?, mask.narrow(1, 0, k)?);
        let (s2, s2_mask) = (states.narrow(1, 1, k)?, mask.narrow(1, 1, k)?);
        let actions = Tensor::from_slice(batch.actions, (b, ACTION_DIM), &self.device)?;
        let rewards = Tensor::from_slice(batch.rewards, b, &self.device)?;
        let not_done = (1.0 - Tensor::from_slice(batch.terminals, b, &self.device)?)?;
        let weights = Tensor::from_slice(batch.weights, b, &self.device)?;
        let alpha = self.log_alpha.as_tensor().exp()?.detach();
        let alpha_b = alpha.broadcast_as(b)?;

        // Target: r + gamma (1 - terminal) (min Q'(s', a') - alpha log pi(a'|s')), no gradient.
        let noise = self.noise(b)?;
        let next = self.actor.sample(&s2, &s2_mask, &noise)?;
        let q1t = self.target.q1.q(&s2, &s2_mask, &next.action)?;
        let q2t = self.target.q2.q(&s2, &s2_mask, &next.action)?;
        let soft = (q1t.minimum(&q2t)? - (&alpha_b * &next.log_prob)?)?;
        let y = (rewards + ((not_done * soft)? * self.gamma)?)?.detach();

        // Critics.
        let q1 = self.critic.q1.q(&s, &s_mask, &actions)?;
        let q2 = self.critic.q2.q(&s, &s_mask, &actions)?;
        let e1 = (&q1 - &y)?;
        let e2 = (&q2 - &y)?;
        let critic_loss = ((e1.sqr()? + e2.sqr()?)? * &weights)?.mean_all()?;
        let grads = critic_loss.backward()?;
        self.critic_opt.step(&grads)?;
        self.priorities = e1.abs()?.to_vec1::<f32>()?;

        // Actor: maximise min Q(s, a~pi) - alpha log pi.
        let noise = self.noise(b)?;
        let pi = self.actor.sample(&s, &s_mask, &noise)?;
        let q_pi = self
            .critic
            .q1
            .q(&s, &s_mask, &pi.action)?
            .minimum(&self.critic.q2.q(&s, &s_mask, &pi.action)?)?;
        let actor_loss = ((&alpha_b * &pi.log_prob)? - &q_pi)?.mean_all()?;
        let grads = actor_loss.backward()?;
        self.actor_opt.step(&grads)?;

        // Temperature: alpha follows the entropy target.
        let log_pi = pi.log_prob.detach();
        let alpha_loss = (self.log_alpha.as_tensor().broadcast_as(b)?
            * (log_pi.clone() + self.target_entropy)?)?
            .mean_all()?
            .neg()?;
        let grads = alpha_loss.backward()?;
        self.alpha_opt.step(&grads)?;

        // Polyak averaging of the targets.
        for (src, dst) in &self.target_pairs {
            let mixed = ((src.as_tensor() * self.tau)? + (dst.as_tensor() * (1.0 - self.tau))?)?;
            dst.set(&mixed)?;
        }
        Ok(UpdateStats {
            critic_loss: critic_loss.to_scalar::<f32>()?,
            actor_loss: actor_loss.to_scalar::<f32>()?,
            alpha: self.alpha()?,
            entropy: log_pi.mean_all()?.neg()?.to_scalar::<f32>()?,
            mean_q: q1.mean(D::Minus1)?.to_scalar::<f32>()?,
        })
    }
}
