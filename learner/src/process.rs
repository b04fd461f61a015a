//! The learner process's loop: resume from the newest checkpoint, pull batches from the replay
//! server, update, send new priorities, broadcast weights every `publish_every_updates`
//! (version = update count), write metrics, checkpoint every `checkpoint_every_updates` or
//! `checkpoint_every_secs` and when stopped. With `[learner.lagrangian]` it also reads the
//! actors' episode summaries, steps the multiplier on their cost rate (`lagrange`) and
//! charges every sampled reward `multiplier x cost` before the update, or with
//! `learner.cost_critic` hands SAC the costs and the multiplier for its cost critic. Its errors are
//! `error::LearnerError`, its metrics file `metrics`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use alsac_common::config::{RunConfig, SamplerKind};
use alsac_common::nets::{config_hash, export_safetensors};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::{Transport, TransportError};
use alsac_common::wire::{
    BatchLayout, EpisodeSummary, LearnerStats, OwnedBatch, PolicyVersion, PriorityUpdate,
    SampleStatus, SampledBatch, SenderId, ACTION_DIM, OBS_DIM,
};
use alsac_common::{RunId, Shutdown};

use crate::algorithm::{Algorithm, CostTerm, TrainBatch};
use crate::build;
use crate::checkpoint;
use crate::error::LearnerError;
use crate::lagrange::Lagrange;
use crate::metrics::Metrics;

/// Added to |TD error| so that no item's priority is ever 0.
pub const PRIORITY_EPSILON: f32 = 1e-3;

/// How often the learner connects weights subscribers that joined late (and hands them the
/// stored newest weights), waits for the replay included.
const CONNECT_EVERY: Duration = Duration::from_millis(100);

/// What the learner needs to run.
#[derive(Debug, Clone)]
pub struct LearnerSettings {
    /// The run whose services to use.
    pub run: RunId,
    /// The run's config.
    pub config: RunConfig,
    /// `<run dir>/checkpoints`.
    pub checkpoint_dir: PathBuf,
    /// `<run dir>/metrics/learner.csv` (appended to on resume).
    pub metrics_path: PathBuf,
    /// Stop after this many updates in total (None: until shut down).
    pub max_updates: Option<u64>,
}

/// What the learner did, returned when it stops.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LearnerReport {
    /// Updates in total (the checkpoint's included).
    pub updates: u64,
    /// Updates done by this process.
    pub updates_here: u64,
    /// Transitions sampled by this process.
    pub sampled_here: u64,
    /// The checkpoint resumed from.
    pub resumed_from: Option<PathBuf>,
    /// The checkpoint written at the end.
    pub final_checkpoint: Option<PathBuf>,
    /// The last weights version broadcast.
    pub published_version: u64,
}

/// What [`prepare`] gives: the algorithm (restored when a checkpoint was found), that
/// checkpoint, and a warning for each newer damaged checkpoint that was skipped.
pub type Prepared = (
    Box<dyn Algorithm>,
    Option<checkpoint::Checkpoint>,
    Vec<String>,
);

/// The networks, the checkpoint resumed (if any) and the warnings about skipped checkpoints:
/// what the launcher checks before it starts anything.
pub fn prepare(config: &RunConfig, checkpoint_dir: &Path) -> Result<Prepared, LearnerError> {
    let mut algorithm = build(&config.learner, &config.nets, config.run.seed)?;
    let (newest, mut warnings) = checkpoint::newest(checkpoint_dir)?;
    if let Some(c) = &newest {
        algorithm
            .restore(&c.state)
            .map_err(|source| LearnerError::Restore {
                path: c.path.clone(),
                source,
            })?;
        if config.learner.actor_average.is_none()
            && c.state.groups.contains_key(crate::average::GROUP)
        {
            warnings.push(format!(
                "{}: the checkpoint's averaged actor is dropped: the config has no \
                 [learner.actor_average] (the online actor is the run's policy from now on)",
                c.path.display()
            ));
        }
    }
    Ok((algorithm, newest, warnings))
}

/// Copies a sampled batch out of shared memory (168 kB at the paper's sizes) into `local`, so
/// that the response can be released and the next request sent before the update runs; each
/// reward charged `multiplier x cost` (0 without a constraint), then multiplied by
/// `reward_scale`.
fn copy_scaled(local: &mut OwnedBatch, b: &SampledBatch<'_>, reward_scale: f32, multiplier: f32) {
    local.copy_from(b);
    if multiplier != 0.0 {
        for (r, c) in local.rewards.iter_mut().zip(&local.costs) {
            *r -= multiplier * c;
        }
    }
    if reward_scale != 1.0 {
        for r in &mut local.rewards {
            *r *= reward_scale;
        }
    }
}

