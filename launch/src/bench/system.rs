//! `alsac bench system`: collection alone, the learner alone, then the full system, as real
//! processes on this machine (CPU shares, steal, efficiency).

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use alsac_common::config::{AlgorithmKind, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use anyhow::{Context, Result};
use serde::Serialize;

use crate::bench::LearnerBench;
use crate::train::spawn_child;

/// Warm-up before each measured window: past the actors' random phase and the learner's
/// first updates.
pub(crate) const WARMUP: Duration = Duration::from_secs(5);

/// One phase of `alsac bench system`.
#[derive(Debug, Clone, Serialize, serde::Deserialize, Default)]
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
    /// `full` and the efficiency above are the pair of median efficiency. Empty for PPO,
    /// which has no standalone figure to pair with.
    pub pairs: Vec<(f64, f64, f64)>,
    /// The full system's env steps/s in every repeat, in the order measured (`full` is the
    /// median repeat: by env steps/s for PPO, by efficiency otherwise).
    pub full_env_steps_per_sec: Vec<f64>,
}

fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// `remote-<name>` and pid of each child in a launcher's `pids` file
/// ([`crate::supervisor::read_pids`]).
fn other_pids(path: &Path) -> Vec<(String, u32)> {
    crate::supervisor::read_pids(path)
        .into_iter()
        .map(|(name, pid)| (format!("remote-{name}"), pid))
        .collect()
}

struct Kids(Vec<(String, Child)>);

impl Drop for Kids {
    fn drop(&mut self) {
        crate::supervisor::stop_children(
            self.0.iter_mut().map(|(_, c)| c),
            Duration::from_secs(30),
        );
    }
}

