//! SAC-Lagrangian's cost critic (`learner.cost_critic`), the candle reference: a Q network of
//! the collision cost, `Q_c(s, a) = E[c + gamma (1 - terminal) Q_c'(s', a')]` with `a'` the
//! policy's next action (the same sample the reward critics' target uses) and no entropy term,
//! trained like the reward critics (importance-weighted squared TD error, Adam at
//! `critic_lr`, Polyak-averaged target). The actor is charged `multiplier x Q_c(s, a~pi)`, so
//! that the constraint acts on the policy as soon as the multiplier moves, instead of through
//! a penalised reward the critics must first relearn (RCPO). This is the Lagrangian SAC of
//! Ha, Xu, Tan, Levine and Tan 2020 ("Learning to walk in the real world with minimal human
//! effort") and of OmniSafe's `SACLag`.
//!
//! Its variables are `qc.*`. They are saved in the `critics` and `targets` groups beside
//! `q1.*` and `q2.*`, and its optimiser under `cost.` in `optimizer`, so a checkpoint with a
//! cost critic differs from one without only by those names, and restoring one into the other
//! fails on them by name (`AlgorithmError::Missing` or `Unexpected`).

use alsac_common::config::{LearnerConfig, NetsConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Tensor, Var};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::QNetwork;

use crate::algorithm::{
    hard_update, pairs, polyak, AlgorithmError, BatchTensors, CandleError, CostTerm,
};

/// The prefix of the cost critic's variables.
pub const COST_CRITIC_PREFIX: &str = "qc";
/// The prefix of its optimiser state in a checkpoint's `optimizer` group.
pub const COST_OPT_PREFIX: &str = "cost.";

/// The cost critic, its target and optimiser.
pub struct CostCritic {
    pub(crate) vars: VarMap,
    q: QNetwork,
    pub(crate) target_vars: VarMap,
    target: QNetwork,
    target_pairs: Vec<(Var, Var)>,
    pub(crate) opt: Adam,
}

/// One update's cost-critic pass: its encodings of `s`, for the actor's term.
pub(crate) struct CostPass {
    enc: Tensor,
}

impl CostCritic {
    /// A fresh critic (seeded apart from the reward critics), its target a copy.
    pub fn new(learner: &LearnerConfig, nets: &NetsConfig, seed: u64) -> Result<Self, CandleError> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let q = QNetwork::new(
            nets,
            VarBuilder::from_varmap(&vars, DType::F32, &device).pp(COST_CRITIC_PREFIX),
        )?;
        let target_vars = VarMap::new();
        let target = QNetwork::new(
            nets,
            VarBuilder::from_varmap(&target_vars, DType::F32, &device).pp(COST_CRITIC_PREFIX),
        )?;
        alsac_common::nets::init_seeded(&vars, seed ^ 0xc057)?;
        let target_pairs = pairs(&vars, &target_vars)?;
        hard_update(&target_pairs)?;
        Ok(Self {
            opt: Adam::new(&vars, learner.critic_lr)?,
            vars,
            q,
            target_vars,
            target,
            target_pairs,
        })
    }

    /// The cost column of `cost` as a tensor, checked against B.
    fn costs(cost: &CostTerm, b: usize, device: &Device) -> Result<Tensor, AlgorithmError> {
        if cost.costs.len() != b {
            return Err(AlgorithmError::Batch {
                what: "costs",
                len: cost.costs.len(),
                want: b,
            });
        }
        Ok(Tensor::from_slice(cost.costs, b, device)?)
    }

    /// Trains on the batch: target `c + gamma (1 - terminal) Q_c'(s', next_action)`.
    pub(crate) fn update(
        &mut self,
        t: &BatchTensors,
        cost: &CostTerm,
        next_action: &Tensor,
        gamma: f64,
    ) -> Result<CostPass, AlgorithmError> {
        let b = t.weights.dim(0)?;
        let c = Self::costs(cost, b, t.weights.device())?;
        let next = self.target.q(&t.s2, &t.s2_mask, next_action)?;
        let y = (c + ((&t.not_done * next)? * gamma)?)?.detach();
        let enc = self.q.encode(&t.s, &t.s_mask)?;
        let e = (self.q.q_encoded(&enc, &t.actions)? - &y)?;
        let loss = (e.sqr()? * &t.weights)?.mean_all()?;
        let grads = loss.backward()?;
        self.opt.step(&grads)?;
        Ok(CostPass { enc })
    }

    /// `multiplier x mean Q_c(s, action)` through the updated head on the pass's encodings
    /// (detached, as the reward critics' term is): the actor loss's cost term.
    pub(crate) fn actor_term(
        &self,
        pass: &CostPass,
        action: &Tensor,
        multiplier: f32,
    ) -> Result<Tensor, CandleError> {
        let qc = self.q.q_encoded(&pass.enc.detach(), action)?;
        qc.mean_all()? * multiplier as f64
    }

    /// Polyak: target <- tau online + (1 - tau) target.
    pub(crate) fn polyak(&self, tau: f64) -> Result<(), CandleError> {
        polyak(&self.target_pairs, tau)
    }
}
