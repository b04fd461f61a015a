//! The actor process's loop: steps a [`VecEnv`] of E environments, runs the policy once per
//! step for all of them with the newest weights (uniform random actions until the warm-up is
//! over and the first weights have arrived), keeps each environment's last K observations,
//! publishes transitions in batches and a summary at each episode's end.
//!
//! New weights are picked up without ever blocking the loop: the weights service keeps only
//! the newest message, and the loop looks at it every `weights_check_steps` steps.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::nets::infer::FastActor;
use alsac_common::nets::{config_hash, import_safetensors, ActingPolicy, WeightsError};
use alsac_common::rng::Rng;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::{Transport, TransportError};
use alsac_common::wire::{ActorId, PolicyVersion, SenderId, Transition, ACTION_DIM, OBS_DIM};
use alsac_common::{RunId, Shutdown};

use crate::sim::env::VecEnv;
use crate::sim::model::RobotModel;
use crate::sim::SimError;

/// How often (in vectorised steps) the loop looks for new weights.
pub const WEIGHTS_CHECK_STEPS: u64 = 10;

/// How often an actor that awaits its first weights looks for them.
const AWAIT_WEIGHTS_POLL: Duration = Duration::from_millis(10);

/// Whether the next step's actions are uniform random: before any weights arrived, and in
/// the warm-up of a fresh run. The random warm-up fills a fresh run's replay; a resumed
/// learner's first weights carry its update count (`first_version` > 0), and a trained policy
/// needs no warm-up.
pub fn acts_randomly(
    first_version: Option<u64>,
    version: Option<u64>,
    env_steps: u64,
    warmup_steps: u64,
) -> bool {
    version.is_none() || (first_version == Some(0) && env_steps < warmup_steps)
}

/// What an actor needs to run.
#[derive(Debug, Clone)]
pub struct ActorSettings {
    /// The run whose services to use.
    pub run: RunId,
    /// The run's config.
    pub config: RunConfig,
    /// This actor's id (0-based).
    pub actor: ActorId,
    /// The robot description (resolved path).
    pub urdf: PathBuf,
    /// Stop after this many env steps (None: until shut down).
    pub max_env_steps: Option<u64>,
    /// The transitions ledger that outlives the process (`ledger`), if any.
    pub ledger: Option<PathBuf>,
    /// Take no step before the learner's first weights arrive. The launcher's actors do: a
    /// resumed learner publishes its trained policy only once it has loaded its checkpoint,
    /// and the random steps an actor would take until then would go into the replay and the
    /// run's episodes as if they were a fresh run's warm-up. Without a learner (`alsac bench
    /// system`'s collection phase) an actor must not wait.
    pub await_weights: bool,
}

/// What an actor did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ActorReport {
    /// Env steps taken (all environments).
    pub env_steps: u64,
    /// Transitions published.
    pub published: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// The newest weights version in use at the end (None: still random).
    pub policy_version: Option<u64>,
    /// Weights messages refused (wrong network, NaN).
    pub refused_weights: u64,
    /// Transitions dropped at the stop because the replay server's rate limiter was holding
    /// inserts back and the queue stayed full, or no replay server was there to take them
    /// (never stored, never learned from).
    pub held_back: u64,
}

