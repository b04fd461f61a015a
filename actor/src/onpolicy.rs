//! The actor's loop for PPO (`learner.algorithm = "ppo"`): on-policy collection. The actor
//! waits for the learner's first weights (there is no random warm-up), then in rounds: takes
//! the newest weights, steps its E envs `ppo.segment_steps` times with that one policy
//! (sampling the diagonal Gaussian, keeping each action's log-probability and each state's
//! value), and publishes one rollout segment per env on `rollouts`, with the value of the
//! state after the last step. Episode summaries go out as in the off-policy loop.
//!
//! A step that ends an episode at the time limit carries the value of its final state (the
//! bootstrap of a truncation); a diverged simulation's step is marked terminal (no bootstrap
//! from a state that is not finite). Blocked behind a full `rollouts` queue (the learner busy
//! with its epochs), the send gives up on the stop signal.
//!
//! The learner's epochs set the pace ([`RoundQuota`]): an actor collects the rounds one
//! iteration needs from it for each policy version, plus one round ahead, so that the next
//! iteration's data is ready when the learner finishes the last one (its policy one iteration
//! old, within `max_policy_lag`) and no actor collects rounds that could only go stale while the
//! learner is busy (the first version of this loop collected without a bound: with ten epochs an
//! iteration, three of four segments would have been dropped unused).

use std::time::{Duration, Instant};

use alsac_common::nets::candle::{DType, Device, Tensor};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::onpolicy::{diag_gaussian_log_prob, DiagGaussianPolicy, ValueNetwork};
use alsac_common::nets::{config_hash, import_safetensors, WeightsError};
use alsac_common::rng::Rng;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::{Transport, TransportError};
use alsac_common::wire::{
    EnvId, PolicyVersion, RolloutSegmentMut, SegmentLayout, SenderId, ACTION_DIM, OBS_DIM,
};
use alsac_common::Shutdown;

use crate::process::{actor_seed, ActorError, ActorReport, ActorSettings, Windows};
use crate::sim::env::VecEnv;
use crate::sim::model::RobotModel;

/// What one step's sampling gives for each env.
struct Sampled {
    /// `[E][3]`, unclipped.
    actions: Vec<f32>,
    /// `[E]`.
    log_probs: Vec<f32>,
    /// `[E]`.
    values: Vec<f32>,
}

/// PPO's policy and value network on one `VarMap` (`policy.*`, `value.*`), as the learner
/// broadcasts them.
struct OnPolicyNets {
    varmap: VarMap,
    policy: DiagGaussianPolicy,
    value: ValueNetwork,
}

impl OnPolicyNets {
    fn new(nets: &alsac_common::config::NetsConfig) -> Result<Self, ActorError> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        Ok(Self {
            policy: DiagGaussianPolicy::new(nets, vb.pp("policy"), 0.0)?,
            value: ValueNetwork::new(nets, vb.pp("value"))?,
            varmap,
        })
    }

    fn tensors(w: &Windows, rows: usize) -> Result<(Tensor, Tensor), ActorError> {
        let dev = Device::Cpu;
        Ok((
            Tensor::from_slice(
                &w.window[..rows * w.k * OBS_DIM],
                (rows, w.k, OBS_DIM),
                &dev,
            )?,
            Tensor::from_slice(&w.mask[..rows * w.k], (rows, w.k), &dev)?,
        ))
    }

    /// Sampled actions (unclipped), their log-probabilities and the values of `w`'s windows.
    fn explore(&self, w: &Windows, rows: usize, noise: &[f32]) -> Result<Sampled, ActorError> {
        let (s, m) = Self::tensors(w, rows)?;
        let (mean, log_std) = self.policy.distribution(&s, &m)?;
        let noise = Tensor::from_slice(noise, (rows, ACTION_DIM), &Device::Cpu)?;
        let actions = (&mean + noise.broadcast_mul(&log_std.exp()?)?)?;
        let log_probs = diag_gaussian_log_prob(&mean, &log_std, &actions)?;
        Ok(Sampled {
            actions: actions.flatten_all()?.to_vec1()?,
            log_probs: log_probs.to_vec1()?,
            values: self.value.value(&s, &m)?.to_vec1()?,
        })
    }

    fn values(&self, w: &Windows, rows: usize) -> Result<Vec<f32>, ActorError> {
        let (s, m) = Self::tensors(w, rows)?;
        Ok(self.value.value(&s, &m)?.to_vec1()?)
    }
}

