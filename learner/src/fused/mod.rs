//! The fused SAC learner: the same algorithm as [`crate::sac::Sac`] (which stays as the plain
//! candle reference), computed by hand-written forward and backward passes over flat
//! parameter storage, with an in-place Adam. It does only the work the update needs:
//!
//! - each encoder's per-state features (embedding or attention, and the LSTM input
//!   projection) are computed once for the K + 1 states of a window, and serve the actor's
//!   state and next-state windows;
//! - target critics and the next-state policy run forward only, without tapes for a backward
//!   pass;
//! - the actor loss evaluates the critics' heads on the encodings the critic update already
//!   computed (detached, as in the reference), and back-propagates into the action only;
//! - no gradient of a parameter is computed that no optimiser uses, no buffer is allocated or
//!   zero-filled after the first update, and activations stay in place between updates.
//!
//! Checkpoints and weights keep the reference's names and formats: the candle `VarMap`s of a
//! [`Sac`] hold the names and shapes, and are written from the flat storage when the weights
//! are broadcast or a checkpoint is taken.
//!
//! Each fused piece has a twin in `common::nets` (candle), named alike, and
//! `learner/tests/fused.rs` checks them equal through whole updates (every gradient of one
//! update for the mlp, lstm and attn-lstm encoders, `one_update_moves_every_parameter_as_the_reference_does`;
//! ten updates' parameters and actions, `ten_updates_give_the_reference_parameters_and_actions`):
//!
//! | fused | candle twin |
//! |---|---|
//! | `kernels::Linear` | `candle_nn::Linear` |
//! | `kernels::Mlp` | `common::nets::Mlp` |
//! | `kernels::Attention` | `common::nets::EntityAttention` |
//! | `kernels::Lstm` | `common::nets::MaskedLstm` |
//! | `nets::Encoder` | `common::nets::Encoder` |
//! | `nets::GaussianPolicy` | `common::nets::GaussianPolicy` |
//! | `nets::QNetwork` (two: the twin critics) | `common::nets::QNetwork` (`TwinQ`) |
//! | `cost::FusedCost` (`learner.cost_critic`) | [`crate::cost_critic::CostCritic`] |
//! | [`FusedSac`] | [`crate::sac::Sac`] |
//!
//! The update's phases share one workspace struct; the layer code is in `kernels`, the flat
//! parameter groups and their Adam in `group`, what `learner.precision` gives on this CPU in
//! `precision`.

// Numeric kernels: index loops over several equal-length slices read more plainly than
// zipped iterators, and layer passes take their tensors as arguments.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

mod cost;
mod critic;
mod group;
pub mod kernels;
pub mod layout;
pub mod nets;
mod precision;

pub use precision::{bf16_backend, bf16_products, precision_line};

use std::cell::Cell;
use std::collections::HashMap;

use alsac_common::config::{ActorAverage, ActorLrSchedule, LearnerConfig, NetsConfig};
use alsac_common::nets::candle::Tensor;
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};

use crate::algorithm::{
    normal_values, Algorithm, AlgorithmError, AlgorithmState, TrainBatch, UpdateStats,
};
use crate::sac::{check_cost_term, Sac};
use cost::FusedCost;
use critic::{both, CriticInputs, CriticWork};
use group::{FlatAdam, Group};
use kernels::Threads;
use layout::{Layout, LayoutError};
use nets::{EncoderTape, GaussianPolicy, GaussianPolicyTape, QNetwork};

impl From<LayoutError> for AlgorithmError {
    fn from(e: LayoutError) -> Self {
        match e {
            LayoutError::Candle(c) => AlgorithmError::Candle(c),
            other => AlgorithmError::Candle(crate::algorithm::CandleError::Msg(other.to_string())),
        }
    }
}

/// Buffers of one update, kept between updates.
#[derive(Default)]
struct Workspace {
    states: Vec<f32>,
    mask: Vec<f32>,
    noise_next: Vec<f32>,
    noise: Vec<f32>,
    actor_enc: EncoderTape,
    pi_next: GaussianPolicyTape,
    pi: GaussianPolicyTape,
    critics: [CriticWork; 2],
    y: Vec<f32>,
    dq: [Vec<f32>; 2],
    daction: Vec<f32>,
}

