//! Soft Actor-Critic (Haarnoja et al. 2018; the paper's Algorithm 1): twin Q critics with
//! Polyak-averaged targets, a tanh-Gaussian actor, automatic entropy temperature, no separate V
//! network. The encoder of `[nets]` makes it SAC (mlp), LSTM-SAC (lstm) or AL-SAC (attn-lstm).
//!
//! Hyperparameters (paper Table 1, `[learner]`): learning rates 5e-4 for actor, critics and
//! temperature; batch 256; gamma 0.99; tau 0.005; target entropy -|A| = -3. Time-limit
//! truncations bootstrap; true terminals do not. Importance weights from prioritized replay
//! scale the critic loss, and |TD error| of the first critic is the new priority.
//!
//! With `learner.cost_critic` it is SAC-Lagrangian with a critic of the cost
//! ([`crate::cost_critic`]): the actor loss gains `multiplier x Q_c(s, a~pi)`.

use std::collections::{BTreeMap, HashMap};

use alsac_common::config::{ActorLrSchedule, LearnerConfig, NetsConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Tensor, Var, D};
use alsac_common::nets::candle_nn::{Init, VarBuilder, VarMap};
use alsac_common::nets::{GaussianPolicy, TwinQ};
use alsac_common::rng::Rng;
use alsac_common::wire::ACTION_DIM;

use crate::algorithm::{
    adam_states, check_vars, export, export_adam, finite, group, hard_update, load_adams,
    load_vars, normal_noise, pairs, polyak, Algorithm, AlgorithmError, AlgorithmState,
    BatchTensors, CandleError, TrainBatch, UpdateStats,
};
use crate::average::CandleAverage;
use crate::cost_critic::{CostCritic, COST_OPT_PREFIX};

/// The SAC learner state.
pub struct Sac {
    device: Device,
    actor_vars: VarMap,
    actor: GaussianPolicy,
    critic_vars: VarMap,
    critic: TwinQ,
    target_vars: VarMap,
    target: TwinQ,
    /// (online, target) critic variables, paired once by name for the Polyak update.
    target_pairs: Vec<(Var, Var)>,
    alpha_vars: VarMap,
    log_alpha: Var,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    /// `learner.actor_lr` and its anneal, applied before each actor step.
    actor_lr: ActorLrSchedule,
    gamma: f64,
    tau: f64,
    target_entropy: f64,
    rng: Rng,
    updates: u64,
    priorities: Vec<f32>,
    /// `learner.cost_critic`.
    cost: Option<CostCritic>,
    /// `learner.actor_average`.
    average: CandleAverage,
}

impl Sac {
    /// Fresh networks (seeded) and optimisers.
    pub fn new(learner: &LearnerConfig, nets: &NetsConfig, seed: u64) -> Result<Self, CandleError> {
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
        hard_update(&target_pairs)?;
        let alpha_vars = VarMap::new();
        let log_alpha = alpha_vars.get(
            (),
            "log_alpha",
            Init::Const(learner.initial_alpha.ln()),
            DType::F32,
            &device,
        )?;
        let log_alpha = alpha_vars
            .data()
            .lock()
            .map_err(|_| CandleError::Msg("VarMap lock poisoned".into()))?
            .get("log_alpha")
            .cloned()
            .ok_or_else(|| CandleError::Msg(format!("log_alpha {:?}", log_alpha.dims())))?;
        Ok(Self {
            actor_opt: Adam::new(&actor_vars, learner.actor_lr)?,
            critic_opt: Adam::new(&critic_vars, learner.critic_lr)?,
            alpha_opt: Adam::new(&alpha_vars, learner.alpha_lr)?,
            actor_lr: ActorLrSchedule::new(learner),
            device,
            actor_vars,
            actor,
            critic_vars,
            critic,
            target_vars,
            target_pairs,
            target,
            alpha_vars,
            log_alpha,
            gamma: learner.gamma,
            tau: learner.tau,
            target_entropy: if learner.target_entropy == 0.0 {
                -(ACTION_DIM as f64)
            } else {
                learner.target_entropy
            },
            rng: Rng::new(seed),
            updates: 0,
            priorities: Vec::new(),
            cost: if learner.cost_critic {
                Some(CostCritic::new(learner, nets, seed)?)
            } else {
                None
            },
            average: CandleAverage::new(learner.actor_average),
        })
    }

