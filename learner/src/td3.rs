//! Twin Delayed DDPG (Fujimoto et al. 2018), the paper's TD3 baseline: a deterministic tanh
//! actor, twin Q critics with clipped double-Q targets, target policy smoothing, and actor and
//! target updates every `policy_delay` critic updates.
//!
//! Hyperparameters (`[learner]`, the TD3 paper's values): learning rates 5e-4 (as SAC here),
//! gamma 0.99, tau 0.005, smoothing noise std 0.2 clipped to 0.5, policy delay 2, exploration
//! noise std 0.1 (the actors add it). Truncations bootstrap; terminals do not.

use std::collections::{BTreeMap, HashMap};

use alsac_common::config::{ActorLrSchedule, LearnerConfig, NetsConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Tensor, Var, D};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::{DeterministicPolicy, TwinQ};
use alsac_common::rng::Rng;

use crate::algorithm::{
    adam_states, check_vars, export, export_adam, finite, group, hard_update, load_adams,
    load_vars, normal_noise, pairs, polyak, Algorithm, AlgorithmError, AlgorithmState,
    BatchTensors, CandleError, TrainBatch, UpdateStats,
};
use crate::average::CandleAverage;

/// The TD3 learner state.
pub struct Td3 {
    device: Device,
    actor_vars: VarMap,
    actor: DeterministicPolicy,
    actor_target_vars: VarMap,
    actor_target: DeterministicPolicy,
    critic_vars: VarMap,
    critic: TwinQ,
    target_vars: VarMap,
    target: TwinQ,
    actor_pairs: Vec<(Var, Var)>,
    critic_pairs: Vec<(Var, Var)>,
    actor_opt: Adam,
    critic_opt: Adam,
    /// `learner.actor_lr` and its anneal, applied before each actor step.
    actor_lr: ActorLrSchedule,
    gamma: f64,
    tau: f64,
    policy_noise: f64,
    noise_clip: f64,
    policy_delay: u64,
    exploration_noise: f64,
    rng: Rng,
    updates: u64,
    last_actor_loss: f32,
    priorities: Vec<f32>,
    /// `learner.actor_average` (averaged after every critic update: the actor moves on every
    /// `policy_delay`-th).
    average: CandleAverage,
}

impl Td3 {
    /// Fresh networks (seeded) and optimisers.
    pub fn new(learner: &LearnerConfig, nets: &NetsConfig, seed: u64) -> Result<Self, CandleError> {
        let device = Device::Cpu;
        let vb = |map: &VarMap| VarBuilder::from_varmap(map, DType::F32, &device);
        let actor_vars = VarMap::new();
        let actor = DeterministicPolicy::new(nets, vb(&actor_vars))?;
        let actor_target_vars = VarMap::new();
        let actor_target = DeterministicPolicy::new(nets, vb(&actor_target_vars))?;
        let critic_vars = VarMap::new();
        let critic = TwinQ::new(nets, vb(&critic_vars))?;
        let target_vars = VarMap::new();
        let target = TwinQ::new(nets, vb(&target_vars))?;
        alsac_common::nets::init_seeded(&actor_vars, seed ^ 0xac70)?;
        alsac_common::nets::init_seeded(&critic_vars, seed ^ 0xc217)?;
        let actor_pairs = pairs(&actor_vars, &actor_target_vars)?;
        let critic_pairs = pairs(&critic_vars, &target_vars)?;
        hard_update(&actor_pairs)?;
        hard_update(&critic_pairs)?;
        Ok(Self {
            actor_opt: Adam::new(&actor_vars, learner.actor_lr)?,
            actor_lr: ActorLrSchedule::new(learner),
            critic_opt: Adam::new(&critic_vars, learner.critic_lr)?,
            device,
            actor_vars,
            actor,
            actor_target_vars,
            actor_target,
            critic_vars,
            critic,
            target_vars,
            target,
            actor_pairs,
            critic_pairs,
            gamma: learner.gamma,
            tau: learner.tau,
            policy_noise: learner.td3_policy_noise,
            noise_clip: learner.td3_noise_clip,
            policy_delay: u64::from(learner.td3_policy_delay.max(1)),
            exploration_noise: learner.td3_exploration_noise,
            rng: Rng::new(seed),
            updates: 0,
            last_actor_loss: 0.0,
            priorities: Vec::new(),
            average: CandleAverage::new(learner.actor_average),
        })
    }

    /// The actor network.
    pub fn actor(&self) -> &DeterministicPolicy {
        &self.actor
    }

