//! `alsac bench learner`: the learner alone on synthetic batches (updates/s per encoder and
//! thread count, actor inference), in this process.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use alsac_common::config::{AlgorithmKind, EncoderKind, LearnerEngine, RunConfig};
use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};
use alsac_learner::algorithm::{Algorithm, TrainBatch};
use alsac_learner::build;
use alsac_learner::fused::FusedSac;
use anyhow::{Context, Result};
use serde::Serialize;

use super::LearnerBench;

/// The learner's update rate on synthetic batches of the config's shape, in this process.
pub fn learner(config: &RunConfig, seconds: f64) -> Result<LearnerBench> {
    if config.learner.algorithm == AlgorithmKind::Ppo {
        return crate::bench::ppo::ppo_learner(config, seconds);
    }
    let b = config.learner.batch_size as usize;
    let k = config.nets.history_len as usize;
    let fused = config.learner.algorithm == AlgorithmKind::Sac
        && config.learner.engine == LearnerEngine::Fused;
    let (mut algo, flops): (Box<dyn Algorithm>, Option<f64>) = if fused {
        let f = FusedSac::new(&config.learner, &config.nets, config.run.seed)?;
        let flops = f.flops().total();
        (Box::new(f), Some(flops))
    } else {
        (build(&config.learner, &config.nets, config.run.seed)?, None)
    };
    let mut rng = Rng::new(1);
    let mut u = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n)
            .map(|_| lo + (hi - lo) * rng.next_f64() as f32)
            .collect()
    };
    let states = u(b * (k + 1) * OBS_DIM, -1.0, 1.0);
    let mask = vec![1.0f32; b * (k + 1)];
    let actions = u(b * ACTION_DIM, -1.0, 1.0);
    let rewards = u(b, -2.0, 1.0);
    let terminals = vec![0.0f32; b];
    let weights = vec![1.0f32; b];
    let batch = TrainBatch {
        batch_size: b,
        history_len: k,
        states: &states,
        mask: &mask,
        actions: &actions,
        rewards: &rewards,
        terminals: &terminals,
        weights: &weights,
        cost: None,
    };
    for _ in 0..3 {
        algo.update(&batch)?;
    }
    let start = Instant::now();
    let mut windows = Vec::new();
    let (mut window_start, mut window_updates, mut total) = (Instant::now(), 0u64, 0u64);
    while start.elapsed().as_secs_f64() < seconds {
        algo.update(&batch)?;
        window_updates += 1;
        total += 1;
        let dt = window_start.elapsed().as_secs_f64();
        if dt >= 1.0 {
            windows.push(window_updates as f64 / dt);
            window_start = Instant::now();
            window_updates = 0;
        }
    }
    if windows.is_empty() {
        windows.push(total as f64 / start.elapsed().as_secs_f64().max(1e-9));
    }
    windows.sort_by(f64::total_cmp);
    let median = windows[windows.len() / 2];
    Ok(LearnerBench {
        algorithm: format!("{:?}/{:?}", config.learner.algorithm, config.nets.encoder)
            .to_lowercase(),
        batch_size: config.learner.batch_size,
        history_len: config.nets.history_len,
        threads: if fused {
            config.learner.threads.max(1) as usize
        } else {
            std::env::var("RAYON_NUM_THREADS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        },
        updates_per_sec: median,
        ms_per_update: 1000.0 / median,
        updates: total,
        engine: if fused { "fused" } else { "candle" }.into(),
        precision: if fused && alsac_learner::fused::bf16_products(config.learner.precision) {
            "bf16"
        } else {
            "fp32"
        }
        .into(),
        flops_per_update: flops,
        gflops: flops.map(|f| f * median / 1e9),
        env_steps_per_sec: None,
        minibatch_steps_per_sec: None,
    })
}

/// The encoders `alsac bench learner` sweeps, by their JSON names.
pub const ENCODERS: [(&str, EncoderKind); 3] = [
    ("mlp", EncoderKind::Mlp),
    ("lstm", EncoderKind::Lstm),
    ("attn-lstm", EncoderKind::AttnLstm),
];

/// What `alsac bench learner` reports without `--single`: SAC's update rate for every encoder
/// and thread count, and the actors' inference latency.
#[derive(Debug, Clone, Serialize)]
pub struct LearnerSuite {
    /// encoder -> threads -> updates/s.
    pub updates_per_sec: BTreeMap<String, BTreeMap<String, f64>>,
    /// encoder -> batch -> microseconds per exploratory action batch (the actor's policy).
    pub inference_us: BTreeMap<String, BTreeMap<String, f64>>,
    /// encoder -> FLOPs of one update.
    pub flops_per_update: BTreeMap<String, f64>,
    /// encoder -> threads -> achieved GFLOP/s.
    pub gflops: BTreeMap<String, BTreeMap<String, f64>>,
    /// The single measurements.
    pub runs: Vec<LearnerBench>,
}

/// Median microseconds of one exploratory action of the actor's policy for `batch` windows:
/// SAC's on the hand-written forward pass the actors run (`nets::infer`, each window slid by
/// one new state per action, as in an actor, so that its memo is measured as it is used),
/// TD3's and PPO's on candle.
pub fn inference(config: &RunConfig, batch: usize, seconds: f64) -> Result<f64> {
    use alsac_common::nets::candle::{Device, Tensor};
    let varmap = alsac_common::nets::candle_nn::VarMap::new();
    let policy = alsac_common::nets::ActingPolicy::new(
        config.learner.algorithm,
        config.learner.td3_exploration_noise,
        &config.nets,
        &varmap,
    )?;
    let mut fast = match config.learner.algorithm {
        AlgorithmKind::Sac => Some(alsac_common::nets::infer::FastActor::new(
            &config.nets,
            batch,
            &varmap,
        )?),
        _ => None,
    };
    let k = config.nets.history_len as usize;
    let mut rng = Rng::new(2);
    let mut window: Vec<f32> = (0..batch * k * OBS_DIM)
        .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        .collect();
    let mask = vec![1.0f32; batch * k];
    let noise = vec![0.0f32; batch * ACTION_DIM];
    let mut out = vec![0.0f32; batch * ACTION_DIM];
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 20 {
        for w in window.chunks_exact_mut(k * OBS_DIM) {
            w.copy_within(OBS_DIM.., 0);
            for v in &mut w[(k - 1) * OBS_DIM..] {
                *v = rng.next_f64() as f32 * 2.0 - 1.0;
            }
        }
        let t = Instant::now();
        if let Some(fast) = &mut fast {
            fast.explore(&window, &mask, &noise, &mut out)?;
        } else {
            let dev = Device::Cpu;
            let states = Tensor::from_slice(&window, (batch, k, OBS_DIM), &dev)?;
            let m = Tensor::from_slice(&mask, (batch, k), &dev)?;
            let z = Tensor::from_slice(&noise, (batch, ACTION_DIM), &dev)?;
            let a = policy.explore(&states, &m, &z)?;
            let _ = a.to_vec2::<f32>()?;
        }
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// SAC with every encoder at the config's batch and K, with each thread count, and the actor's
/// inference latency at batch 1 and 8.
pub fn learner_suite(config: &RunConfig, seconds: f64, threads: &[usize]) -> Result<LearnerSuite> {
    let mut suite = LearnerSuite {
        updates_per_sec: BTreeMap::new(),
        inference_us: BTreeMap::new(),
        flops_per_update: BTreeMap::new(),
        gflops: BTreeMap::new(),
        runs: Vec::new(),
    };
    if config.learner.engine == LearnerEngine::Fused {
        // The fused engine's threads come from rayon's global pool: build it for the sweep's
        // largest thread count before anything else does. Then candle runs on one thread, as
        // in an actor (the launcher gives actors RAYON_NUM_THREADS=1): the inference measured
        // here, and the fused engine's candle side. Without this, inference at batch 1 ran
        // 4 to 6 times slower on candle's two threads than in an actor.
        let pool = threads.iter().copied().max().unwrap_or(1).max(1);
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(pool)
            .build_global()
        {
            eprintln!(
                "bench learner: rayon's pool was already built ({e}); thread counts may be off"
            );
        }
        std::env::set_var("RAYON_NUM_THREADS", "1");
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    for (name, encoder) in ENCODERS {
        let mut c = config.clone();
        c.learner.algorithm = AlgorithmKind::Sac;
        c.nets.encoder = encoder;
        for &t in threads {
            c.learner.threads = t as u32;
            let r = learner(&c, seconds)?;
            eprintln!(
                "{name}, {t} thread(s): {:.2} updates/s ({:.1} ms){}",
                r.updates_per_sec,
                r.ms_per_update,
                r.gflops
                    .map(|g| format!(", {g:.1} GFLOP/s"))
                    .unwrap_or_default()
            );
            suite
                .updates_per_sec
                .entry(name.into())
                .or_default()
                .insert(t.to_string(), r.updates_per_sec);
            if let (Some(f), Some(g)) = (r.flops_per_update, r.gflops) {
                suite.flops_per_update.insert(name.into(), f);
                suite
                    .gflops
                    .entry(name.into())
                    .or_default()
                    .insert(t.to_string(), g);
            }
            suite.runs.push(r);
        }
        for batch in [1usize, 8] {
            let us = inference(&c, batch, seconds.min(2.0))?;
            suite
                .inference_us
                .entry(name.into())
                .or_default()
                .insert(batch.to_string(), us);
        }
    }
    Ok(suite)
}

/// Prints the suite's table and writes its JSON.
pub fn report_suite(s: &LearnerSuite, json: Option<&PathBuf>) -> Result<()> {
    println!(
        "{:<10} {:>9} {:>8} {:>14} {:>10} {:>12} {:>14} {:>14}",
        "encoder",
        "precision",
        "threads",
        "updates/s",
        "ms",
        "GFLOP/s",
        "infer b=1 us",
        "infer b=8 us"
    );
    for r in &s.runs {
        let enc = ENCODERS
            .iter()
            .find(|(_, e)| r.algorithm.rsplit('/').next() == Some(&format!("{e:?}").to_lowercase()))
            .map_or("?", |(n, _)| *n);
        let inf = |b: &str| s.inference_us.get(enc).and_then(|m| m.get(b)).copied();
        println!(
            "{:<10} {:>9} {:>8} {:>14.2} {:>10.1} {:>12} {:>14.0} {:>14.0}",
            enc,
            r.precision,
            r.threads,
            r.updates_per_sec,
            r.ms_per_update,
            r.gflops.map_or("-".into(), |g| format!("{g:.1}")),
            inf("1").unwrap_or(f64::NAN),
            inf("8").unwrap_or(f64::NAN),
        );
    }
    for (enc, f) in &s.flops_per_update {
        println!("{enc}: {:.2} GFLOP per update", f / 1e9);
    }
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_string_pretty(s)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