    /// The actor network.
    pub fn actor(&self) -> &GaussianPolicy {
        &self.actor
    }

    /// The current temperature.
    pub fn alpha(&self) -> Result<f32, CandleError> {
        self.log_alpha.as_tensor().exp()?.to_scalar::<f32>()
    }

    /// The actor's variables.
    pub fn actor_vars(&self) -> &VarMap {
        &self.actor_vars
    }

    /// The critics' variables (`q1.*`, `q2.*`).
    pub fn critic_vars(&self) -> &VarMap {
        &self.critic_vars
    }

    /// The target critics' variables.
    pub fn target_vars(&self) -> &VarMap {
        &self.target_vars
    }

    /// The cost critic's variables and its target's (`qc.*`), with `learner.cost_critic`.
    pub fn cost_vars(&self) -> Option<(&VarMap, &VarMap)> {
        self.cost.as_ref().map(|c| (&c.vars, &c.target_vars))
    }

    /// The averaged actor's variables (`learner.actor_average`), once averaging has begun.
    pub fn average_vars(&self) -> Option<&VarMap> {
        self.average.vars()
    }

    /// The number of actors in the average (`learner.actor_average`).
    pub fn average_count(&self) -> u64 {
        self.average.count()
    }

    /// The temperature's variable (`log_alpha`).
    pub fn alpha_vars(&self) -> &VarMap {
        &self.alpha_vars
    }

    /// log alpha.
    pub fn log_alpha_value(&self) -> Result<f32, CandleError> {
        self.log_alpha.as_tensor().to_scalar::<f32>()
    }

    /// Sets log alpha.
    pub fn set_log_alpha(&self, value: f32) -> Result<(), CandleError> {
        self.log_alpha.set(&Tensor::new(value, &self.device)?)
    }

    /// The entropy target.
    pub fn target_entropy(&self) -> f64 {
        self.target_entropy
    }

    /// Sets the epsilon of all three optimisers. Tests use a large one: Adam's step is then
    /// proportional to the gradient, so comparing steps compares gradients.
    pub fn set_adam_eps(&mut self, eps: f64) {
        for opt in [
            &mut self.actor_opt,
            &mut self.critic_opt,
            &mut self.alpha_opt,
        ] {
            opt.eps = eps;
        }
        if let Some(c) = &mut self.cost {
            c.opt.eps = eps;
        }
    }