    fn step(&mut self, batch: &TrainBatch) -> Result<UpdateStats, AlgorithmError> {
        let t = BatchTensors::new(batch, &self.device)?;
        let b = batch.batch_size;

        // Target policy smoothing: a' = clip(pi'(s') + clip(eps, -c, c), -1, 1).
        let eps = normal_noise(&mut self.rng, b, self.policy_noise, &self.device)?
            .clamp(-self.noise_clip, self.noise_clip)?;
        let a2 = (self.actor_target.act(&t.s2, &t.s2_mask)? + eps)?.clamp(-1.0, 1.0)?;
        // Clipped double Q.
        let q1t = self.target.q1.q(&t.s2, &t.s2_mask, &a2)?;
        let q2t = self.target.q2.q(&t.s2, &t.s2_mask, &a2)?;
        let y = (&t.rewards + ((&t.not_done * q1t.minimum(&q2t)?)? * self.gamma)?)?.detach();

        let q1 = self.critic.q1.q(&t.s, &t.s_mask, &t.actions)?;
        let q2 = self.critic.q2.q(&t.s, &t.s_mask, &t.actions)?;
        let e1 = (&q1 - &y)?;
        let e2 = (&q2 - &y)?;
        let critic_loss = ((e1.sqr()? + e2.sqr()?)? * &t.weights)?.mean_all()?;
        let grads = critic_loss.backward()?;
        self.critic_opt.step(&grads)?;
        self.priorities = e1.abs()?.to_vec1::<f32>()?;
        self.updates += 1;
        let u = self.updates;

        // Delayed actor and target updates.
        if u.is_multiple_of(self.policy_delay) {
            let pi = self.actor.act(&t.s, &t.s_mask)?;
            let actor_loss = self.critic.q1.q(&t.s, &t.s_mask, &pi)?.mean_all()?.neg()?;
            let grads = actor_loss.backward()?;
            // The schedule counts critic updates, as `learner.actor_lr_anneal` says.
            self.actor_opt.lr = self.actor_lr.at(u - 1);
            self.actor_opt.step(&grads)?;
            self.last_actor_loss = finite(actor_loss.to_scalar::<f32>()?, "the actor loss", u)?;
            polyak(&self.actor_pairs, self.tau)?;
            polyak(&self.critic_pairs, self.tau)?;
        }
        self.average.after_update(&self.actor_vars, u)?;
        Ok(UpdateStats {
            critic_loss: finite(critic_loss.to_scalar::<f32>()?, "the critic loss", u)?,
            actor_loss: self.last_actor_loss,
            alpha: 0.0,
            entropy: 0.0,
            mean_q: q1.mean(D::Minus1)?.to_scalar::<f32>()?,
        })
    }
}

impl Algorithm for Td3 {
    fn name(&self) -> &'static str {
        "td3"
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
        let noise = normal_noise(
            &mut self.rng,
            states.dim(0)?,
            self.exploration_noise,
            &self.device,
        )?;
        Ok((self.actor.act(states, mask)? + noise)?.clamp(-1.0, 1.0)?)
    }

    fn state(&self) -> Result<AlgorithmState, AlgorithmError> {
        let mut groups = BTreeMap::new();
        let mut actor = HashMap::new();
        export(&self.actor_vars, "", &mut actor)?;
        groups.insert("actor".to_string(), actor);
        let mut critics = HashMap::new();
        export(&self.critic_vars, "", &mut critics)?;
        groups.insert("critics".to_string(), critics);
        let mut targets = HashMap::new();
        export(&self.target_vars, "critic.", &mut targets)?;
        export(&self.actor_target_vars, "actor.", &mut targets)?;
        groups.insert("targets".to_string(), targets);
        let mut opt = HashMap::new();
        export_adam(
            &[("actor.", &self.actor_opt), ("critic.", &self.critic_opt)],
            &mut opt,
        )?;
        // The last actor loss is part of what the next updates report.
        opt.insert(
            "last_actor_loss".into(),
            Tensor::new(self.last_actor_loss, &self.device)?,
        );
        groups.insert("optimizer".into(), opt);
        self.average.save(&mut groups)?;
        Ok(AlgorithmState {
            algorithm: self.name().into(),
            groups,
            updates: self.updates,
            rng: self.rng.state(),
            log_alpha: None,
        })
    }

    fn restore(&mut self, state: &AlgorithmState) -> Result<(), AlgorithmError> {
        if state.algorithm != self.name() {
            return Err(AlgorithmError::WrongAlgorithm {
                expected: self.name(),
                found: state.algorithm.clone(),
            });
        }
        check_vars("actor", group(state, "actor")?, &[("", &self.actor_vars)])?;
        check_vars(
            "critics",
            group(state, "critics")?,
            &[("", &self.critic_vars)],
        )?;
        let target_maps = [
            ("critic.", &self.target_vars),
            ("actor.", &self.actor_target_vars),
        ];
        check_vars("targets", group(state, "targets")?, &target_maps)?;
        let staged_average = self.average.stage(state, &self.actor_vars)?;
        let opt_group = group(state, "optimizer")?;
        let last_actor_loss = opt_group
            .get("last_actor_loss")
            .ok_or_else(|| AlgorithmError::Missing {
                group: "optimizer".into(),
                tensor: "last_actor_loss".into(),
            })?
            .to_scalar::<f32>()?;
        let opt = adam_states(opt_group, &["actor.", "critic."]);
        load_adams(
            &mut [
                ("actor.", &mut self.actor_opt),
                ("critic.", &mut self.critic_opt),
            ],
            &opt,
        )?;
        load_vars(group(state, "actor")?, &[("", &self.actor_vars)])?;
        load_vars(group(state, "critics")?, &[("", &self.critic_vars)])?;
        load_vars(group(state, "targets")?, &target_maps)?;
        self.average.commit(staged_average, &self.actor_vars)?;
        self.last_actor_loss = last_actor_loss;
        self.updates = state.updates;
        self.rng = Rng::from_state(state.rng);
        Ok(())
    }
}
