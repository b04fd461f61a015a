//! `alsac bench learner` (the learner alone on synthetic batches) and `alsac bench system`
//! (collection alone, then the full system), as real processes on this machine.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::rng::Rng;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};
use alsac_learner::algorithm::{build, TrainBatch};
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
}

/// The learner's update rate on synthetic batches of the config's shape, in this process.
pub fn learner(config: &RunConfig, seconds: f64) -> Result<LearnerBench> {
    let b = config.learner.batch_size as usize;
    let k = config.nets.history_len as usize;
    let mut algo = build(&config.learner, &config.nets, config.run.seed)?;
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
        threads: std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        updates_per_sec: median,
        ms_per_update: 1000.0 / median,
        updates: total,
    })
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
    let t0 = Instant::now();
    let cpu0: Vec<Option<u64>> = kids.0.iter().map(|(_, c)| cpu_ticks(c.id())).collect();
    let r0 = replay_stats.latest()?.map(|(_, s)| s).or(last_replay);
    let l0 = learner_stats.latest()?.map(|(_, s)| s).or(last_learner);
    let mut env_steps = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(100));
        episodes.drain(usize::MAX, |_, s| env_steps += u64::from(s.length_steps))?;
    }
    let r1 = replay_stats.latest()?.map(|(_, s)| s).or(r0);
    let l1 = learner_stats.latest()?.map(|(_, s)| s).or(l0);
    let dt = t0.elapsed().as_secs_f64();
    let cpu1: Vec<Option<u64>> = kids.0.iter().map(|(_, c)| cpu_ticks(c.id())).collect();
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
    // The learner's stats come once a second; a learner slower than that is measured by the
    // batches it took instead.
    let updates = match (l0, l1) {
        (Some(a), Some(b)) if b.updates - a.updates >= 5 => (b.updates - a.updates) as f64 / dt,
        _ => sampled / f64::from(config.learner.batch_size.max(1)),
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
    })
}

/// Collection alone, the standalone learner, then the full system.
pub fn system(config: &RunConfig, seconds: f64) -> Result<SystemBench> {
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
    let collection = phase(&config_path, &config, &dir, false, seconds)?;

    // The standalone learner as its own process with the same threads.
    let exe = std::env::current_exe()?;
    let json = dir.join("learner.json");
    let cmd: Vec<std::ffi::OsString> = vec![
        exe.into_os_string(),
        "bench".into(),
        "learner".into(),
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
    let standalone: LearnerBench = serde_json::from_str(&std::fs::read_to_string(&json)?)
        .context("the standalone learner's report")?;

    let mut full = phase(&config_path, &config, &dir, true, seconds)?;
    full.efficiency = full.updates_per_sec / standalone.updates_per_sec.max(1e-9);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(SystemBench {
        actors: config.run.actors,
        envs_per_actor: config.actor.envs_per_actor,
        algorithm: standalone.algorithm.clone(),
        collection,
        full,
        standalone_learner_updates_per_sec: standalone.updates_per_sec,
        seconds,
    })
}

/// Prints the table and writes the JSON the issue specifies.
pub fn report_system(r: &SystemBench, json: Option<&PathBuf>) -> Result<()> {
    println!(
        "{} actors x {} envs, {} ({} s per phase)",
        r.actors, r.envs_per_actor, r.algorithm, r.seconds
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
        println!("{:<12} cpu: {}", "", cpu.join(", "));
    }
    println!(
        "standalone learner {:.2} updates/s; efficiency {:.1}%",
        r.standalone_learner_updates_per_sec,
        100.0 * r.full.efficiency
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