    /// The variables each saved group holds: the cost critic's beside the reward critics'.
    fn saved_maps(&self) -> [(&'static str, Vec<(&'static str, &VarMap)>); 3] {
        let mut critics = vec![("", &self.critic_vars)];
        let mut targets = vec![("", &self.target_vars)];
        if let Some((online, target)) = self.cost_vars() {
            critics.push(("", online));
            targets.push(("", target));
        }
        [
            ("actor", vec![("", &self.actor_vars)]),
            ("critics", critics),
            ("targets", targets),
        ]
    }

    pub(crate) fn rng_mut(&mut self) -> &mut Rng {
        &mut self.rng
    }

    pub(crate) fn rng_state(&self) -> [u64; 4] {
        self.rng.state()
    }

    fn step(&mut self, batch: &TrainBatch) -> Result<UpdateStats, AlgorithmError> {
        check_cost_term(self.cost.is_some(), batch)?;
        let t = BatchTensors::new(batch, &self.device)?;
        let b = batch.batch_size;
        let alpha = self.log_alpha.as_tensor().exp()?.detach();
        let alpha_b = alpha.broadcast_as(b)?;

        // Target: r + gamma (1 - terminal) (min Q'(s', a') - alpha log pi(a'|s')), no gradient.
        let noise = normal_noise(&mut self.rng, b, 1.0, &self.device)?;
        let next = self.actor.sample(&t.s2, &t.s2_mask, &noise)?;
        let q1t = self.target.q1.q(&t.s2, &t.s2_mask, &next.action)?;
        let q2t = self.target.q2.q(&t.s2, &t.s2_mask, &next.action)?;
        let soft = (q1t.minimum(&q2t)? - (&alpha_b * &next.log_prob)?)?;
        let y = (&t.rewards + ((&t.not_done * soft)? * self.gamma)?)?.detach();

        // Critics, weighted by the importance weights.
        let enc1 = self.critic.q1.encode(&t.s, &t.s_mask)?;
        let enc2 = self.critic.q2.encode(&t.s, &t.s_mask)?;
        let q1 = self.critic.q1.q_encoded(&enc1, &t.actions)?;
        let q2 = self.critic.q2.q_encoded(&enc2, &t.actions)?;
        let e1 = (&q1 - &y)?;
        let e2 = (&q2 - &y)?;
        let critic_loss = ((e1.sqr()? + e2.sqr()?)? * &t.weights)?.mean_all()?;
        let grads = critic_loss.backward()?;
        self.critic_opt.step(&grads)?;
        self.priorities = e1.abs()?.to_vec1::<f32>()?;
        let cost_pass = match (&mut self.cost, &batch.cost) {
            (Some(c), Some(term)) => Some(c.update(&t, term, &next.action, self.gamma)?),
            _ => None,
        };

        // Actor: maximise min Q(s, a~pi) - alpha log pi, through the updated critics' heads on
        // the encodings of s the critic update computed (detached: the actor loss trains the
        // actor only, and the encoders need not run again).
        let noise = normal_noise(&mut self.rng, b, 1.0, &self.device)?;
        let pi = self.actor.sample(&t.s, &t.s_mask, &noise)?;
        let q_pi = self
            .critic
            .q1
            .q_encoded(&enc1.detach(), &pi.action)?
            .minimum(&self.critic.q2.q_encoded(&enc2.detach(), &pi.action)?)?;
        let mut actor_loss = ((&alpha_b * &pi.log_prob)? - &q_pi)?.mean_all()?;
        if let (Some(c), Some(pass), Some(term)) = (&self.cost, &cost_pass, &batch.cost) {
            actor_loss = (actor_loss + c.actor_term(pass, &pi.action, term.multiplier)?)?;
        }
        let grads = actor_loss.backward()?;
        // The actor loss also reaches the critics; only the actor's optimiser uses it.
        self.actor_opt.lr = self.actor_lr.at(self.updates);
        self.actor_opt.step(&grads)?;

        // Temperature: alpha follows the entropy target.
        let log_pi = pi.log_prob.detach();
        let alpha_loss = (self.log_alpha.as_tensor().broadcast_as(b)?
            * (log_pi.clone() + self.target_entropy)?)?
            .mean_all()?
            .neg()?;
        let grads = alpha_loss.backward()?;
        self.alpha_opt.step(&grads)?;

        polyak(&self.target_pairs, self.tau)?;
        if let Some(c) = &self.cost {
            c.polyak(self.tau)?;
        }
        self.updates += 1;
        let u = self.updates;
        self.average.after_update(&self.actor_vars, u)?;
        Ok(UpdateStats {
            critic_loss: finite(critic_loss.to_scalar::<f32>()?, "the critic loss", u)?,
            actor_loss: finite(actor_loss.to_scalar::<f32>()?, "the actor loss", u)?,
            alpha: finite(self.alpha()?, "the temperature", u)?,
            entropy: log_pi.mean_all()?.neg()?.to_scalar::<f32>()?,
            mean_q: q1.mean(D::Minus1)?.to_scalar::<f32>()?,
        })
    }
}