/// How many rounds (one segment per env) an actor may have collected by a given policy version:
/// `per_version` for every version since the first it saw, plus `per_version` ahead. A version
/// lower than the first (the learner restarted from an older checkpoint) starts the count
/// again; after `patience` without a new version one more round is allowed, so a lost segment
/// can never stall the run for longer than that.
#[derive(Debug, Clone)]
pub struct RoundQuota {
    per_version: u64,
    patience: Duration,
    first: Option<u64>,
    rounds: u64,
    waiting_since: Option<Instant>,
}

impl RoundQuota {
    /// `per_version` rounds a version (at least 1).
    pub fn new(per_version: u64, patience: Duration) -> Self {
        Self {
            per_version: per_version.max(1),
            patience,
            first: None,
            rounds: 0,
            waiting_since: None,
        }
    }

    /// Rounds one iteration takes from each actor: `segments` segments an iteration from
    /// `actors` actors of `envs` envs each, rounded up.
    pub fn per_version_of(segments: u32, actors: u32, envs: u32) -> u64 {
        u64::from(segments).div_ceil(u64::from(actors.max(1)) * u64::from(envs.max(1)))
    }

    /// Whether a round may start now with policy `version` (and, if so, counts it).
    pub fn try_start(&mut self, version: u64, now: Instant) -> bool {
        let first = match self.first {
            Some(f) if version >= f => f,
            _ => {
                self.first = Some(version);
                self.rounds = 0;
                version
            }
        };
        let allowed = (version - first + 2) * self.per_version;
        let waited = self
            .waiting_since
            .is_some_and(|t| now.duration_since(t) >= self.patience);
        if self.rounds < allowed || waited {
            self.rounds += 1;
            self.waiting_since = None;
            true
        } else {
            self.waiting_since.get_or_insert(now);
            false
        }
    }
}