/// SAC with the fused engine; the same results as [`Sac`] to float rounding.
pub struct FusedSac {
    plain: Sac,
    actor: GaussianPolicy,
    critics: [QNetwork; 2],
    actor_g: Group,
    critic_g: Group,
    target_p: Vec<f32>,
    log_alpha: f32,
    alpha_adam: FlatAdam,
    ws: Workspace,
    threads: Threads,
    gamma: f32,
    tau: f32,
    target_entropy: f32,
    /// `learner.actor_lr` and its anneal, applied before each actor step.
    actor_lr: ActorLrSchedule,
    updates: u64,
    priorities: Vec<f32>,
    /// The actor's `VarMap` is behind the flat parameters.
    actor_stale: Cell<bool>,
    /// Where `q2.*` starts in the critics' flat layout (`q1.*` sorts before it).
    split: usize,
    batch: usize,
    history: usize,
    /// `learner.cost_critic`.
    cost: Option<FusedCost>,
    /// `learner.actor_average`, and the average over the actor's flat layout once it began.
    average: Option<ActorAverage>,
    avg_p: Option<Vec<f32>>,
    /// Actors in the average.
    avg_count: u64,
}

/// The FLOPs of one update, by part (multiply-adds count 2; element-wise work not counted).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct UpdateFlops {
    /// Forward passes.
    pub forward: f64,
    /// Backward passes.
    pub backward: f64,
}

impl UpdateFlops {
    /// Both.
    pub fn total(&self) -> f64 {
        self.forward + self.backward
    }
}

impl FusedSac {
    /// Fresh networks, the same as `Sac::new(learner, nets, seed)` makes.
    pub fn new(
        learner: &LearnerConfig,
        cfg: &NetsConfig,
        seed: u64,
    ) -> Result<Self, AlgorithmError> {
        let plain = Sac::new(learner, cfg, seed)?;
        let actor_g = Group::new(plain.actor_vars(), learner.actor_lr)?;
        let critic_g = Group::new(plain.critic_vars(), learner.critic_lr)?;
        let target_layout = Layout::of(plain.target_vars())?;
        let target_p = target_layout.pull(plain.target_vars())?;
        let actor = GaussianPolicy::new(cfg, &actor_g.layout)?;
        let critics = [
            QNetwork::new(cfg, &critic_g.layout, "q1")?,
            QNetwork::new(cfg, &critic_g.layout, "q2")?,
        ];
        let split = critic_g
            .layout
            .entries()
            .find(|(n, _, _)| n.starts_with("q2."))
            .map_or(critic_g.layout.len(), |(_, _, r)| r.start);
        let log_alpha = plain.log_alpha_value()?;
        let target_entropy = plain.target_entropy() as f32;
        let cost = plain
            .cost_vars()
            .map(|(online, target)| FusedCost::new(cfg, online, target, learner.critic_lr))
            .transpose()?;
        Ok(Self {
            cost,
            actor,
            critics,
            actor_g,
            critic_g,
            target_p,
            log_alpha,
            alpha_adam: FlatAdam::new(1, learner.alpha_lr),
            ws: Workspace::default(),
            threads: Threads {
                count: learner.threads.max(1) as usize,
                bf16: bf16_backend(learner.precision),
            },
            gamma: learner.gamma as f32,
            tau: learner.tau as f32,
            target_entropy,
            actor_lr: ActorLrSchedule::new(learner),
            updates: 0,
            priorities: Vec::new(),
            actor_stale: Cell::new(false),
            split,
            batch: learner.batch_size as usize,
            history: cfg.history_len as usize,
            average: learner.actor_average,
            avg_p: None,
            avg_count: 0,
            plain,
        })
    }

    /// Sets the epsilon of all three optimisers (see [`Sac::set_adam_eps`]).
    pub fn set_adam_eps(&mut self, eps: f64) {
        for opt in [
            &mut self.actor_g.adam,
            &mut self.critic_g.adam,
            &mut self.alpha_adam,
        ] {
            opt.eps = eps;
        }
        if let Some(c) = &mut self.cost {
            c.g.adam.eps = eps;
        }
        self.plain.set_adam_eps(eps);
    }

    /// The FLOPs of one update at the configured batch and history.
    pub fn flops(&self) -> UpdateFlops {
        let (b, k) = (self.batch, self.history);
        let (feat_all, win) = self.actor.encoder.flops((k + 1) * b, b, k);
        let (feat_k, _) = self.actor.encoder.flops(k * b, b, k);
        let policy = self.actor.head_flops(b);
        let qhead = self.critics[0].head_flops(b);
        // Forward: actor features of K + 1 states and two windows, two policy heads; two target
        // and two online critics (features of K states, one window, one head); two heads for the
        // actor loss.
        let forward =
            feat_all + 2.0 * win + 2.0 * policy + 4.0 * (feat_k + win + qhead) + 2.0 * qhead;
        // Backward (about twice the forward: input and weight gradients): the online critics,
        // the actor's heads, state window and features of K states, and the input gradients
        // (only) of the two heads in the actor loss.
        let backward = 2.0 * (2.0 * (feat_k + win + qhead) + policy + win + feat_k) + 2.0 * qhead;
        let (cf, cb) = match self.cost {
            Some(_) => FusedCost::flops(feat_k + win + qhead, qhead),
            None => (0.0, 0.0),
        };
        UpdateFlops {
            forward: forward + cf,
            backward: backward + cb,
        }
    }