pub(crate) fn phase(
    config_path: &Path,
    config: &RunConfig,
    dir: &Path,
    with_learner: bool,
    seconds: f64,
    warmup: Duration,
    others: Option<&Path>,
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
    // PPO runs no replay server: its actors' segments go to the learner.
    let on_policy = config.learner.algorithm == AlgorithmKind::Ppo;
    let pin = crate::supervisor::pins_learner(config).filter(|_| with_learner);
    if !on_policy {
        kids.0.push((
            "replay".into(),
            spawn_child(
                "replay",
                "alsac-replay",
                &cmd,
                1,
                &phase_dir.join("replay.log"),
                pin,
            )?,
        ));
    }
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
                pin,
            )?,
        ));
    }
    // Actors of other hosts (`bench hosts`) come in through the learner host's bridge.
    if let Some(endpoint) = &config.remote.listen {
        let cmd = crate::children::listen_bridge_command(
            base("listen"),
            endpoint,
            &phase_dir.join("remote-hosts.json"),
        );
        kids.0.push((
            "bridge".into(),
            spawn_child(
                "bridge",
                "alsac-bridge",
                &cmd,
                1,
                &phase_dir.join("bridge.log"),
                pin,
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
                pin,
            )?,
        ));
    }
    let warm = Instant::now();
    let mut last_replay = None;
    let mut last_learner = None;
    while warm.elapsed() < warmup {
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
    // Processes this phase did not start but whose CPU it reports (`bench hosts`: the actor
    // host's bridge and actors, from the `pids` file its launcher writes), named `remote-*`.
    let watched: Vec<(String, u32)> = kids
        .0
        .iter()
        .map(|(n, c)| (n.clone(), c.id()))
        .chain(others.map(other_pids).unwrap_or_default())
        .collect();
    let cpu0: Vec<Option<u64>> = watched.iter().map(|(_, p)| cpu_ticks(*p)).collect();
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
    let cpu1: Vec<Option<u64>> = watched.iter().map(|(_, p)| cpu_ticks(*p)).collect();
    let steal_percent = match (steal0, cpu_steal()) {
        (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => {
            100.0 * s1.saturating_sub(s0) as f64 / (t1 - t0) as f64
        }
        _ => 0.0,
    };
    // SAFETY: sysconf is always safe to call.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let cpu_percent = watched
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
    // PPO's actors collect only with the learner's newest policy: no collection-only phase.
    let collection = if config.learner.algorithm == AlgorithmKind::Ppo {
        Phase::default()
    } else {
        phase(
            &unlimited_path,
            &unlimited,
            &dir,
            false,
            seconds,
            WARMUP,
            None,
        )?
    };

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
            // Alone, it is pinned nowhere (only `alsac-learner` children are).
            None,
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
    // PPO: the standalone learner runs every epoch, while the full system's iterations stop on
    // the KL bound, so their ratio is no efficiency; the full system alone is measured, and
    // its env steps/s is the figure (the learner's epochs pace the actors).
    if config.learner.algorithm == AlgorithmKind::Ppo {
        let mut fulls = Vec::new();
        for _ in 0..repeats.max(1) {
            let mut full = phase(&config_path, &config, &dir, true, seconds, WARMUP, None)?;
            full.efficiency = f64::NAN;
            fulls.push(full);
        }
        let full_env_steps_per_sec = fulls.iter().map(|f| f.env_steps_per_sec).collect();
        fulls.sort_by(|a, b| a.env_steps_per_sec.total_cmp(&b.env_steps_per_sec));
        let full = fulls.swap_remove(fulls.len() / 2);
        let _ = std::fs::remove_dir_all(&dir);
        return Ok(SystemBench {
            actors: config.run.actors,
            envs_per_actor: config.actor.envs_per_actor,
            algorithm: format!("ppo/{:?}", config.nets.encoder).to_lowercase(),
            collection,
            full,
            standalone_learner_updates_per_sec: f64::NAN,
            seconds,
            samples_per_insert: config.replay.samples_per_insert,
            pairs: Vec::new(),
            full_env_steps_per_sec,
        });
    }
    let mut runs = Vec::new();
    for _ in 0..repeats.max(1) {
        let alone = standalone()?;
        let mut full = phase(&config_path, &config, &dir, true, seconds, WARMUP, None)?;
        full.efficiency = full.updates_per_sec / alone.updates_per_sec.max(1e-9);
        runs.push((alone, full));
    }
    let pairs: Vec<(f64, f64, f64)> = runs
        .iter()
        .map(|(a, f)| (a.updates_per_sec, f.updates_per_sec, f.efficiency))
        .collect();
    let full_env_steps_per_sec = runs.iter().map(|(_, f)| f.env_steps_per_sec).collect();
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
        full_env_steps_per_sec,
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
    let on_policy = r.algorithm.starts_with("ppo");
    for (name, p) in [("collection", &r.collection), ("full", &r.full)] {
        if on_policy && name == "collection" {
            println!("{name:<12} none: PPO's actors collect only with the learner's newest policy");
            continue;
        }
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
    if on_policy {
        let runs: Vec<String> = r
            .full_env_steps_per_sec
            .iter()
            .map(|e| format!("{e:.0}"))
            .collect();
        println!(
            "PPO: {:.0} env steps/s collected and consumed, {:.2} iterations/s (the median of \
             {} runs by env steps/s: {}); no efficiency: a standalone learner runs every \
             epoch, the full system's iterations stop on the KL bound",
            r.full.env_steps_per_sec,
            r.full.updates_per_sec,
            runs.len(),
            runs.join(", ")
        );
    } else {
        println!(
            "standalone learner {:.2} updates/s; efficiency {:.1}% (median of {} pairs)",
            r.standalone_learner_updates_per_sec,
            100.0 * r.full.efficiency,
            r.pairs.len()
        );
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_pids_reads_a_launchers_pids_file_and_skips_stopped_children() {
        let dir = std::env::temp_dir().join(format!("alsac-other-pids-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let file = dir.join("pids");
        std::fs::write(&file, "bridge 4242\nactor-3 0\nactor-4 77\ngarbage\n").expect("write");
        let got = other_pids(&file);
        assert_eq!(
            got,
            vec![
                ("remote-bridge".to_string(), 4242),
                ("remote-actor-4".to_string(), 77)
            ]
        );
        assert!(other_pids(&dir.join("absent")).is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn cpu_ticks_of_this_process_grow_with_work() {
        let me = std::process::id();
        let before = cpu_ticks(me).expect("own /proc stat");
        // Busy until the count moves (a tick is 10 ms of CPU), for 10 s of wall time at most.
        let start = Instant::now();
        let mut x = 1u64;
        let mut after = before;
        while after == before && start.elapsed() < Duration::from_secs(10) {
            for _ in 0..1_000_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            after = cpu_ticks(me).expect("own /proc stat");
        }
        assert!(
            after > before,
            "{before} -> {after} ticks after 10 s of work"
        );
    }
}
