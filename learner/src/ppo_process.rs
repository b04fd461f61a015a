//! The learner's loop for PPO (`learner.algorithm = "ppo"`): resume from the newest
//! checkpoint, broadcast the weights (policy and value; version = iterations done), take the
//! actors' rollout segments into the [`RolloutQueue`], and once an iteration's worth has
//! arrived run the update on it, then broadcast again. There is no replay server and no rate
//! limiter: the actors wait on a full `rollouts` queue, so the learner's epochs set the pace.
//! Metrics go to `learner.csv` (PPO's own columns), checkpoints by count, time and at the stop,
//! with the queue's counters in the manifest.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::nets::{config_hash, export_safetensors};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{LearnerStats, PolicyVersion, RolloutHeader};
use alsac_common::Shutdown;

use crate::checkpoint;
use crate::error::LearnerError;
use crate::ppo::{Ppo, PpoStats};
use crate::process::{LearnerReport, LearnerSettings};
use crate::rollout_queue::{Offer, QueueCounters, Rollout, RolloutQueue};

/// Columns of PPO's `learner.csv`.
pub const PPO_METRICS_HEADER: &str = "updates,wall_secs,policy_loss,value_loss,entropy,approx_kl,clip_fraction,explained_variance,epochs,kl_stopped,updates_per_sec,env_steps,segments_used,segments_stale,segments_rejected,lag_kl,cost_rate,multiplier";

/// PPO's learner, restored from the newest checkpoint when there is one, that checkpoint, and
/// a warning for each newer damaged checkpoint that was skipped.
pub fn prepare(
    config: &RunConfig,
    checkpoint_dir: &Path,
) -> Result<(Ppo, Option<checkpoint::Checkpoint>, Vec<String>), LearnerError> {
    let mut ppo = Ppo::new(&config.ppo, &config.nets, config.run.seed)
        .map_err(crate::algorithm::AlgorithmError::from)?;
    let (newest, warnings) = checkpoint::newest(checkpoint_dir)?;
    if let Some(c) = &newest {
        ppo.restore(&c.state)
            .map_err(|source| LearnerError::Restore {
                path: c.path.clone(),
                source,
            })?;
    }
    Ok((ppo, newest, warnings))
}

const COUNTERS: [&str; 4] = [
    "segments_received",
    "segments_used",
    "segments_stale",
    "segments_rejected",
];

fn counters_of(c: &QueueCounters) -> [u64; 4] {
    [c.received, c.used, c.stale, c.rejected]
}