impl Algorithm for Sac {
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
        &self.actor_vars
    }

    fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        Ok(self.actor.act(states, mask)?)
    }

    fn explore(&mut self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError> {
        let noise = normal_noise(&mut self.rng, states.dim(0)?, 1.0, &self.device)?;
        Ok(self.actor.sample(states, mask, &noise)?.action)
    }

    fn state(&self) -> Result<AlgorithmState, AlgorithmError> {
        let mut groups = BTreeMap::new();
        let cost = self.cost_vars();
        for (name, map, cost_map) in [
            ("actor", &self.actor_vars, None),
            ("critics", &self.critic_vars, cost.map(|c| c.0)),
            ("targets", &self.target_vars, cost.map(|c| c.1)),
        ] {
            let mut tensors = HashMap::new();
            export(map, "", &mut tensors)?;
            if let Some(m) = cost_map {
                export(m, "", &mut tensors)?;
            }
            groups.insert(name.to_string(), tensors);
        }
        let mut opt = HashMap::new();
        let mut opts = vec![
            ("actor.", &self.actor_opt),
            ("critic.", &self.critic_opt),
            ("alpha.", &self.alpha_opt),
        ];
        if let Some(c) = &self.cost {
            opts.push((COST_OPT_PREFIX, &c.opt));
        }
        export_adam(&opts, &mut opt)?;
        groups.insert("optimizer".into(), opt);
        self.average.save(&mut groups)?;
        Ok(AlgorithmState {
            algorithm: self.name().into(),
            groups,
            updates: self.updates,
            rng: self.rng.state(),
            log_alpha: Some(self.log_alpha.as_tensor().to_scalar::<f32>()?),
        })
    }

    fn restore(&mut self, state: &AlgorithmState) -> Result<(), AlgorithmError> {
        if state.algorithm != self.name() {
            return Err(AlgorithmError::WrongAlgorithm {
                expected: self.name(),
                found: state.algorithm.clone(),
            });
        }
        let log_alpha = state.log_alpha.ok_or_else(|| AlgorithmError::Missing {
            group: "manifest".into(),
            tensor: "log_alpha".into(),
        })?;
        for (name, maps) in &self.saved_maps() {
            check_vars(name, group(state, name)?, maps)?;
        }
        let staged_average = self.average.stage(state, &self.actor_vars)?;
        let mut prefixes = vec!["actor.", "critic.", "alpha."];
        if self.cost.is_some() {
            prefixes.push(COST_OPT_PREFIX);
        }
        let opt = adam_states(group(state, "optimizer")?, &prefixes);
        let mut opts = vec![
            ("actor.", &mut self.actor_opt),
            ("critic.", &mut self.critic_opt),
            ("alpha.", &mut self.alpha_opt),
        ];
        if let Some(c) = &mut self.cost {
            opts.push((COST_OPT_PREFIX, &mut c.opt));
        }
        load_adams(&mut opts, &opt)?;
        for (name, maps) in &self.saved_maps() {
            load_vars(group(state, name)?, maps)?;
        }
        self.average.commit(staged_average, &self.actor_vars)?;
        self.log_alpha.set(&Tensor::new(log_alpha, &self.device)?)?;
        self.updates = state.updates;
        self.rng = Rng::from_state(state.rng);
        Ok(())
    }
}

/// Fails unless the batch carries a cost term exactly when the learner has a cost critic.
pub(crate) fn check_cost_term(has_critic: bool, batch: &TrainBatch) -> Result<(), AlgorithmError> {
    match (has_critic, batch.cost.is_some()) {
        (true, false) => Err(AlgorithmError::CostTerm(
            "this SAC has a cost critic (learner.cost_critic) and the batch carries no costs and \
             multiplier",
        )),
        (false, true) => Err(AlgorithmError::CostTerm(
            "the batch carries a cost term and this SAC has no cost critic (learner.cost_critic \
             is false)",
        )),
        _ => Ok(()),
    }
}
