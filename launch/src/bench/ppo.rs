//! `alsac bench learner --algo ppo`: PPO's learner alone on a synthetic rollout of the
//! config's shape (segments of `ppo.segment_steps` for one env of every actor), in this
//! process: iterations per second (each `ppo.epochs` passes of minibatches, never stopped by
//! the KL bound here: the rollout's log-probabilities are the policy's own) and the env steps
//! per second the learner can consume.

use std::time::Instant;

use alsac_common::config::RunConfig;
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::ppo::Ppo;
use alsac_learner::rollout_queue::Rollout;
use anyhow::Result;

use crate::bench::LearnerBench;

/// A rollout of `n` segments of `t` steps with windows of `k`, random states, actions drawn by
/// `ppo` itself (so its log-probabilities and values are the collecting policy's), episodes of
/// 100 steps cut by the time limit.
fn synthetic_rollout(ppo: &mut Ppo, n: usize, t: usize, k: usize) -> Result<Rollout> {
    let mut rng = Rng::new(3);
    let rows = n * t;
    let states: Vec<f32> = (0..rows * k * OBS_DIM)
        .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        .collect();
    let mask = vec![1.0f32; rows * k];
    let dev = Device::Cpu;
    let s = Tensor::from_slice(&states, (rows, k, OBS_DIM), &dev)?;
    let m = Tensor::from_slice(&mask, (rows, k), &dev)?;
    let acted = ppo.explore(&s, &m)?;
    let truncated: Vec<f32> = (0..rows)
        .map(|i| f32::from(u8::from(i % t % 100 == 99)))
        .collect();
    Ok(Rollout {
        segments: n,
        steps: t,
        history_len: k,
        rewards: (0..rows)
            .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            .collect(),
        terminals: vec![0.0; rows],
        // A collision on about one step in four, as a tracking policy has.
        costs: (0..rows)
            .map(|_| f32::from(u8::from(rng.next_f64() < 0.25)))
            .collect(),
        next_values: acted.values.clone(),
        bootstrap: (0..n).map(|_| 0.0).collect(),
        versions: vec![0; n],
        states,
        mask,
        actions: acted.actions,
        log_probs: acted.log_probs,
        values: acted.values,
        truncated,
    })
}

/// PPO's iteration rate on a synthetic rollout of the config's shape.
pub fn ppo_learner(config: &RunConfig, seconds: f64) -> Result<LearnerBench> {
    let k = config.nets.history_len as usize;
    let t = config.ppo.segment_steps as usize;
    let n = config
        .ppo
        .segments(config.run.actors, config.actor.envs_per_actor) as usize;
    let mut ppo = Ppo::new(
        &alsac_common::config::PpoConfig {
            target_kl: None,
            ..config.ppo.clone()
        },
        &config.nets,
        config.run.seed,
    )?;
    let rollout = synthetic_rollout(&mut ppo, n, t, k)?;
    ppo.update(&rollout.batch())?;
    let start = Instant::now();
    let mut times = Vec::new();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 3 {
        let t0 = Instant::now();
        ppo.update(&rollout.batch())?;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let iterations_per_sec = 1.0 / median;
    let steps = (n * t) as f64;
    let minibatches = steps
        .div_euclid(f64::from(config.ppo.minibatch_size.max(1)))
        .max(1.0)
        * f64::from(config.ppo.epochs);
    Ok(LearnerBench {
        algorithm: format!("ppo/{:?}", config.nets.encoder).to_lowercase(),
        batch_size: config.ppo.minibatch_size,
        history_len: config.nets.history_len,
        threads: std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        updates_per_sec: iterations_per_sec,
        ms_per_update: 1000.0 * median,
        updates: times.len() as u64,
        engine: "candle".into(),
        precision: "fp32".into(),
        flops_per_update: None,
        gflops: None,
        env_steps_per_sec: Some(steps * iterations_per_sec),
        minibatch_steps_per_sec: Some(minibatches * iterations_per_sec),
    })
}
