//! `alsac train` and `alsac resume`: the resolved config, the children (replay server,
//! learner, N actors) and their supervision, progress, and a clean stop. The run directory,
//! the checks before any child starts and the episode metrics live in `run_dir`,
//! `preflight` and `episodes`.
//!
//! The command-line options and the config they resolve to are in `options`. `supervise` is
//! one loop (children, metrics, progress, stop); a `Children { replay, learner, actors }`
//! struct is its next seam.

mod options;

use std::collections::VecDeque;
use std::fs;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use alsac_common::config::{AlgorithmKind, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{EpisodeSummary, ReplayStats};
use alsac_common::RunId;
use anyhow::{bail, Context, Result};
use serde::Serialize;

pub use crate::episodes::write_plots;
use crate::episodes::{read_episodes_lenient, EpisodeCsvRow, EpisodesWriter};
pub use crate::preflight::{check_resources, preflight, ACTOR_BYTES, MAX_ACTORS_PER_CORE};
use crate::run_dir::new_run_id;
pub use crate::run_dir::{lock, RunDir, RunLock};
pub use crate::supervisor::ACTOR_NICE;
use crate::supervisor::{
    install_stop_flag, stop_group, tend, write_pids, RestartBudget, Supervised,
};
pub(crate) use crate::supervisor::{last_json_line, spawn_child};

use options::algo_name;
pub use options::{
    default_config_line, default_train_config, expected_duration, resolve_config,
    resolve_train_config, Algo, EnvName, TrainOptions, DEFAULT_TRAIN_ORIGIN, DEFAULT_TRAIN_TOML,
};

/// Starts a new run: creates its directory and runs it to the end (or to Ctrl-C).
pub fn train(opts: &TrainOptions) -> Result<RunOutcome> {
    let mut config = resolve_train_config(opts)?;
    check_resources(&config)?;
    if let Some(line) = default_config_line(opts) {
        eprintln!("alsac: {line}");
    }
    let root = match &opts.run_dir {
        Some(d) => d.clone(),
        None => {
            let name = if config.run.name.is_empty() {
                let stamp = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0);
                format!("{}-{:?}-{stamp}", algo_name(&config), config.env.task).to_lowercase()
            } else {
                config.run.name.clone()
            };
            config.run.root_dir.join(name)
        }
    };
    let dir = RunDir { root };
    if dir.config().exists() {
        bail!(
            "{} already holds a run; continue it with `alsac resume {}` or choose another --run-dir",
            dir.root.display(),
            dir.root.display()
        );
    }
    fs::create_dir_all(&dir.root).with_context(|| format!("creating {}", dir.root.display()))?;
    let guard = lock(&dir)?;
    // Check before writing anything a resume would trust.
    let urdf = preflight(&config, &dir, false)?;
    let stem = dir
        .root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let run_id = new_run_id(&stem)?;
    if config.run.name.is_empty() {
        config.run.name = stem;
    }
    // The run's config names every reward constant it trains with, not only the preset.
    config.env.resolve_reward();
    for d in [
        dir.checkpoints(),
        dir.replay(),
        dir.metrics(),
        dir.plots(),
        dir.logs(),
    ] {
        fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    fs::write(dir.run_id_file(), format!("{}\n", run_id.as_str()))
        .with_context(|| format!("writing {}", dir.run_id_file().display()))?;
    let text = config.to_toml_string()?;
    let tmp = dir.config().with_extension("toml.tmp");
    fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, dir.config())
        .with_context(|| format!("writing {}", dir.config().display()))?;
    supervise(&dir, &config, &run_id, &urdf, guard)
}