    fn sync_actor(&self) -> Result<(), AlgorithmError> {
        if self.actor_stale.get() {
            self.actor_g
                .layout
                .push(&self.actor_g.p, self.plain.actor_vars())?;
            self.actor_stale.set(false);
        }
        Ok(())
    }

    fn step(&mut self, batch: &TrainBatch) -> Result<UpdateStats, AlgorithmError> {
        batch.check()?;
        check_cost_term(self.cost.is_some(), batch)?;
        // Parameters may have been replaced since the last update (a restore, a new engine
        // at a freed one's address): no weight packed before is trusted.
        kernels::bf16::weights_changed();
        let (b, k) = (batch.batch_size, batch.history_len);
        let th = self.threads;
        let ws = &mut self.ws;
        // Time-major states [K+1, B, 30] and mask [K+1, B].
        let t_all = k + 1;
        kernels::ensure(&mut ws.states, t_all * b * OBS_DIM);
        kernels::ensure(&mut ws.mask, t_all * b);
        for r in 0..b {
            for t in 0..t_all {
                let src = (r * t_all + t) * OBS_DIM;
                let dst = (t * b + r) * OBS_DIM;
                ws.states[dst..dst + OBS_DIM].copy_from_slice(&batch.states[src..src + OBS_DIM]);
                ws.mask[t * b + r] = batch.mask[r * t_all + t];
            }
        }
        // The reference draws the target noise, then the actor noise, from the same generator.
        normal_values(self.plain.rng_mut(), b, 1.0, &mut ws.noise_next);
        normal_values(self.plain.rng_mut(), b, 1.0, &mut ws.noise);
        let alpha = self.log_alpha.exp();
        let (st, mask) = (&ws.states, &ws.mask);

        // The actor's features of all K + 1 states, its next-state and state windows.
        let pa = &self.actor_g.p;
        let enc = &self.actor.encoder;
        enc.features(pa, st, 0, t_all, b, &mut ws.actor_enc, th);
        enc.window(pa, st, mask, 1, k, 1, &mut ws.actor_enc, th);
        enc.window(pa, st, mask, 0, k, 0, &mut ws.actor_enc, th);
        self.actor.sample(
            pa,
            ws.actor_enc.out(1),
            &ws.noise_next,
            b,
            &mut ws.pi_next,
            th,
        );

        // Targets: y = r + gamma (1 - terminal) (min Q'(s', a') - alpha log pi(a'|s')). With
        // two threads the two critics run side by side, each on one.
        let par = th.count > 1;
        let inputs = CriticInputs {
            states: st,
            mask,
            b,
            k,
            th: if par { th.single() } else { th },
        };
        let (critics, target_p) = (&self.critics, &self.target_p);
        let next_action = &ws.pi_next.action;
        both(par, &mut ws.critics, |j, w| {
            w.target(&critics[j], target_p, next_action, &inputs)
        });
        kernels::ensure(&mut ws.y, b);
        for r in 0..b {
            let soft = ws.critics[0].target_q.q()[r].min(ws.critics[1].target_q.q()[r])
                - alpha * ws.pi_next.log_prob[r];
            let not_done = 1.0 - batch.terminals[r];
            ws.y[r] = batch.rewards[r] + (not_done * soft) * self.gamma;
        }

        // Critics, weighted by the importance weights.
        let pc = &self.critic_g.p;
        let split = self.split;
        let y = &ws.y;
        let losses = both(par, &mut ws.critics, |j, w| {
            let range = if j == 0 { 0..split } else { split..pc.len() };
            w.online(&critics[j], pc, range, batch, y, &inputs)
        });
        let critic_loss = ((losses[0] + losses[1]) / b as f64) as f32;
        self.critic_g.g[..split].copy_from_slice(&ws.critics[0].g[..split]);
        self.critic_g.g[split..].copy_from_slice(&ws.critics[1].g[split..]);
        self.priorities.resize(b, 0.0);
        let mut mean_q = 0.0f64;
        for r in 0..b {
            let q = ws.critics[0].q.q()[r];
            self.priorities[r] = (q - ws.y[r]).abs();
            mean_q += q as f64;
        }
        self.critic_g
            .adam
            .step(&mut self.critic_g.p, &self.critic_g.g);
        // The cost critic, after the reward critics (as in the reference), on all threads.
        let full = CriticInputs { th, ..inputs };
        if let (Some(c), Some(term)) = (&mut self.cost, &batch.cost) {
            c.update(batch, term, &ws.pi_next.action, &full, self.gamma);
        }

        // Actor: maximise min Q(s, a~pi) - alpha log pi, through the updated critics' heads on
        // the critics' encodings of s (detached).
        let pa = &self.actor_g.p;
        let pc = &self.critic_g.p;
        self.actor
            .sample(pa, ws.actor_enc.out(0), &ws.noise, b, &mut ws.pi, th);
        for j in 0..2 {
            let w = &mut ws.critics[j];
            self.critics[j].q(pc, w.enc.out(0), &ws.pi.action, b, &mut w.pi_q, th);
        }
        let mut actor_loss = 0.0f64;
        let mut log_pi_sum = 0.0f64;
        let inv_b = 1.0 / b as f32;
        let dq = &mut ws.dq;
        kernels::ensure(&mut dq[0], b);
        kernels::ensure(&mut dq[1], b);
        for r in 0..b {
            let (q1, q2) = (ws.critics[0].pi_q.q()[r], ws.critics[1].pi_q.q()[r]);
            let qmin = q1.min(q2);
            let lp = ws.pi.log_prob[r];
            actor_loss += (alpha * lp - qmin) as f64;
            log_pi_sum += lp as f64;
            // candle's minimum splits the gradient of a tie in halves.
            let (m1, m2) = ((q1 == qmin) as u8 as f32, (q2 == qmin) as u8 as f32);
            dq[0][r] = -inv_b * m1 / (m2 + 1.0);
            dq[1][r] = -inv_b * m2 / (m1 + 1.0);
        }
        kernels::ensure(&mut ws.daction, b * ACTION_DIM);
        ws.daction.fill(0.0);
        for j in 0..2 {
            let w = &mut ws.critics[j];
            self.critics[j].backward(pc, None, &dq[j], &mut w.pi_q, th);
            self.critics[j].add_daction(&w.pi_q, &mut ws.daction);
        }
        if let (Some(c), Some(term)) = (&mut self.cost, &batch.cost) {
            actor_loss += c.actor_term(&ws.pi.action, term.multiplier, b, &mut ws.daction, th);
        }
        self.actor_g.g.fill(0.0);
        self.actor.backward(
            pa,
            &mut self.actor_g.g,
            ws.actor_enc.out(0),
            &ws.noise,
            &ws.daction,
            alpha * inv_b,
            &mut ws.pi,
            th,
        );
        let denc = std::mem::take(&mut ws.pi.denc);
        self.actor.encoder.backward(
            pa,
            &mut self.actor_g.g,
            st,
            mask,
            0,
            &denc,
            &mut ws.actor_enc,
            th,
        );
        ws.pi.denc = denc;
        self.actor_g.adam.set_lr(self.actor_lr.at(self.updates));
        self.actor_g.adam.step(&mut self.actor_g.p, &self.actor_g.g);
        self.actor_stale.set(true);

        // Temperature: d/d log_alpha of -mean(log_alpha (log pi + target)).
        let mean_log_pi = (log_pi_sum / b as f64) as f32;
        let grad = -(mean_log_pi + self.target_entropy);
        let mut la = [self.log_alpha];
        self.alpha_adam.step(&mut la, &[grad]);
        self.log_alpha = la[0];

        // Polyak: target <- tau online + (1 - tau) target.
        let (tau, keep) = (self.tau, 1.0 - self.tau);
        kernels::polyak(&mut self.target_p, &self.critic_g.p, tau, keep);
        if let Some(c) = &mut self.cost {
            c.polyak(tau);
        }
        kernels::bf16::weights_changed();
        self.updates += 1;
        let u = self.updates;
        // The averaged actor, with the reference's arithmetic (`crate::average`).
        if let Some(rate) = self.average.and_then(|a| a.rate(u, self.avg_count)) {
            match &mut self.avg_p {
                Some(avg) if rate < 1.0 => {
                    kernels::polyak(avg, &self.actor_g.p, rate as f32, (1.0 - rate) as f32)
                }
                Some(avg) => avg.copy_from_slice(&self.actor_g.p),
                None => self.avg_p = Some(self.actor_g.p.clone()),
            }
            self.avg_count += 1;
        }
        let finite = crate::algorithm::finite;
        Ok(UpdateStats {
            critic_loss: finite(critic_loss, "the critic loss", u)?,
            actor_loss: finite((actor_loss / b as f64) as f32, "the actor loss", u)?,
            alpha: finite(self.log_alpha.exp(), "the temperature", u)?,
            entropy: -mean_log_pi,
            mean_q: (mean_q / b as f64) as f32,
        })
    }
}