/// Trains until `shutdown` (or `max_updates` iterations), then writes a final checkpoint.
pub fn run(settings: LearnerSettings, shutdown: Shutdown) -> Result<LearnerReport, LearnerError> {
    let config = &settings.config;
    let learner = &config.learner;
    let nets_hash = config_hash(&config.nets);
    let (mut ppo, resumed, warnings) = prepare(config, &settings.checkpoint_dir)?;
    for w in &warnings {
        eprintln!("learner: warning: {w}");
    }
    let mut counters: BTreeMap<String, u64> = resumed
        .as_ref()
        .map(|c| c.manifest.counters.clone())
        .unwrap_or_default();
    let resumed_from = resumed.as_ref().map(|c| c.path.clone());
    if let Some(c) = &resumed {
        eprintln!(
            "learner: PPO resumed from {} at iteration {}",
            c.path.display(),
            ppo.iterations()
        );
    }
    drop(resumed);
    let get = |k: &str| counters.get(k).copied().unwrap_or(0);
    let start_counts = QueueCounters {
        received: get(COUNTERS[0]),
        used: get(COUNTERS[1]),
        stale: get(COUNTERS[2]),
        rejected: get(COUNTERS[3]),
    };
    let steps = config.ppo.segment_steps as usize;
    let k = config.nets.history_len as usize;
    // Remote actors (`[remote]`, through the bridge) count as local ones: with PPO every remote
    // slot is expected to be filled.
    let n = config.ppo.segments(
        config.run.actors + config.remote.actors,
        config.actor.envs_per_actor,
    ) as usize;
    let mut queue = RolloutQueue::new(steps, k, config.ppo.max_policy_lag, start_counts);

    let transport = Transport::connect(
        &settings.run,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "learner",
    )?;
    let mut rollouts = transport.rollouts_subscriber()?;
    let mut weights = transport.weights_publisher()?;
    let mut stats_out = transport.learner_stats_publisher()?;
    let mut metrics = PpoMetrics::open(&settings.metrics_path)?;

    let publish = |ppo: &Ppo,
                   weights: &mut alsac_common::transport::WeightsPublisher|
     -> Result<u64, LearnerError> {
        let bytes = export_safetensors(ppo.vars())?;
        weights.publish(PolicyVersion(ppo.iterations()), nets_hash, &bytes)?;
        Ok(ppo.iterations())
    };
    let mut published_version = publish(&ppo, &mut weights)?;

    let started = Instant::now();
    let trained_before = get("train_secs");
    let steps_before = get("sampled_transitions");
    let mut steps_here = 0u64;
    let mut iterations_here = 0u64;
    let mut last_iteration_end = Instant::now();
    let mut last_checkpoint = (Instant::now(), ppo.iterations());
    let mut rollout = Rollout::default();
    let mut last_rejection_note = Instant::now() - Duration::from_secs(60);

    let save = |ppo: &Ppo,
                counters: &mut BTreeMap<String, u64>,
                queue: &QueueCounters,
                steps_here: u64|
     -> Result<PathBuf, LearnerError> {
        counters.insert(
            "train_secs".into(),
            trained_before + started.elapsed().as_secs(),
        );
        counters.insert("sampled_transitions".into(), steps_before + steps_here);
        for (name, v) in COUNTERS.iter().zip(counters_of(queue)) {
            counters.insert((*name).into(), v);
        }
        Ok(checkpoint::save(
            &settings.checkpoint_dir,
            &ppo.state()?,
            nets_hash,
            counters,
            learner.keep_checkpoints as usize,
        )?)
    };

    while !shutdown.is_triggered() && settings.max_updates.is_none_or(|m| ppo.iterations() < m) {
        let version = ppo.iterations();
        let mut rejected: Option<String> = None;
        rollouts.drain(usize::MAX, |h: &RolloutHeader, floats: &[f32]| {
            if let Offer::Rejected(e) = queue.offer(h, floats, version) {
                rejected = Some(format!(
                    "{} from actor {}: {e}",
                    "rollout segment", h.actor.0
                ));
            }
        })?;
        if let Some(r) = rejected {
            if last_rejection_note.elapsed() >= Duration::from_secs(10) {
                eprintln!("learner: warning: rejected a {r}");
                last_rejection_note = Instant::now();
            }
        }
        if !queue.take(n, &mut rollout) {
            if rollouts.publishers() == 0 {
                std::thread::sleep(Duration::from_millis(20));
            } else {
                std::thread::sleep(Duration::from_millis(1));
            }
            weights.update_connections()?;
            continue;
        }
        let stats = ppo.update(&rollout.batch())?;
        // The pace: wall time since the last iteration ended, waiting for data included.
        let secs = last_iteration_end.elapsed().as_secs_f64();
        last_iteration_end = Instant::now();
        iterations_here += 1;
        steps_here += (rollout.segments * rollout.steps) as u64;
        queue.drop_stale(ppo.iterations());
        published_version = publish(&ppo, &mut weights)?;
        let ups = if secs > 0.0 { 1.0 / secs } else { 0.0 };
        metrics.row(
            ppo.iterations(),
            started.elapsed().as_secs_f64(),
            &stats,
            ups,
            steps_before + steps_here,
            &queue.counters,
        )?;
        weights.update_connections()?;
        stats_out.update_connections()?;
        stats_out.publish(
            LearnerStats {
                updates: ppo.iterations(),
                updates_per_sec: ups as f32,
                critic_loss: stats.value_loss,
                actor_loss: stats.policy_loss,
                alpha: 0.0,
                entropy: stats.entropy,
                mean_q: stats.explained_variance,
            },
            PolicyVersion(ppo.iterations()),
        )?;
        let due_updates =
            ppo.iterations() - last_checkpoint.1 >= learner.checkpoint_every_updates.max(1);
        let due_time = last_checkpoint.0.elapsed()
            >= Duration::from_secs(learner.checkpoint_every_secs.max(1));
        if due_updates || due_time {
            save(&ppo, &mut counters, &queue.counters, steps_here)?;
            last_checkpoint = (Instant::now(), ppo.iterations());
        }
    }
    let final_checkpoint = Some(save(&ppo, &mut counters, &queue.counters, steps_here)?);
    if ppo.iterations() != published_version {
        published_version = publish(&ppo, &mut weights)?;
    }
    eprintln!(
        "learner: PPO stopped at iteration {}: segments received {}, used {}, stale {}, rejected {}, waiting {}",
        ppo.iterations(),
        queue.counters.received,
        queue.counters.used,
        queue.counters.stale,
        queue.counters.rejected,
        queue.len()
    );
    Ok(LearnerReport {
        updates: ppo.iterations(),
        updates_here: iterations_here,
        sampled_here: steps_here,
        resumed_from,
        final_checkpoint,
        published_version,
    })
}

struct PpoMetrics {
    path: PathBuf,
    file: fs::File,
}

impl PpoMetrics {
    fn open(path: &Path) -> Result<Self, LearnerError> {
        Ok(Self {
            path: path.to_path_buf(),
            file: crate::metrics::open_csv(path, PPO_METRICS_HEADER)?,
        })
    }

    fn row(
        &mut self,
        updates: u64,
        wall: f64,
        s: &PpoStats,
        ups: f64,
        env_steps: u64,
        q: &QueueCounters,
    ) -> Result<(), LearnerError> {
        writeln!(
            self.file,
            "{updates},{wall:.3},{},{},{},{},{},{},{},{},{ups:.3},{env_steps},{},{},{},{},{},{}",
            s.policy_loss,
            s.value_loss,
            s.entropy,
            s.approx_kl,
            s.clip_fraction,
            s.explained_variance,
            s.epochs,
            u8::from(s.kl_stopped),
            q.used,
            q.stale,
            q.rejected,
            s.lag_kl,
            s.cost_rate,
            s.multiplier
        )
        .and_then(|_| self.file.flush())
        .map_err(|source| LearnerError::Metrics {
            path: self.path.clone(),
            source,
        })
    }
}