/// Collects and publishes rollout segments until `shutdown` (or `max_env_steps`).
pub fn run(settings: ActorSettings, shutdown: Shutdown) -> Result<ActorReport, ActorError> {
    let config = &settings.config;
    let actor = settings.actor;
    let e = config.actor.envs_per_actor as usize;
    let k = config.nets.history_len as usize;
    let t_len = config.ppo.segment_steps as usize;
    let layout = SegmentLayout {
        steps: t_len,
        history_len: k,
    };
    let seed = actor_seed(config.run.seed, actor);
    let model = RobotModel::from_file(&settings.urdf)?;
    let mut envs = VecEnv::new(&config.env, &model, e, seed, actor)?;
    let mut rng = Rng::new(seed ^ 0x0ac7);
    let nets_hash = config_hash(&config.nets);
    // Counts env steps of whole segments, as the off-policy actor's counts transitions: what a
    // remote actor host sends is checked against it.
    let mut ledger = settings
        .ledger
        .as_deref()
        .map(crate::ledger::Ledger::open)
        .transpose()?;

    let transport = Transport::connect(
        &settings.run,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        &format!("actor-{}", actor.0),
    )?;
    let mut rollouts = transport.rollouts_publisher(SenderId::actor(actor), &shutdown)?;
    let mut episodes = transport.episodes_publisher(SenderId::actor(actor))?;
    let mut weights = transport.weights_subscriber()?;

    let nets = OnPolicyNets::new(&config.nets)?;
    let mut windows = Windows::new(e, k);
    for i in 0..e {
        windows.restart(i, &envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
    }
    // Windows of the final states of the envs whose episodes hit the time limit this step.
    let mut finals = Windows::new(e, k);
    let mut final_of: Vec<usize> = Vec::with_capacity(e);
    let mut segments: Vec<Vec<f32>> = (0..e).map(|_| vec![0.0; layout.float_len()]).collect();
    let mut noise = vec![0.0f32; e * ACTION_DIM];
    let mut clipped = vec![0.0f32; e * ACTION_DIM];
    let mut report = ActorReport {
        env_steps: 0,
        published: 0,
        episodes: 0,
        policy_version: None,
        refused_weights: 0,
        held_back: 0,
    };
    let mut version: Option<u64> = None;
    let mut last_log = Instant::now();
    let mut quota = RoundQuota::new(
        RoundQuota::per_version_of(
            config
                .ppo
                .segments(config.run.actors, config.actor.envs_per_actor),
            config.run.actors,
            config.actor.envs_per_actor,
        ),
        Duration::from_secs(10),
    );
    'rounds: while !shutdown.is_triggered()
        && settings.max_env_steps.is_none_or(|m| report.env_steps < m)
    {
        let outcome = weights.latest_weights(|w| {
            let v = w.header.header.policy_version.0;
            if w.header.nets_hash != nets_hash {
                return Err(format!(
                    "weights {v} are for another network (hash {:08x}, ours {nets_hash:08x})",
                    w.header.nets_hash
                ));
            }
            import_safetensors(&nets.varmap, w.safetensors)
                .map(|()| v)
                .map_err(|e: WeightsError| format!("weights {v}: {e}"))
        })?;
        match outcome {
            Some(Ok(v)) => version = Some(v),
            Some(Err(why)) => {
                report.refused_weights += 1;
                eprintln!("actor {}: refused {why}", actor.0);
            }
            None => {}
        }
        let Some(policy) = version else {
            // On-policy: nothing to collect with until the learner's first weights arrive.
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        if !quota.try_start(policy, Instant::now()) {
            // The learner has what it needs from this actor for now.
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        if config.env.reward_ramps() {
            envs.set_reward_at(policy);
        }
        for t in 0..t_len {
            for v in noise.iter_mut() {
                let u1 = rng.next_f64().max(1e-12);
                let u2 = rng.next_f64();
                *v = ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
            }
            let Sampled {
                actions,
                log_probs,
                values,
            } = nets.explore(&windows, e, &noise)?;
            if actions.iter().any(|a| !a.is_finite()) {
                return Err(ActorError::NonFiniteAction {
                    actor: actor.0,
                    version: policy,
                });
            }
            for (i, seg) in segments.iter_mut().enumerate() {
                let s = RolloutSegmentMut::split(layout, seg).map_err(ActorError::Segment)?;
                let (win, mask) = windows.of(i);
                s.states[t * k * OBS_DIM..(t + 1) * k * OBS_DIM].copy_from_slice(win);
                s.mask[t * k..(t + 1) * k].copy_from_slice(mask);
                s.actions[t * ACTION_DIM..(t + 1) * ACTION_DIM]
                    .copy_from_slice(&actions[i * ACTION_DIM..(i + 1) * ACTION_DIM]);
                s.log_probs[t] = log_probs[i];
                s.values[t] = values[i];
            }
            for (c, a) in clipped.iter_mut().zip(&actions) {
                *c = a.clamp(-1.0, 1.0);
            }
            envs.step(&clipped)?;
            report.env_steps += e as u64;
            final_of.clear();
            for (i, seg) in segments.iter_mut().enumerate() {
                let o = envs.outcomes[i];
                let terminal = o.terminal || o.diverged;
                let truncated = o.truncated && !terminal;
                let s = RolloutSegmentMut::split(layout, seg).map_err(ActorError::Segment)?;
                s.rewards[t] = o.reward;
                s.terminals[t] = f32::from(u8::from(terminal));
                s.truncated[t] = f32::from(u8::from(truncated));
                s.next_values[t] = 0.0;
                s.costs[t] = f32::from(u8::from(o.collided));
                if truncated {
                    // The final state's window: this env's window with the final state pushed.
                    let row = final_of.len();
                    let (win, mask) = windows.of(i);
                    finals.window[row * k * OBS_DIM..(row + 1) * k * OBS_DIM].copy_from_slice(win);
                    finals.mask[row * k..(row + 1) * k].copy_from_slice(mask);
                    finals.push(row, &envs.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
                    final_of.push(i);
                }
                let obs = &envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM];
                if let Some(summary) = envs.finished[i] {
                    episodes.publish(summary, PolicyVersion(policy))?;
                    report.episodes += 1;
                    windows.restart(i, obs);
                } else {
                    windows.push(i, obs);
                }
            }
            if !final_of.is_empty() {
                let v = nets.values(&finals, final_of.len())?;
                for (row, &i) in final_of.iter().enumerate() {
                    let s = RolloutSegmentMut::split(layout, &mut segments[i])
                        .map_err(ActorError::Segment)?;
                    s.next_values[t] = v[row];
                }
            }
            if shutdown.is_triggered() {
                // A partial segment is not sent: the learner takes whole segments only.
                report.held_back += ((t + 1) * e) as u64;
                break 'rounds;
            }
        }
        let bootstrap = nets.values(&windows, e)?;
        for (i, seg) in segments.iter().enumerate() {
            let n = t_len as u64;
            if let Some(l) = ledger.as_mut() {
                l.sending(n)?;
            }
            match rollouts.publish(
                layout,
                (actor, EnvId(i as u32)),
                PolicyVersion(policy),
                bootstrap[i],
                seg,
            ) {
                Ok(_) => {
                    report.published += n;
                    if let Some(l) = ledger.as_mut() {
                        l.sent(n)?;
                    }
                }
                Err(TransportError::GaveUp { .. }) => {
                    report.held_back += ((e - i) * t_len) as u64;
                    if let Some(l) = ledger.as_mut() {
                        l.held_back(n)?;
                    }
                    break 'rounds;
                }
                Err(err) => return Err(err.into()),
            }
        }
        if last_log.elapsed() > Duration::from_secs(30) {
            eprintln!(
                "actor {}: {} env steps, {} episodes, policy {policy}",
                actor.0, report.env_steps, report.episodes
            );
            last_log = Instant::now();
        }
    }
    rollouts.close(Duration::from_millis(500))?;
    report.policy_version = version;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_quota_allows_one_round_ahead_and_one_per_version_after() {
        assert_eq!(RoundQuota::per_version_of(8, 2, 4), 1);
        assert_eq!(RoundQuota::per_version_of(9, 2, 4), 2);
        assert_eq!(RoundQuota::per_version_of(32, 2, 4), 4);
        let t0 = Instant::now();
        let mut q = RoundQuota::new(1, Duration::from_secs(10));
        assert!(
            q.try_start(5, t0) && q.try_start(5, t0),
            "this version's round and one ahead"
        );
        assert!(
            !q.try_start(5, t0),
            "a third round with version 5 could only go stale"
        );
        assert!(
            q.try_start(6, t0) && !q.try_start(6, t0),
            "one more per version"
        );
        assert!(q.try_start(8, t0) && q.try_start(8, t0) && !q.try_start(8, t0));
        // The learner restarted from an older checkpoint: counting starts again.
        assert!(q.try_start(2, t0) && q.try_start(2, t0) && !q.try_start(2, t0));
        // A version that never comes: one more round after the patience, then wait again.
        let later = t0 + Duration::from_secs(11);
        assert!(!q.try_start(2, t0 + Duration::from_secs(9)));
        assert!(q.try_start(2, later) && !q.try_start(2, later));
        let mut four = RoundQuota::new(4, Duration::from_secs(10));
        assert_eq!((0..10).filter(|_| four.try_start(0, t0)).count(), 8);
    }
}