/// Continues the run in `root` from its checkpoints and replay snapshot.
pub fn resume(root: &Path, from_scratch: bool) -> Result<RunOutcome> {
    let dir = RunDir {
        root: root.to_path_buf(),
    };
    if !dir.config().is_file() {
        bail!(
            "{} is not a run directory (no config.toml); start one with `alsac train --run-dir {}`",
            root.display(),
            root.display()
        );
    }
    let guard = lock(&dir)?;
    let config = RunConfig::from_toml_file(&dir.config())?;
    check_resources(&config)?;
    let urdf = preflight(&config, &dir, from_scratch)?;
    let id = fs::read_to_string(dir.run_id_file())
        .with_context(|| format!("reading {}", dir.run_id_file().display()))?;
    let run_id =
        RunId::new(id.trim()).with_context(|| format!("{}", dir.run_id_file().display()))?;
    for d in [
        dir.checkpoints(),
        dir.replay(),
        dir.metrics(),
        dir.plots(),
        dir.logs(),
    ] {
        fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    supervise(&dir, &config, &run_id, &urdf, guard)
}

/// How a run ended.
#[derive(Debug, Clone, Serialize)]
pub struct RunOutcome {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Episodes finished in total (earlier sessions included).
    pub episodes: u64,
    /// Env steps in total (sum of episode lengths).
    pub env_steps: u64,
    /// True when stopped by a signal before the episode budget.
    pub interrupted: bool,
    /// Restarts of children, by name.
    pub restarts: Vec<(String, u32)>,
    /// The replay server's final report line (None for PPO, which runs none).
    pub replay: Option<serde_json::Value>,
    /// The learner's final report line.
    pub learner: Option<serde_json::Value>,
    /// The actors' final report lines.
    pub actors: Vec<Option<serde_json::Value>>,
    /// The bridge's final report line (`--listen`): what came from other hosts.
    pub bridge: Option<serde_json::Value>,
    /// Each actor's transitions ledger over all its starts (killed ones included): what it
    /// published, held back, and sent when a kill came (`actor::ledger`). Empty for PPO.
    pub ledgers: Vec<alsac_actor::ledger::LedgerCounts>,
}

/// `<run>/ledger/actor-N.bin`.
fn ledger_path(dir: &RunDir, actor: u32) -> PathBuf {
    dir.ledger().join(format!("actor-{actor}.bin"))
}

/// Starts the children, supervises them until the episode budget is reached or a signal
/// arrives, then stops them cleanly.
fn supervise(
    dir: &RunDir,
    config: &RunConfig,
    run_id: &RunId,
    urdf: &Path,
    _lock: RunLock,
) -> Result<RunOutcome> {
    let stop = install_stop_flag()?;
    let log_path = dir.logs().join("launcher.log");
    let mut log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut event = |text: &str| {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        let _ = writeln!(log, "{now:.3} {text}");
    };
    event(&format!(
        "start run {} in {}",
        run_id.as_str(),
        dir.root.display()
    ));
    if let Some(line) = expected_duration(config) {
        eprintln!("alsac: {line}");
        event(&line);
    }

    // Stale shared memory of a crashed earlier session of this run.
    let transport = Transport::connect(
        run_id,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "launcher",
    )?;
    let cleaned = transport.cleanup_dead_nodes();
    if cleaned.cleaned > 0 {
        eprintln!(
            "alsac: cleaned {} dead nodes left by an earlier session",
            cleaned.cleaned
        );
        event(&format!("cleaned {} dead nodes", cleaned.cleaned));
    }
    let mut episodes_in = transport.episodes_subscriber()?;
    let mut replay_stats_in = transport.replay_stats_subscriber()?;
    let mut learner_stats_in = transport.learner_stats_subscriber()?;

    let config_path = dir.config();
    let os = |s: &str| std::ffi::OsString::from(s);
    // The children are this binary's hidden subcommands: never a stale build of another package.
    let exe = std::env::current_exe().context("locating the alsac binary")?;
    let common = |role: &str| -> Vec<std::ffi::OsString> {
        vec![
            exe.as_os_str().to_owned(),
            os(role),
            os("--run"),
            os(run_id.as_str()),
            os("--config"),
            config_path.as_os_str().to_owned(),
        ]
    };
    let mut children = Vec::new();
    let mut replay_cmd = common("child-replay");
    replay_cmd.extend([os("--snapshot-dir"), dir.replay().into_os_string()]);
    // PPO is on-policy: its segments go from the actors to the learner, no replay server.
    let on_policy = config.learner.algorithm == AlgorithmKind::Ppo;
    let pin = crate::supervisor::pins_learner(config);
    children.extend((!on_policy).then(|| Supervised {
        name: "replay".into(),
        arg0: "alsac-replay".into(),
        command: replay_cmd,
        threads: 1,
        log: dir.logs().join("replay.log"),
        child: None,
        restarts: 0,
        budget: RestartBudget::of(&config.run),
        restart_at: None,
        pin,
    }));
    let mut learner_cmd = common("child-learner");
    learner_cmd.extend([
        os("--checkpoint-dir"),
        dir.checkpoints().into_os_string(),
        os("--metrics"),
        dir.metrics().join("learner.csv").into_os_string(),
    ]);
    children.push(Supervised {
        name: "learner".into(),
        arg0: "alsac-learner".into(),
        command: learner_cmd,
        threads: config.learner.threads.max(1),
        log: dir.logs().join("learner.log"),
        child: None,
        restarts: 0,
        budget: RestartBudget::of(&config.run),
        restart_at: None,
        pin,
    });
    // Actors of other hosts come in through the bridge, which stops with the local actors
    // (their last batches go in before the replay server's final snapshot).
    let finished = dir.root.join("finished");
    let _ = fs::remove_file(&finished);
    if let Some(endpoint) = &config.remote.listen {
        let mut cmd = crate::children::listen_bridge_command(
            common("listen"),
            endpoint,
            &dir.root.join("remote-hosts.json"),
        );
        cmd.extend([os("--finished-marker"), finished.clone().into_os_string()]);
        children.push(Supervised {
            name: "bridge".into(),
            arg0: "alsac-bridge".into(),
            command: cmd,
            threads: 1,
            log: dir.logs().join("bridge.log"),
            child: None,
            restarts: 0,
            budget: RestartBudget::of(&config.run),
            restart_at: None,
            pin,
        });
    }
    for a in 0..config.run.actors {
        let mut cmd = common("child-actor");
        cmd.extend([
            os("--actor"),
            os(&a.to_string()),
            os("--urdf"),
            urdf.as_os_str().to_owned(),
            os("--ledger"),
            ledger_path(dir, a).into_os_string(),
            os("--await-weights"),
        ]);
        children.push(Supervised {
            name: format!("actor-{a}"),
            arg0: "alsac-actor".into(),
            command: cmd,
            threads: 1,
            log: dir.logs().join(format!("actor-{a}.log")),
            child: None,
            restarts: 0,
            budget: RestartBudget::of(&config.run),
            restart_at: None,
            pin,
        });
    }
    for c in &mut children {
        // Ctrl-C or SIGTERM while children start: start no more, stop those started.
        if stop.load(Ordering::Relaxed) {
            event("stop requested while starting the children");
            break;
        }
        c.spawn()?;
        event(&format!("started {} (pid {:?})", c.name, c.pid()));
    }
    write_pids(dir, &children);

    // Episode metrics, continued across sessions.
    let episodes_path = dir.metrics().join("episodes.csv");
    let previous = read_episodes_lenient(&episodes_path);
    let mut episodes_done = previous.len() as u64;
    let mut recent: VecDeque<(f64, f64, f64)> = previous
        .iter()
        .rev()
        .take(20)
        .rev()
        .map(|r| (r.success_rate, r.safety_rate, r.episode_return))
        .collect();
    // Env steps and wall time continue the earlier sessions' counts, so that a resumed run's
    // rows read as one run.
    let mut env_steps: u64 = previous.last().map_or(0, |r| r.env_steps_total);
    let wall_before = previous.last().map_or(0.0, |r| r.wall_secs);
    let mut episodes_csv = EpisodesWriter::open(&episodes_path)?;

    let started = Instant::now();
    // The time left, from the episode rate of the last five minutes or so.
    let mut eta = crate::progress::Eta::new(Duration::from_secs(300));
    let progress = crate::progress::ProgressOutput::new(
        config.run.episodes,
        previous.len() as u64,
        std::io::stderr().is_terminal(),
    );
    let (mut last_progress, mut last_plot) = (Instant::now(), Instant::now());
    let mut last_pace = (Instant::now(), env_steps);
    let mut replay_stats = ReplayStats::default();
    let mut learner_updates = 0u64;
    let mut updates_per_sec = 0.0f32;
    let mut policy_lag = 0u64;
    let mut failure: Option<String> = None;
    let target = config.run.episodes;

    while episodes_done < target && !stop.load(Ordering::Relaxed) && failure.is_none() {
        std::thread::sleep(Duration::from_millis(50));
        // Children.
        let tended = tend(&mut children, &progress, |_| false, &mut event)?;
        failure = tended.failure;
        if tended.respawned {
            write_pids(dir, &children);
        }
        // Metrics.
        let now_secs = started.elapsed().as_secs_f64();
        let mut rows: Vec<EpisodeCsvRow> = Vec::new();
        episodes_in.drain(usize::MAX, |h, s: &EpisodeSummary| {
            episodes_done += 1;
            env_steps += u64::from(s.length_steps);
            policy_lag = learner_updates.saturating_sub(h.policy_version.0);
            recent.push_back((
                f64::from(s.success_rate),
                f64::from(s.safety_rate),
                s.episode_return,
            ));
            if recent.len() > 20 {
                recent.pop_front();
            }
            rows.push(EpisodeCsvRow::new(
                episodes_done,
                h,
                s,
                env_steps,
                wall_before + now_secs,
            ));
        })?;
        if !rows.is_empty() {
            for r in &rows {
                episodes_csv.append(r)?;
            }
            episodes_csv.flush()?;
        }
        if let Some((_, s)) = replay_stats_in.latest()? {
            replay_stats = s;
        }
        if let Some((_, s)) = learner_stats_in.latest()? {
            learner_updates = s.updates;
            updates_per_sec = s.updates_per_sec;
        }
        if last_progress.elapsed() >= progress.period() {
            last_progress = Instant::now();
            let n = recent.len().max(1) as f64;
            let success = 100.0 * recent.iter().map(|r| r.0).sum::<f64>() / n;
            let safety = 100.0 * recent.iter().map(|r| r.1).sum::<f64>() / n;
            eta.observe(now_secs, episodes_done);
            let eta = eta
                .remaining(target - episodes_done.min(target))
                .map_or_else(|| "-".into(), crate::progress::human);
            // PPO's learner counts iterations and has no replay server: its pace is the env
            // steps the episodes report.
            let dt = last_pace.0.elapsed().as_secs_f64();
            let steps_per_sec = if dt > 0.0 {
                env_steps.saturating_sub(last_pace.1) as f64 / dt
            } else {
                0.0
            };
            last_pace = (Instant::now(), env_steps);
            let pace = if on_policy {
                format!("{updates_per_sec:.2} iterations/s | {steps_per_sec:.0} env steps/s")
            } else {
                format!(
                    "{updates_per_sec:.1} updates/s | {:.0} samples/s",
                    replay_stats.samples_per_sec
                )
            };
            progress.show(
                episodes_done,
                target,
                &format!(
                    "ETA {eta} | {env_steps} env steps | success {success:.1}% safety {safety:.1}% (last 20) | {pace} | lag {policy_lag}"
                ),
            );
        }
        if last_plot.elapsed() >= Duration::from_secs(30) {
            last_plot = Instant::now();
            if let Err(e) = write_plots(dir) {
                event(&format!("plots: {e:#}"));
            }
        }
    }
    progress.finish(episodes_done);
    let interrupted = episodes_done < target;
    if !interrupted {
        // The bridge tells the actor hosts the run has ended (they wait for a resume otherwise).
        fs::write(&finished, b"episode budget reached\n")
            .with_context(|| format!("writing {}", finished.display()))?;
    }
    event(&format!(
        "stopping after {episodes_done} episodes ({})",
        failure.as_deref().unwrap_or(if interrupted {
            "signal"
        } else {
            "episode budget reached"
        })
    ));

    // Clean stop: actors first (their last batches reach the replay server), then the
    // learner (final checkpoint) and the replay server (final snapshot).
    // Actors and the bridge first, then the learner and the replay server.
    let (mut services, mut actors): (Vec<Supervised>, Vec<Supervised>) = children
        .into_iter()
        .partition(|c| c.name == "replay" || c.name == "learner");
    stop_group(&mut actors, Duration::from_secs(20));
    // Episodes the actors finished while stopping.
    let mut rows: Vec<EpisodeCsvRow> = Vec::new();
    episodes_in.drain(usize::MAX, |h, s: &EpisodeSummary| {
        episodes_done += 1;
        env_steps += u64::from(s.length_steps);
        let now_secs = started.elapsed().as_secs_f64();
        rows.push(EpisodeCsvRow::new(
            episodes_done,
            h,
            s,
            env_steps,
            wall_before + now_secs,
        ));
    })?;
    for r in &rows {
        episodes_csv.append(r)?;
    }
    episodes_csv.flush()?;
    stop_group(&mut services, Duration::from_secs(60));
    write_plots(dir)?;
    let children: Vec<Supervised> = services.into_iter().chain(actors).collect();

    let outcome = RunOutcome {
        run_dir: dir.root.clone(),
        episodes: episodes_done,
        env_steps,
        interrupted,
        restarts: children
            .iter()
            .map(|c| (c.name.clone(), c.restarts))
            .collect(),
        replay: children
            .iter()
            .find(|c| c.name == "replay")
            .and_then(|c| last_json_line(&c.log)),
        learner: children
            .iter()
            .find(|c| c.name == "learner")
            .and_then(|c| last_json_line(&c.log)),
        actors: children
            .iter()
            .filter(|c| c.name.starts_with("actor-"))
            .map(|c| last_json_line(&c.log))
            .collect(),
        bridge: children
            .iter()
            .find(|c| c.name == "bridge")
            .and_then(|c| last_json_line(&c.log)),
        ledgers: (0..config.run.actors)
            .filter_map(|a| alsac_actor::ledger::read(&ledger_path(dir, a)).ok())
            .collect(),
    };
    fs::write(
        dir.root.join("summary.json"),
        serde_json::to_string_pretty(&outcome)?,
    )
    .ok();
    event("stopped");
    if let Some(f) = failure {
        bail!(
            "{f}; the run can be continued with `alsac resume {}`",
            dir.root.display()
        );
    }
    Ok(outcome)
}