/// Trains SAC or TD3 until `shutdown` is triggered (or `max_updates`), then writes a final
/// checkpoint (PPO's loop is `ppo_process::run`; `cli::run` picks).
pub fn run(settings: LearnerSettings, shutdown: Shutdown) -> Result<LearnerReport, LearnerError> {
    let config = &settings.config;
    let learner = &config.learner;
    let nets_hash = config_hash(&config.nets);
    let (mut algorithm, resumed, warnings) = prepare(config, &settings.checkpoint_dir)?;
    for w in &warnings {
        eprintln!("learner: warning: {w}");
    }
    if learner.engine == alsac_common::config::LearnerEngine::Fused
        && learner.algorithm == alsac_common::config::AlgorithmKind::Sac
    {
        eprintln!(
            "learner: {}",
            crate::fused::precision_line(learner.precision)
        );
    }
    let mut counters: BTreeMap<String, u64> = resumed
        .as_ref()
        .map(|c| c.manifest.counters.clone())
        .unwrap_or_default();
    let mut lagrange = learner
        .lagrangian
        .as_ref()
        .map(|cfg| Lagrange::resume(cfg, resumed.as_ref().map(|c| &c.state)))
        .transpose()?;
    let resumed_from = resumed.as_ref().map(|c| c.path.clone());
    if let Some(c) = &resumed {
        eprintln!(
            "learner: resumed from {} at update {}",
            c.path.display(),
            algorithm.updates()
        );
    }
    if let Some(l) = &lagrange {
        eprintln!(
            "learner: collision constraint at most {} of steps, multiplier {} (stepped every {} \
             env steps of finished episodes), charged {}",
            l.limit(),
            l.multiplier(),
            crate::lagrange::LAGRANGE_WINDOW_STEPS,
            if config.learner.cost_critic {
                "to the actor on a critic of the cost (learner.cost_critic)"
            } else {
                "to the sampled rewards (RCPO)"
            }
        );
    }
    drop(resumed);

    let topology = Topology::new(config);
    let transport = Transport::connect(
        &settings.run,
        topology,
        Duration::from_secs(config.transport.send_timeout_secs),
        "learner",
    )?;
    let mut client = transport.sample_client(SenderId::LEARNER)?;
    let mut weights = transport.weights_publisher()?;
    let mut priorities = if config.replay.sampler == SamplerKind::Prioritized {
        Some(transport.priorities_publisher()?)
    } else {
        None
    };
    let mut stats_out = transport.learner_stats_publisher()?;
    let mut metrics = Metrics::open(&settings.metrics_path)?;
    // The constraint's measurement: the actors' finished episodes (only read with one).
    let mut episodes_in = match lagrange {
        Some(_) => Some(transport.episodes_subscriber()?),
        None => None,
    };
    let mut last_cost_rate: Option<f64> = None;

    let publish = |algorithm: &dyn Algorithm,
                   weights: &mut alsac_common::transport::WeightsPublisher|
     -> Result<u64, LearnerError> {
        let bytes = export_safetensors(algorithm.policy_vars())?;
        let version = algorithm.updates();
        weights.publish(PolicyVersion(version), nets_hash, &bytes)?;
        Ok(version)
    };
    let mut published_version = publish(algorithm.as_ref(), &mut weights)?;

    let started = Instant::now();
    let trained_before = counters.get("train_secs").copied().unwrap_or(0);
    let sampled_before = counters.get("sampled_transitions").copied().unwrap_or(0);
    let mut last_checkpoint = Instant::now();
    let mut last_checkpoint_updates = algorithm.updates();
    let mut window_start = (Instant::now(), algorithm.updates());
    let mut updates_per_sec = 0.0f64;
    let mut updates_here = 0u64;
    let mut sampled_here = 0u64;
    let mut waiting_since: Option<Instant> = None;
    let mut connected_at = Instant::now();
    let k = config.nets.history_len;
    let b = learner.batch_size;
    let mut prio_buf = Vec::with_capacity(b as usize);

    let save = |algorithm: &dyn Algorithm,
                lagrange: Option<&Lagrange>,
                counters: &mut BTreeMap<String, u64>,
                sampled_here: u64|
     -> Result<PathBuf, LearnerError> {
        counters.insert(
            "train_secs".into(),
            trained_before + started.elapsed().as_secs(),
        );
        counters.insert("sampled_transitions".into(), sampled_before + sampled_here);
        let mut state = algorithm.state()?;
        if let Some(l) = lagrange {
            l.save_into(&mut state)?;
        }
        Ok(checkpoint::save(
            &settings.checkpoint_dir,
            &state,
            nets_hash,
            counters,
            learner.keep_checkpoints as usize,
        )?)
    };

    // The request for the next batch goes out before an update starts, so that the replay
    // server draws it while the learner computes: the sample round trip leaves the critical
    // path. (Priorities of a batch therefore reach the sampler one batch later.)
    let mut pending: Option<alsac_common::transport::PendingSample> = None;
    let mut local = OwnedBatch::zeroed(BatchLayout {
        batch_size: 0,
        history_len: k as usize,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    });
    while !shutdown.is_triggered() && settings.max_updates.is_none_or(|m| algorithm.updates() < m) {
        // Actors that joined since the last look get the newest weights (the service keeps one
        // sample of history) now, not at the next publication, which is 100 updates away (a
        // minute and more for AL-SAC) or, while the replay warms up, not at all: the
        // launcher's actors take no step before their first weights.
        if connected_at.elapsed() >= CONNECT_EVERY {
            weights.update_connections()?;
            connected_at = Instant::now();
        }
        // Drained on every pass, waits included: the actors' episodes block when a subscriber's
        // buffer is full, and during the warm-up the replay answers nothing for a while.
        // Episodes of policy version 0 (the random warm-up, and the untrained policy until the
        // first publication) are not the policy's and do not move the multiplier.
        if let (Some(l), Some(sub)) = (lagrange.as_mut(), episodes_in.as_mut()) {
            sub.drain(usize::MAX, |h, e: &EpisodeSummary| {
                if h.policy_version.0 == 0 {
                    return;
                }
                if let Some(rate) = l.observe_episode(e.collision_steps, e.length_steps) {
                    last_cost_rate = Some(rate);
                }
            })?;
        }
        let beta = config.replay.importance_beta(algorithm.updates());
        let policy = PolicyVersion(algorithm.updates());
        let (max_wait, timeout) = (Duration::from_millis(100), Duration::from_millis(500));
        let answer = match pending.take() {
            Some(p) => match client.wait(&p, Instant::now(), timeout) {
                Ok(Some(r)) => Ok(r),
                Ok(None) => client.sample(b, beta, max_wait, policy, timeout),
                Err(e) => Err(e),
            },
            None => client.sample(b, beta, max_wait, policy, timeout),
        };
        let response = match answer {
            Ok(r) => r,
            Err(TransportError::Timeout { .. }) => {
                if waiting_since.is_none() {
                    eprintln!("learner: waiting for the replay server");
                    waiting_since = Some(Instant::now());
                }
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        match response.status() {
            SampleStatus::Ok => {}
            SampleStatus::NotReady | SampleStatus::RateLimited => {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            other => {
                eprintln!("learner: warning: the replay server answered {other:?}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        }
        waiting_since = None;
        let batch = response.batch()?;
        if batch.layout.history_len != k as usize {
            return Err(LearnerError::BatchShape {
                expected: k,
                found: batch.layout.history_len as u32,
            });
        }
        let multiplier = lagrange.as_ref().map_or(0.0, |l| l.multiplier() as f32);
        let reward_scale = config.learner.reward_scale as f32;
        // With a cost critic the rewards stay the environment's and the actor is charged the
        // multiplier (in the critics' units) on Q_c; without one (RCPO) the rewards are.
        let cost_critic = config.learner.cost_critic;
        let charged = if cost_critic { 0.0 } else { multiplier };
        copy_scaled(&mut local, &batch, reward_scale, charged);
        drop(response);
        pending = Some(client.request(b, beta, max_wait, PolicyVersion(algorithm.updates()))?);
        let view = local.view();
        let mut train = TrainBatch::of(&view);
        if cost_critic {
            train.cost = Some(CostTerm {
                costs: view.costs,
                multiplier: multiplier * reward_scale,
            });
        }
        let stats = algorithm.update(&train)?;
        sampled_here += train.batch_size as u64;
        updates_here += 1;
        if let Some(p) = priorities.as_mut() {
            prio_buf.clear();
            prio_buf.extend(
                local
                    .keys
                    .iter()
                    .zip(algorithm.priorities())
                    .map(|(key, td)| PriorityUpdate {
                        key: *key,
                        priority: td + PRIORITY_EPSILON,
                        reserved: 0,
                    }),
            );
            p.publish(&prio_buf, PolicyVersion(algorithm.updates()))?;
        }
        let updates = algorithm.updates();

        let publish_due = updates.is_multiple_of(learner.publish_every_updates.max(1));
        if publish_due {
            published_version = publish(algorithm.as_ref(), &mut weights)?;
        }
        // Metrics and stats at every publication, and at least once a second for slow learners.
        if publish_due || window_start.0.elapsed() >= Duration::from_secs(1) {
            let dt = window_start.0.elapsed().as_secs_f64();
            if dt > 0.0 {
                updates_per_sec = (updates - window_start.1) as f64 / dt;
            }
            window_start = (Instant::now(), updates);
            let sampled_total = sampled_before + sampled_here;
            metrics.row(
                updates,
                started.elapsed().as_secs_f64(),
                &stats,
                updates_per_sec,
                sampled_total,
                lagrange.as_ref().map(|l| (last_cost_rate, l.multiplier())),
            )?;
            stats_out.update_connections()?;
            stats_out.publish(
                LearnerStats {
                    updates,
                    updates_per_sec: updates_per_sec as f32,
                    critic_loss: stats.critic_loss,
                    actor_loss: stats.actor_loss,
                    alpha: stats.alpha,
                    entropy: stats.entropy,
                    mean_q: stats.mean_q,
                },
                PolicyVersion(updates),
            )?;
        }
        let due_updates =
            updates - last_checkpoint_updates >= learner.checkpoint_every_updates.max(1);
        let due_time =
            last_checkpoint.elapsed() >= Duration::from_secs(learner.checkpoint_every_secs.max(1));
        if due_updates || due_time {
            save(
                algorithm.as_ref(),
                lagrange.as_ref(),
                &mut counters,
                sampled_here,
            )?;
            last_checkpoint = Instant::now();
            last_checkpoint_updates = updates;
        }
    }
    let final_checkpoint = Some(save(
        algorithm.as_ref(),
        lagrange.as_ref(),
        &mut counters,
        sampled_here,
    )?);
    if algorithm.updates() != published_version {
        published_version = publish(algorithm.as_ref(), &mut weights)?;
    }
    Ok(LearnerReport {
        updates: algorithm.updates(),
        updates_here,
        sampled_here,
        resumed_from,
        final_checkpoint,
        published_version,
    })
}

#[cfg(test)]
mod tests {
    use super::copy_scaled;
    use alsac_common::wire::{BatchLayout, OwnedBatch, SampledBatch};

    #[test]
    fn the_reward_scale_multiplies_only_the_rewards_and_the_multiplier_charges_costs() {
        let states = [0.5f32; 2 * 2 * 3];
        let mask = [1.0f32; 4];
        let actions = [0.25f32; 4];
        let rewards = [-300.0f32, 15.0];
        let ones = [1.0f32; 2];
        let zeros = [0.0f32; 2];
        let batch = SampledBatch {
            layout: BatchLayout {
                batch_size: 2,
                history_len: 1,
                obs_dim: 3,
                action_dim: 2,
            },
            keys: &[7, 9],
            states: &states,
            mask: &mask,
            actions: &actions,
            rewards: &rewards,
            terminals: &zeros,
            truncations: &zeros,
            costs: &[0.0, 1.0],
            weights: &ones,
        };
        let mut local = OwnedBatch::zeroed(batch.layout);
        copy_scaled(&mut local, &batch, 0.5, 0.0);
        assert_eq!(local.rewards, vec![-150.0, 7.5]);
        assert_eq!(local.states, states.to_vec());
        assert_eq!(local.actions, actions.to_vec());
        assert_eq!(local.weights, ones.to_vec());
        copy_scaled(&mut local, &batch, 1.0, 0.0);
        assert_eq!(local.rewards, rewards.to_vec());
        // The constraint charges the colliding item only, before the scale.
        copy_scaled(&mut local, &batch, 0.5, 3.0);
        assert_eq!(local.rewards, vec![-150.0, 6.0]);
        assert_eq!(local.costs, vec![0.0, 1.0]);
    }
}
