//! `alsac bench learner` (the learner alone on synthetic batches) and `alsac bench system`
//! (collection alone, then the full system), as real processes on this machine.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use std::collections::BTreeMap;

use alsac_common::config::{AlgorithmKind, EncoderKind, LearnerEngine, RunConfig};
use alsac_common::rng::Rng;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};
use alsac_learner::algorithm::{build, Algorithm, TrainBatch};
use alsac_learner::fused::FusedSac;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::train::spawn_child;

/// What `alsac bench learner` measures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LearnerBench {
    /// `sac` or `td3` and the encoder.
    pub algorithm: String,
    /// Batch size.
    pub batch_size: u32,
    /// History length K.
    pub history_len: u32,
    /// Compute threads (RAYON_NUM_THREADS).
    pub threads: usize,
    /// Updates per second (median of 1-second windows).
    pub updates_per_sec: f64,
    /// Milliseconds per update (from the median).
    pub ms_per_update: f64,
    /// Updates timed.
    pub updates: u64,
    /// `fused` or `candle`.
    pub engine: String,
    /// FLOPs of one update (matrix products; the fused engine counts them).
    pub flops_per_update: Option<f64>,
    /// Achieved GFLOP/s of the matrix work.
    pub gflops: Option<f64>,
}

/// The learner's update rate on synthetic batches of the config's shape, in this process.
pub fn learner(config: &RunConfig, seconds: f64) -> Result<LearnerBench> {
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
        flops_per_update: flops,
        gflops: flops.map(|f| f * median / 1e9),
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

/// Median microseconds of one exploratory action of the actor's policy for `batch` windows.
pub fn inference(config: &RunConfig, batch: usize, seconds: f64) -> Result<f64> {
    use alsac_common::nets::candle::{Device, Tensor};
    let varmap = alsac_common::nets::candle_nn::VarMap::new();
    let policy = alsac_common::nets::ActingPolicy::new(
        config.learner.algorithm,
        config.learner.td3_exploration_noise,
        &config.nets,
        &varmap,
    )?;
    let k = config.nets.history_len as usize;
    let mut rng = Rng::new(2);
    let states: Vec<f32> = (0..batch * k * OBS_DIM)
        .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        .collect();
    let states = Tensor::from_slice(&states, (batch, k, OBS_DIM), &Device::Cpu)?;
    let mask = Tensor::ones(
        (batch, k),
        alsac_common::nets::candle::DType::F32,
        &Device::Cpu,
    )?;
    let noise = Tensor::zeros(
        (batch, ACTION_DIM),
        alsac_common::nets::candle::DType::F32,
        &Device::Cpu,
    )?;
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 20 {
        let t = Instant::now();
        let a = policy.explore(&states, &mask, &noise)?;
        let _ = a.to_vec2::<f32>()?;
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
        "{:<10} {:>8} {:>14} {:>10} {:>12} {:>14} {:>14}",
        "encoder", "threads", "updates/s", "ms", "GFLOP/s", "infer b=1 us", "infer b=8 us"
    );
    for r in &s.runs {
        let enc = ENCODERS
            .iter()
            .find(|(_, e)| r.algorithm.rsplit('/').next() == Some(&format!("{e:?}").to_lowercase()))
            .map_or("?", |(n, _)| *n);
        let inf = |b: &str| s.inference_us.get(enc).and_then(|m| m.get(b)).copied();
        println!(
            "{:<10} {:>8} {:>14.2} {:>10.1} {:>12} {:>14.0} {:>14.0}",
            enc,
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

/// One phase of `alsac bench system`.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Phase {
    /// Env steps per second, all actors.
    pub env_steps_per_sec: f64,
    /// Transitions stored by the replay server per second.
    pub stored_transitions_per_sec: f64,
    /// Learner updates per second (0 without a learner).
    pub updates_per_sec: f64,
    /// Transitions sampled per second.
    pub sampled_transitions_per_sec: f64,
    /// Share of one core each process used, percent.
    pub cpu_percent: Vec<(String, f64)>,
    /// Full-system updates/s over the standalone learner's (full phase only).
    pub efficiency: f64,
    /// Share of the machine's CPU time the hypervisor took (steal in `/proc/stat`) during
    /// the window, percent: this VM's speed drifts with it.
    pub steal_percent: f64,
}

/// (steal, total) jiffies of all CPUs from `/proc/stat`.
fn cpu_steal() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .take(8)
        .filter_map(|x| x.parse().ok())
        .collect();
    (v.len() == 8).then(|| (v[7], v.iter().sum()))
}

/// What `alsac bench system` measures.
#[derive(Debug, Clone, Serialize)]
pub struct SystemBench {
    /// Actors.
    pub actors: u32,
    /// Environments per actor.
    pub envs_per_actor: u32,
    /// The algorithm and encoder.
    pub algorithm: String,
    /// Actors and replay only.
    pub collection: Phase,
    /// Actors, replay and learner.
    pub full: Phase,
    /// The standalone learner (a process of its own, the same threads as in the system).
    pub standalone_learner_updates_per_sec: f64,
    /// Seconds each phase was measured.
    pub seconds: f64,
    /// The replay's samples per insert in the full system (0: rate limiter off); collection
    /// alone always runs with the limiter off.
    pub samples_per_insert: f64,
    /// Every (standalone updates/s, full updates/s, efficiency) pair, measured back to back;
    /// `full` and the efficiency above are the pair of median efficiency.
    pub pairs: Vec<(f64, f64, f64)>,
}

fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

struct Kids(Vec<(String, Child)>);

impl Drop for Kids {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            // SAFETY: kill(2) on our own child.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        for (_, c) in &mut self.0 {
            while matches!(c.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn phase(
    config_path: &Path,
    config: &RunConfig,
    dir: &Path,
    with_learner: bool,
    seconds: f64,
) -> Result<Phase> {
    let run = crate::unique_run_id(if with_learner {
        "bench-full"
    } else {
        "bench-coll"
    });
    let exe = std::env::current_exe().context("locating the alsac binary")?;
    let os = |s: &str| std::ffi::OsString::from(s);
    let base = |role: &str| {
        vec![
            exe.as_os_str().to_owned(),
            os(role),
            os("--run"),
            os(run.as_str()),
            os("--config"),
            config_path.as_os_str().to_owned(),
        ]
    };
    let phase_dir = dir.join(run.as_str());
    std::fs::create_dir_all(&phase_dir)?;
    let transport = Transport::connect(
        &run,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "bench",
    )?;
    let mut replay_stats = transport.replay_stats_subscriber()?;
    let mut learner_stats = transport.learner_stats_subscriber()?;
    let mut episodes = transport.episodes_subscriber()?;
    let mut kids = Kids(Vec::new());
    let mut cmd = base("child-replay");
    cmd.extend([
        os("--snapshot-dir"),
        phase_dir.join("replay").into_os_string(),
    ]);
    kids.0.push((
        "replay".into(),
        spawn_child(
            "replay",
            "alsac-replay",
            &cmd,
            1,
            &phase_dir.join("replay.log"),
            with_learner,
        )?,
    ));
    if with_learner {
        let mut cmd = base("child-learner");
        cmd.extend([
            os("--checkpoint-dir"),
            phase_dir.join("checkpoints").into_os_string(),
            os("--metrics"),
            phase_dir.join("learner.csv").into_os_string(),
        ]);
        kids.0.push((
            "learner".into(),
            spawn_child(
                "learner",
                "alsac-learner",
                &cmd,
                config.learner.threads.max(1),
                &phase_dir.join("learner.log"),
                true,
            )?,
        ));
    }
    for a in 0..config.run.actors {
        let mut cmd = base("child-actor");
        cmd.extend([os("--actor"), os(&a.to_string())]);
        kids.0.push((
            format!("actor-{a}"),
            spawn_child(
                "actor",
                "alsac-actor",
                &cmd,
                1,
                &phase_dir.join(format!("actor-{a}.log")),
                with_learner,
            )?,
        ));
    }
    // Warm up: past the actors' random phase and the learner's first updates.
    let warm = Instant::now();
    let mut last_replay = None;
    let mut last_learner = None;
    while warm.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(100));
        if let Some((_, s)) = replay_stats.latest()? {
            last_replay = Some(s);
        }
        if let Some((_, s)) = learner_stats.latest()? {
            last_learner = Some(s);
        }
        episodes.drain(usize::MAX, |_, _| {})?;
    }
    // The window starts and ends on a fresh replay-stats message (the server sends one every
    // 250 ms), so that its counters and the clock agree to about a millisecond.
    let fresh = |sub: &mut alsac_common::transport::ReplayStatsSubscriber| {
        let _ = sub.latest()?;
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(1) {
            if let Some((_, s)) = sub.latest()? {
                return Ok::<_, anyhow::Error>((Instant::now(), Some(s)));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok((Instant::now(), None))
    };
    let (t0, r0) = fresh(&mut replay_stats)?;
    let r0 = r0.or(last_replay);
    let cpu0: Vec<Option<u64>> = kids.0.iter().map(|(_, c)| cpu_ticks(c.id())).collect();
    let steal0 = cpu_steal();
    let l0 = learner_stats.latest()?.map(|(_, s)| s).or(last_learner);
    let mut env_steps = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(100));
        episodes.drain(usize::MAX, |_, s| env_steps += u64::from(s.length_steps))?;
    }
    let (t1, r1) = fresh(&mut replay_stats)?;
    let r1 = r1.or(r0);
    let l1 = learner_stats.latest()?.map(|(_, s)| s).or(l0);
    let dt = (t1 - t0).as_secs_f64();
    let cpu1: Vec<Option<u64>> = kids.0.iter().map(|(_, c)| cpu_ticks(c.id())).collect();
    let steal_percent = match (steal0, cpu_steal()) {
        (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => {
            100.0 * s1.saturating_sub(s0) as f64 / (t1 - t0) as f64
        }
        _ => 0.0,
    };
    // SAFETY: sysconf is always safe to call.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let cpu_percent = kids
        .0
        .iter()
        .zip(cpu0.iter().zip(&cpu1))
        .map(|((name, _), (a, b))| {
            let ticks = b.unwrap_or(0).saturating_sub(a.unwrap_or(0)) as f64;
            (name.clone(), 100.0 * ticks / hz / dt)
        })
        .collect();
    let (stored, sampled) = match (r0, r1) {
        (Some(a), Some(b)) => (
            (b.inserted_total - a.inserted_total) as f64 / dt,
            (b.sampled_total - a.sampled_total) as f64 / dt,
        ),
        _ => (0.0, 0.0),
    };
    // One batch per update: the replay's exact count of sampled transitions gives the
    // learner's rate (its own stats come only every 100 updates or once a second, too coarse
    // for a 10-second window).
    let updates = if sampled > 0.0 {
        sampled / f64::from(config.learner.batch_size.max(1))
    } else {
        match (l0, l1) {
            (Some(a), Some(b)) => b.updates.saturating_sub(a.updates) as f64 / dt,
            _ => 0.0,
        }
    };
    drop(kids);
    Ok(Phase {
        // Episodes end only every `episode_steps`: count the stored transitions when fewer
        // episodes than actors' environments finished in the window.
        env_steps_per_sec: if env_steps > 0 {
            (env_steps as f64 / dt).max(stored)
        } else {
            stored
        },
        stored_transitions_per_sec: stored,
        updates_per_sec: updates,
        sampled_transitions_per_sec: sampled,
        cpu_percent,
        efficiency: 0.0,
        steal_percent,
    })
}

/// Collection alone, the standalone learner, then the full system.
pub fn system(config: &RunConfig, seconds: f64, repeats: usize) -> Result<SystemBench> {
    let dir = std::env::temp_dir().join(format!("alsac-bench-system-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let config_path = dir.join("config.toml");
    let mut config = config.clone();
    // Resolve the URDF once so that every child finds it.
    config.env.urdf = crate::tools::resolve_asset(&config.env.urdf).context("env.urdf")?;
    config.replay.snapshot_interval_secs = 0;
    config.learner.checkpoint_every_secs = 1_000_000;
    config.learner.checkpoint_every_updates = u64::MAX / 2;
    std::fs::write(&config_path, config.to_toml_string()?)?;
    // Collection alone has no learner to sample, so a rate limiter would hold every insert
    // after the first ones: it measures what the actors and the replay can move, limiter off.
    let mut unlimited = config.clone();
    unlimited.replay.samples_per_insert = 0.0;
    let unlimited_path = dir.join("collection.toml");
    std::fs::write(&unlimited_path, unlimited.to_toml_string()?)?;
    let collection = phase(&unlimited_path, &unlimited, &dir, false, seconds)?;

    // The standalone learner as its own process with the same threads, then the full system,
    // back to back and `repeats` times: this VM's speed drifts by tens of percent within
    // minutes, so each efficiency compares two neighbouring measurements, and the report is the
    // median pair.
    let standalone = || -> Result<LearnerBench> {
        let exe = std::env::current_exe()?;
        let json = dir.join("learner.json");
        let cmd: Vec<std::ffi::OsString> = vec![
            exe.into_os_string(),
            "bench".into(),
            "learner".into(),
            "--single".into(),
            "--config".into(),
            config_path.clone().into_os_string(),
            "--seconds".into(),
            seconds.to_string().into(),
            "--json".into(),
            json.clone().into_os_string(),
        ];
        let mut child = spawn_child(
            "bench learner",
            "alsac",
            &cmd,
            config.learner.threads.max(1),
            &dir.join("bench-learner.log"),
            true,
        )?;
        let status = child.wait()?;
        if !status.success() {
            anyhow::bail!(
                "the standalone learner failed ({status}); see {}",
                dir.join("bench-learner.log").display()
            );
        }
        serde_json::from_str(&std::fs::read_to_string(&json)?)
            .context("the standalone learner's report")
    };
    let mut runs = Vec::new();
    for _ in 0..repeats.max(1) {
        let alone = standalone()?;
        let mut full = phase(&config_path, &config, &dir, true, seconds)?;
        full.efficiency = full.updates_per_sec / alone.updates_per_sec.max(1e-9);
        runs.push((alone, full));
    }
    let pairs: Vec<(f64, f64, f64)> = runs
        .iter()
        .map(|(a, f)| (a.updates_per_sec, f.updates_per_sec, f.efficiency))
        .collect();
    runs.sort_by(|a, b| a.1.efficiency.total_cmp(&b.1.efficiency));
    let (alone, full) = runs.swap_remove(runs.len() / 2);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(SystemBench {
        actors: config.run.actors,
        envs_per_actor: config.actor.envs_per_actor,
        algorithm: alone.algorithm.clone(),
        collection,
        full,
        standalone_learner_updates_per_sec: alone.updates_per_sec,
        seconds,
        samples_per_insert: config.replay.samples_per_insert,
        pairs,
    })
}

/// Prints the table and writes the JSON the issue specifies.
pub fn report_system(r: &SystemBench, json: Option<&PathBuf>) -> Result<()> {
    println!(
        "{} actors x {} envs, {} ({} s per phase); full system at samples_per_insert = {} \
         (0: rate limiter off), collection with the limiter off",
        r.actors, r.envs_per_actor, r.algorithm, r.seconds, r.samples_per_insert
    );
    println!(
        "{:<12} {:>14} {:>14} {:>12} {:>14}",
        "phase", "env steps/s", "stored/s", "updates/s", "sampled/s"
    );
    for (name, p) in [("collection", &r.collection), ("full", &r.full)] {
        println!(
            "{:<12} {:>14.0} {:>14.0} {:>12.2} {:>14.0}",
            name,
            p.env_steps_per_sec,
            p.stored_transitions_per_sec,
            p.updates_per_sec,
            p.sampled_transitions_per_sec
        );
        let cpu: Vec<String> = p
            .cpu_percent
            .iter()
            .map(|(n, c)| format!("{n} {c:.0}%"))
            .collect();
        println!(
            "{:<12} cpu: {}; hypervisor steal {:.1}% of the machine",
            "",
            cpu.join(", "),
            p.steal_percent
        );
    }
    for (alone, full, eff) in &r.pairs {
        println!(
            "pair: standalone learner {alone:.2} updates/s, full system {full:.2}: {:.1}%",
            100.0 * eff
        );
    }
    println!(
        "standalone learner {:.2} updates/s; efficiency {:.1}% (median of {} pairs)",
        r.standalone_learner_updates_per_sec,
        100.0 * r.full.efficiency,
        r.pairs.len()
    );
    if let Some(path) = json {
        let v = serde_json::json!({
            "collection": {
                "env_steps_per_sec": r.collection.env_steps_per_sec,
                "stored_transitions_per_sec": r.collection.stored_transitions_per_sec,
            },
            "full": {
                "env_steps_per_sec": r.full.env_steps_per_sec,
                "updates_per_sec": r.full.updates_per_sec,
                "sampled_transitions_per_sec": r.full.sampled_transitions_per_sec,
                "efficiency": r.full.efficiency,
            },
            "detail": r,
        });
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