impl Algorithm for FusedSac {
    fn name(&self) -> &'static str {
        "sac"
    }

    fn update(&mut self, batch: &TrainBatch) -> Result<UpdateStats, AlgorithmError> {
        self.step(batch)
    }

    fn priorities(&self) -> &[f32] {
        &self.priorities
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn policy_vars(&self) -> &VarMap {
        if let Err(e) = self.sync_actor() {
            // Only a poisoned lock or an out-of-memory tensor can fail here; the broadcast
            // then carries the previous weights, and the next call tries again.
            eprintln!("learner: warning: could not refresh the actor's weights: {e}");
        }
        self.plain.actor_vars()
    }

    fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        self.sync_actor()?;
        self.plain.act(states, mask)
    }

    fn explore(&mut self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        self.sync_actor()?;
        self.plain.explore(states, mask)
    }

    fn state(&self) -> Result<AlgorithmState, AlgorithmError> {
        let mut groups = std::collections::BTreeMap::new();
        let mut actor = HashMap::new();
        self.actor_g
            .layout
            .tensors(&self.actor_g.p, "", &mut actor)?;
        let mut critics = HashMap::new();
        self.critic_g
            .layout
            .tensors(&self.critic_g.p, "", &mut critics)?;
        let mut targets = HashMap::new();
        self.critic_g
            .layout
            .tensors(&self.target_p, "", &mut targets)?;
        let mut opt = HashMap::new();
        self.actor_g
            .adam
            .save(&self.actor_g.layout, "actor.", &mut opt)?;
        self.critic_g
            .adam
            .save(&self.critic_g.layout, "critic.", &mut opt)?;
        let alpha_layout = Layout::of(self.plain.alpha_vars())?;
        self.alpha_adam.save(&alpha_layout, "alpha.", &mut opt)?;
        if let Some(c) = &self.cost {
            c.save(&mut critics, &mut targets, &mut opt)?;
        }
        groups.insert("actor".to_string(), actor);
        groups.insert("critics".to_string(), critics);
        groups.insert("targets".to_string(), targets);
        if let Some(avg) = &self.avg_p {
            let mut tensors = HashMap::new();
            self.actor_g.layout.tensors(avg, "", &mut tensors)?;
            groups.insert(crate::average::GROUP.to_string(), tensors);
            opt.insert(
                crate::average::COUNT.to_string(),
                crate::average::count_tensor(self.avg_count)?,
            );
        }
        groups.insert("optimizer".to_string(), opt);
        Ok(AlgorithmState {
            algorithm: self.name().into(),
            groups,
            updates: self.updates,
            rng: self.plain.rng_state(),
            log_alpha: Some(self.log_alpha),
        })
    }

    fn restore(&mut self, state: &AlgorithmState) -> Result<(), AlgorithmError> {
        // The reference checks every name and shape before it changes anything.
        self.plain.restore(state)?;
        let opt = crate::algorithm::group(state, "optimizer")?;
        let strip = |prefix: &str| -> HashMap<String, Tensor> {
            opt.iter()
                .filter_map(|(k, t)| k.strip_prefix(prefix).map(|n| (n.to_string(), t.clone())))
                .collect()
        };
        self.actor_g.p = self.actor_g.layout.pull(self.plain.actor_vars())?;
        self.critic_g.p = self.critic_g.layout.pull(self.plain.critic_vars())?;
        self.target_p = self.critic_g.layout.pull(self.plain.target_vars())?;
        kernels::bf16::weights_changed();
        self.actor_g
            .adam
            .load(&self.actor_g.layout, &strip("actor."))?;
        self.critic_g
            .adam
            .load(&self.critic_g.layout, &strip("critic."))?;
        let alpha_layout = Layout::of(self.plain.alpha_vars())?;
        self.alpha_adam.load(&alpha_layout, &strip("alpha."))?;
        if let (Some(c), Some((online, target))) = (&mut self.cost, self.plain.cost_vars()) {
            c.load(online, target, &strip(crate::cost_critic::COST_OPT_PREFIX))?;
        }
        self.log_alpha = self.plain.log_alpha_value()?;
        self.avg_p = self
            .plain
            .average_vars()
            .map(|m| self.actor_g.layout.pull(m))
            .transpose()?;
        self.avg_count = self.plain.average_count();
        self.updates = state.updates;
        self.actor_stale.set(false);
        Ok(())
    }
}