/// Why an actor stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The simulation failed.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The policy could not be built or run.
    #[error("policy: {0}")]
    Policy(#[from] alsac_common::nets::candle::Error),
    /// SAC's hand-written forward pass could not be built or run.
    #[error("policy: {0}")]
    FastPolicy(#[from] alsac_common::nets::infer::InferError),
    /// The policy produced NaN or infinite actions.
    #[error("actor {actor}: the policy of version {version} produced a non-finite action")]
    NonFiniteAction {
        /// The actor.
        actor: u32,
        /// The weights version.
        version: u64,
    },
    /// The transitions ledger could not be written.
    #[error(transparent)]
    Ledger(#[from] crate::ledger::LedgerError),
    /// A rollout segment buffer does not fit its layout (a bug, never user input).
    #[error("actor: rollout segment: {0}")]
    Segment(alsac_common::wire::WireError),
}

/// The seed of actor `actor` in a run seeded `seed`.
pub fn actor_seed(seed: u64, actor: ActorId) -> u64 {
    seed ^ 0xa5a5_0000_0000_0000 ^ (u64::from(actor.0) + 1).wrapping_mul(0xd134_2543_de82_ef95)
}

/// The last K observations of each of E environments, oldest first, with their masks (0 for
/// the zero padding before an episode's start): what the policy reads.
#[derive(Debug, Clone)]
pub(crate) struct Windows {
    pub(crate) k: usize,
    /// `[E][K][30]`, oldest first.
    pub(crate) window: Vec<f32>,
    /// `[E][K]`.
    pub(crate) mask: Vec<f32>,
}

impl Windows {
    /// Windows of `k` states for `e` environments, all padding.
    pub(crate) fn new(e: usize, k: usize) -> Self {
        Self {
            k,
            window: vec![0.0; e * k * OBS_DIM],
            mask: vec![0.0; e * k],
        }
    }

    /// Starts env `i`'s window at `obs` (an episode start).
    pub(crate) fn restart(&mut self, i: usize, obs: &[f32]) {
        let (k, w) = (self.k, &mut self.window);
        w[i * k * OBS_DIM..(i + 1) * k * OBS_DIM].fill(0.0);
        w[(i * k + k - 1) * OBS_DIM..(i * k + k) * OBS_DIM].copy_from_slice(obs);
        self.mask[i * k..(i + 1) * k].fill(0.0);
        self.mask[i * k + k - 1] = 1.0;
    }

    /// Appends `obs` to env `i`'s window.
    pub(crate) fn push(&mut self, i: usize, obs: &[f32]) {
        let k = self.k;
        let w = &mut self.window[i * k * OBS_DIM..(i + 1) * k * OBS_DIM];
        w.copy_within(OBS_DIM.., 0);
        w[(k - 1) * OBS_DIM..].copy_from_slice(obs);
        let m = &mut self.mask[i * k..(i + 1) * k];
        m.copy_within(1.., 0);
        m[k - 1] = 1.0;
    }

    /// Env `i`'s window and mask.
    pub(crate) fn of(&self, i: usize) -> (&[f32], &[f32]) {
        let k = self.k;
        (
            &self.window[i * k * OBS_DIM..(i + 1) * k * OBS_DIM],
            &self.mask[i * k..(i + 1) * k],
        )
    }
}

/// The policy and its K-step windows for E environments.
struct Acting {
    varmap: VarMap,
    policy: ActingPolicy,
    /// SAC's actor without candle (`nets::infer`), the one that acts; TD3 acts through
    /// `policy`.
    fast: Option<FastActor>,
    version: Option<u64>,
    windows: Windows,
    noise: Vec<f32>,
}

impl Acting {
    fn actions(&mut self, e: usize, rng: &mut Rng, out: &mut [f32]) -> Result<(), ActorError> {
        for v in self.noise.iter_mut() {
            let u1 = rng.next_f64().max(1e-12);
            let u2 = rng.next_f64();
            *v = ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
        }
        if let Some(fast) = &mut self.fast {
            let w = &self.windows;
            fast.explore(&w.window, &w.mask, &self.noise, out)?;
            return Ok(());
        }
        let dev = Device::Cpu;
        let w = &self.windows;
        let states = Tensor::from_slice(&w.window, (e, w.k, OBS_DIM), &dev)?;
        let mask = Tensor::from_slice(&w.mask, (e, w.k), &dev)?;
        let noise = Tensor::from_slice(&self.noise, (e, ACTION_DIM), &dev)?;
        let a = self
            .policy
            .explore(&states, &mask, &noise)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        out.copy_from_slice(&a);
        Ok(())
    }
}

/// Sends one batch of transitions, counting it in the report and the ledger as published, or
/// as held back when the send gave up because the process is stopping (returns true then).
fn publish(
    transitions: &mut alsac_common::transport::TransitionsPublisher,
    batch: &[Transition],
    mut ledger: Option<&mut crate::ledger::Ledger>,
    report: &mut ActorReport,
) -> Result<bool, ActorError> {
    let n = batch.len() as u64;
    if let Some(l) = ledger.as_deref_mut() {
        l.sending(n)?;
    }
    match transitions.publish(batch) {
        Ok(_) => {
            report.published += n;
            if let Some(l) = ledger {
                l.sent(n)?;
            }
            Ok(false)
        }
        Err(TransportError::GaveUp { .. }) => {
            report.held_back += n;
            if let Some(l) = ledger {
                l.held_back(n)?;
            }
            Ok(true)
        }
        Err(e) => Err(e.into()),
    }
}

/// Steps the environments until `shutdown` is triggered (or `max_env_steps`), publishing
/// transitions for the replay server (PPO's actors run `onpolicy::run`; `cli::run` picks).
pub fn run(settings: ActorSettings, shutdown: Shutdown) -> Result<ActorReport, ActorError> {
    let config = &settings.config;
    let actor = settings.actor;
    let e = config.actor.envs_per_actor as usize;
    let k = config.nets.history_len as usize;
    let seed = actor_seed(config.run.seed, actor);
    let model = RobotModel::from_file(&settings.urdf)?;
    let mut envs = VecEnv::new(&config.env, &model, e, seed, actor)?;
    let mut rng = Rng::new(seed ^ 0x0ac7);
    let nets_hash = config_hash(&config.nets);
    let mut ledger = settings
        .ledger
        .as_deref()
        .map(crate::ledger::Ledger::open)
        .transpose()?;

    let topology = Topology::new(config);
    let transport = Transport::connect(
        &settings.run,
        topology,
        Duration::from_secs(config.transport.send_timeout_secs),
        &format!("actor-{}", actor.0),
    )?;
    let mut transitions =
        transport.transitions_publisher_until(SenderId::actor(actor), &shutdown)?;
    let mut episodes = transport.episodes_publisher(SenderId::actor(actor))?;
    let mut weights = transport.weights_subscriber()?;

    let varmap = VarMap::new();
    let policy = ActingPolicy::new(
        config.learner.algorithm,
        config.learner.td3_exploration_noise,
        &config.nets,
        &varmap,
    )?;
    let fast = match config.learner.algorithm {
        alsac_common::config::AlgorithmKind::Sac => Some(FastActor::new(&config.nets, e, &varmap)?),
        _ => None,
    };
    let mut acting = Acting {
        varmap,
        policy,
        fast,
        version: None,
        windows: Windows::new(e, k),
        noise: vec![0.0; e * ACTION_DIM],
    };
    for i in 0..e {
        acting
            .windows
            .restart(i, &envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
    }

    let batch_len = config.actor.publish_batch_transitions.max(1) as usize;
    let mut batch: Vec<Transition> = Vec::with_capacity(batch_len + e);
    let mut actions = vec![0.0f32; e * ACTION_DIM];
    let mut prev_obs = vec![0.0f32; e * OBS_DIM];
    let mut positions = vec![(alsac_common::wire::EpisodeId(0), 0u32); e];
    let mut report = ActorReport {
        env_steps: 0,
        published: 0,
        episodes: 0,
        policy_version: None,
        refused_weights: 0,
        held_back: 0,
    };
    let mut last_log = Instant::now();
    let mut vec_steps = 0u64;
    let mut first_version: Option<u64> = None;
    while !shutdown.is_triggered() && settings.max_env_steps.is_none_or(|m| report.env_steps < m) {
        if vec_steps.is_multiple_of(WEIGHTS_CHECK_STEPS) {
            let outcome = weights.latest_weights(|w| {
                let version = w.header.header.policy_version.0;
                if w.header.nets_hash != nets_hash {
                    return Err(format!(
                        "weights {version} are for another network (hash {:08x}, ours {nets_hash:08x})",
                        w.header.nets_hash
                    ));
                }
                import_safetensors(&acting.varmap, w.safetensors)
                    .map_err(|e: WeightsError| format!("weights {version}: {e}"))?;
                if let Some(fast) = &mut acting.fast {
                    fast.load(&config.nets, &acting.varmap)
                        .map_err(|e| format!("weights {version}: {e}"))?;
                }
                Ok(version)
            })?;
            match outcome {
                Some(Ok(version)) => {
                    acting.version = Some(version);
                    first_version.get_or_insert(version);
                }
                Some(Err(why)) => {
                    report.refused_weights += 1;
                    eprintln!("actor {}: refused {why}", actor.0);
                }
                None => {}
            }
        }
        if settings.await_weights && acting.version.is_none() {
            // `vec_steps` stays put, so the next pass looks for weights again.
            std::thread::sleep(AWAIT_WEIGHTS_POLL);
            continue;
        }
        let random = acts_randomly(
            first_version,
            acting.version,
            report.env_steps,
            config.actor.warmup_steps,
        );
        if random {
            for a in actions.iter_mut() {
                *a = rng.next_f64() as f32 * 2.0 - 1.0;
            }
        } else {
            acting.actions(e, &mut rng, &mut actions)?;
            if actions.iter().any(|a| !a.is_finite()) {
                return Err(ActorError::NonFiniteAction {
                    actor: actor.0,
                    version: acting.version.unwrap_or(0),
                });
            }
        }
        let version = PolicyVersion(if random {
            0
        } else {
            acting.version.unwrap_or(0)
        });
        if config.env.reward_ramps() {
            envs.set_reward_at(version.0);
        }
        prev_obs.copy_from_slice(&envs.obs);
        for (p, env) in positions.iter_mut().zip(envs.envs()) {
            *p = env.position();
        }
        envs.step(&actions)?;
        vec_steps += 1;
        report.env_steps += e as u64;
        for i in 0..e {
            let o = envs.outcomes[i];
            let mut t = Transition {
                reward: o.reward,
                actor,
                env: alsac_common::wire::EnvId(i as u32),
                episode: positions[i].0,
                step: positions[i].1,
                terminal: u8::from(o.terminal),
                truncated: u8::from(o.truncated),
                cost: u8::from(o.collided),
                policy_version: version,
                ..Transition::default()
            };
            t.obs
                .copy_from_slice(&prev_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
            t.action
                .copy_from_slice(&actions[i * ACTION_DIM..(i + 1) * ACTION_DIM]);
            t.next_obs
                .copy_from_slice(&envs.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
            // A diverged simulation's step is abandoned, not learned from.
            if !o.diverged {
                batch.push(t);
            }
            let obs = &envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM];
            if let Some(summary) = envs.finished[i] {
                episodes.publish(summary, version)?;
                report.episodes += 1;
                acting.windows.restart(i, obs);
            } else {
                acting.windows.push(i, obs);
            }
        }
        if batch.len() >= batch_len {
            let gave_up = publish(&mut transitions, &batch, ledger.as_mut(), &mut report)?;
            batch.clear();
            // Stopping while the rate limiter holds the queue full: nothing more goes in.
            if gave_up {
                break;
            }
        }
        if last_log.elapsed() > Duration::from_secs(30) {
            eprintln!(
                "actor {}: {} env steps, {} episodes, policy {:?}",
                actor.0, report.env_steps, report.episodes, acting.version
            );
            last_log = Instant::now();
        }
    }
    if !batch.is_empty() {
        publish(&mut transitions, &batch, ledger.as_mut(), &mut report)?;
    }
    // Let the replay server take what was just sent before the publisher goes away.
    transitions.close(Duration::from_millis(500))?;
    report.policy_version = acting.version;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::acts_randomly;

    #[test]
    fn a_fresh_run_warms_up_and_a_resumed_one_acts_with_its_policy_at_once() {
        // No weights yet: random, fresh or resumed.
        assert!(acts_randomly(None, None, 10_000, 2_500));
        // A fresh run (the learner's first weights are version 0): random until the warm-up
        // is over, even once newer weights arrive.
        assert!(acts_randomly(Some(0), Some(0), 0, 2_500));
        assert!(acts_randomly(Some(0), Some(300), 2_499, 2_500));
        assert!(!acts_randomly(Some(0), Some(300), 2_500, 2_500));
        // A resumed run (first weights from a checkpoint): the policy from the first step.
        assert!(!acts_randomly(Some(50_000), Some(50_000), 0, 2_500));
    }
}
