//! The fused twin of [`crate::cost_critic::CostCritic`]: SAC-Lagrangian's critic of the
//! collision cost over its own flat parameters (`qc.*`), trained with the same passes as a
//! reward critic (`CriticWork`), and its term `multiplier x Q_c(s, a~pi)` in the actor's loss
//! back-propagated into the action only.

use std::collections::HashMap;

use alsac_common::config::NetsConfig;
use alsac_common::nets::candle::Tensor;
use alsac_common::nets::candle_nn::VarMap;

use super::critic::{CriticInputs, CriticWork};
use super::group::Group;
use super::kernels::{self, Threads};
use super::layout::LayoutError;
use super::nets::QNetwork;
use crate::algorithm::{CostTerm, TrainBatch};
use crate::cost_critic::{COST_CRITIC_PREFIX, COST_OPT_PREFIX};

/// The cost critic, its target parameters and its buffers.
pub(super) struct FusedCost {
    q: QNetwork,
    pub(super) g: Group,
    target_p: Vec<f32>,
    work: CriticWork,
    y: Vec<f32>,
    dq: Vec<f32>,
}

impl FusedCost {
    /// From the reference's variables (`online`, `target`).
    pub(super) fn new(
        cfg: &NetsConfig,
        online: &VarMap,
        target: &VarMap,
        lr: f64,
    ) -> Result<Self, LayoutError> {
        let g = Group::new(online, lr)?;
        let target_p = g.layout.pull(target)?;
        Ok(Self {
            q: QNetwork::new(cfg, &g.layout, COST_CRITIC_PREFIX)?,
            g,
            target_p,
            work: CriticWork::default(),
            y: Vec::new(),
            dq: Vec::new(),
        })
    }

    /// The FLOPs of its passes in one update, (forward, backward), given a reward critic's
    /// `(features of K states + window + head)` and `head` FLOPs.
    pub(super) fn flops(critic: f64, head: f64) -> (f64, f64) {
        // Forward: the target and the online critic, and the head for the actor's term.
        // Backward: the online critic (twice its forward), the head's input gradient.
        (2.0 * critic + head, 2.0 * critic + head)
    }

    /// Trains on the batch: target `c + gamma (1 - terminal) Q_c'(s', next_action)`.
    pub(super) fn update(
        &mut self,
        batch: &TrainBatch,
        term: &CostTerm,
        next_action: &[f32],
        x: &CriticInputs,
        gamma: f32,
    ) {
        let b = x.b;
        self.work.target(&self.q, &self.target_p, next_action, x);
        kernels::ensure(&mut self.y, b);
        for r in 0..b {
            let not_done = 1.0 - batch.terminals[r];
            self.y[r] = term.costs[r] + (not_done * self.work.target_q.q()[r]) * gamma;
        }
        let range = 0..self.g.p.len();
        self.work
            .online(&self.q, &self.g.p, range, batch, &self.y, x);
        self.g.adam.step(&mut self.g.p, &self.work.g);
    }

    /// The actor's cost term on the updated head over the online pass's encodings: adds
    /// `d(multiplier x mean Q_c)/d action` to `daction` and returns `multiplier x sum Q_c`.
    pub(super) fn actor_term(
        &mut self,
        action: &[f32],
        multiplier: f32,
        b: usize,
        daction: &mut [f32],
        th: Threads,
    ) -> f64 {
        let w = &mut self.work;
        self.q
            .q(&self.g.p, w.enc.out(0), action, b, &mut w.pi_q, th);
        kernels::ensure(&mut self.dq, b);
        self.dq.fill(multiplier / b as f32);
        self.q.backward(&self.g.p, None, &self.dq, &mut w.pi_q, th);
        self.q.add_daction(&w.pi_q, daction);
        w.pi_q.q().iter().map(|q| (multiplier * q) as f64).sum()
    }

    /// Polyak: target <- tau online + (1 - tau) target.
    pub(super) fn polyak(&mut self, tau: f32) {
        kernels::polyak(&mut self.target_p, &self.g.p, tau, 1.0 - tau);
    }

    /// Adds its parameters to `critics`, its target's to `targets`, its Adam to `opt`.
    pub(super) fn save(
        &self,
        critics: &mut HashMap<String, Tensor>,
        targets: &mut HashMap<String, Tensor>,
        opt: &mut HashMap<String, Tensor>,
    ) -> Result<(), LayoutError> {
        self.g.layout.tensors(&self.g.p, "", critics)?;
        self.g.layout.tensors(&self.target_p, "", targets)?;
        self.g.adam.save(&self.g.layout, COST_OPT_PREFIX, opt)
    }

    /// Takes the reference's restored variables and the saved Adam (`cost.` stripped).
    pub(super) fn load(
        &mut self,
        online: &VarMap,
        target: &VarMap,
        adam: &HashMap<String, Tensor>,
    ) -> Result<(), LayoutError> {
        self.g.p = self.g.layout.pull(online)?;
        self.target_p = self.g.layout.pull(target)?;
        self.g.adam.load(&self.g.layout, adam)
    }
}
