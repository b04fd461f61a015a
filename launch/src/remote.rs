//! `alsac actors --connect`: an actor host. It joins the learner host's run (its block of actor
//! ids and the run's config, `bridge::join`), then starts and supervises N local actors and a
//! local bridge (`alsac child-bridge connect`) that carries their batches to the learner host and
//! its weights back, with the same restarts, back-off and progress line as `alsac train`.
//!
//! The host keeps its own run directory (`runs/remote-<run>-<name>` unless given): the config
//! the learner host sent (with this host's actor count), logs, ledgers and `episodes.csv` of its
//! own actors. Its iceoryx2 services use a run id of its own, so an actor host on the learner's
//! machine never mixes with the learner host's services. It ends when the learner host's run
//! ends (the bridge's stop marker) or on Ctrl-C / SIGTERM.

use std::collections::VecDeque;
use std::fs;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use alsac_common::config::{RemoteConfig, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::EpisodeSummary;
use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::run_dir::{lock, new_run_id, RunDir};
use crate::supervisor::{
    install_stop_flag, last_json_line, stop_group, tend, write_pids, RestartBudget, Supervised,
};
use crate::tools::resolve_asset;

/// What `alsac actors` was asked.
#[derive(Debug, Clone)]
pub struct ActorsOptions {
    /// The learner host's endpoint.
    pub connect: String,
    /// Local actor processes.
    pub actors: u32,
    /// Environments per actor (default: the run's).
    pub envs_per_actor: Option<u32>,
    /// This host's name (default: the host name).
    pub name: Option<String>,
    /// The learner host's run id, if several could answer.
    pub run: Option<String>,
    /// A TOML file whose `[remote]` section (credentials, TLS) this host uses.
    pub config: Option<PathBuf>,
    /// The run directory (default `runs/remote-<run>-<name>`).
    pub run_dir: Option<PathBuf>,
    /// How long to wait for the learner host to answer the join.
    pub patience: Duration,
}

/// How an actor host's session ended.
#[derive(Debug, Clone, Serialize)]
pub struct ActorsOutcome {
    /// This host's run directory.
    pub run_dir: PathBuf,
    /// The learner host's run.
    pub remote_run: String,
    /// The actor ids this host ran.
    pub actor_ids: Vec<u32>,
    /// Episodes this host's actors finished.
    pub episodes: u64,
    /// True when the learner host ended the run (false: a signal here).
    pub stopped_by_learner: bool,
    /// Restarts of children, by name.
    pub restarts: Vec<(String, u32)>,
    /// The bridge's final report line.
    pub bridge: Option<serde_json::Value>,
    /// Every transition this host's actors published, over all its sessions, and where it
    /// went (from the actors' and the bridge's ledgers).
    pub transitions: TransitionAccount,
}

/// Where an actor host's transitions went, over every session of its run folder.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TransitionAccount {
    /// Published by the actors into this host's services.
    pub published: u64,
    /// Of batches an actor was sending when it was killed: published or not.
    pub uncertain: u64,
    /// Acknowledged by the learner host as stored.
    pub stored: u64,
    /// Acknowledged as stored before (resends).
    pub duplicates: u64,
    /// Refused by the learner host.
    pub rejected: u64,
    /// Left in a killed bridge's window.
    pub unacknowledged: u64,
    /// Still in the bridge's window (0 after a clean end).
    pub in_window: u64,
    /// Transitions lost at kills, at least: published, not acknowledged, not refused, not in
    /// the window (they died in the host's queues or in a killed bridge's window).
    pub lost_at_least: u64,
    /// And at most: the same with the uncertain ones counted as published.
    pub lost_at_most: u64,
}

/// Adds up the actors' ledgers and the bridge's of run folder `dir` (absent ones count 0).
pub fn account(dir: &RunDir, actor_ids: &[u32]) -> TransitionAccount {
    let mut a = TransitionAccount::default();
    for id in actor_ids {
        if let Ok(l) = alsac_actor::ledger::read(&dir.ledger().join(format!("actor-{id}.bin"))) {
            a.published += l.published;
            a.uncertain += l.uncertain;
        }
    }
    if let Ok(b) = alsac_bridge::ledger::read(&dir.ledger().join("bridge.bin")) {
        a.stored = b.stored;
        a.duplicates = b.duplicates;
        a.rejected = b.rejected;
        a.unacknowledged = b.unacknowledged;
        a.in_window = b.in_window;
    }
    let answered = a.stored + a.duplicates + a.rejected + a.in_window;
    a.lost_at_least = a.published.saturating_sub(answered);
    a.lost_at_most = (a.published + a.uncertain).saturating_sub(answered);
    a
}

fn host_name() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "actor-host".into())
}

/// Joins the learner host's run and runs this host's actors until the run ends.
pub fn actors(opts: &ActorsOptions) -> Result<ActorsOutcome> {
    if opts.actors == 0 || opts.actors > 1_024 {
        bail!("--actors {}: must lie in 1..=1024", opts.actors);
    }
    alsac_bridge::session::check_endpoint(&opts.connect).context("--connect")?;
    let remote: RemoteConfig = match &opts.config {
        Some(p) => RunConfig::from_toml_file(p)?.remote,
        None => RemoteConfig::default(),
    };
    let name = opts.name.clone().unwrap_or_else(host_name);
    eprintln!(
        "alsac: joining the run behind {} as {name:?} ...",
        opts.connect
    );
    let hello = alsac_bridge::join::join(
        &opts.connect,
        &remote,
        opts.run.as_deref(),
        &name,
        opts.actors,
        opts.patience,
    )?;
    let origin = PathBuf::from(format!("<learner host {}>", opts.connect));
    let mut config = RunConfig::from_toml_str(&hello.config_toml, &origin)
        .context("the learner host's config")?;
    config.run.actors = opts.actors;
    if let Some(e) = opts.envs_per_actor {
        config.actor.envs_per_actor = e;
    }
    // This host's own `[remote]` (credentials, TLS, window); it listens nowhere itself.
    config.remote = RemoteConfig {
        listen: None,
        actors: 0,
        ..remote
    };
    config.validate(&origin)?;
    let first = hello.first_actor;
    let ids: Vec<u32> = (first..first + opts.actors).collect();
    eprintln!(
        "alsac: joined run {} with actor ids {}..={}",
        hello.run_id,
        first,
        first + opts.actors - 1
    );

    let root = opts.run_dir.clone().unwrap_or_else(|| {
        config
            .run
            .root_dir
            .join(format!("remote-{}-{name}", hello.run_id))
    });
    let dir = RunDir { root };
    for d in [dir.root.clone(), dir.logs(), dir.metrics(), dir.ledger()] {
        fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    let _guard = lock(&dir)?;
    let stem = dir
        .root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let local_run = new_run_id(&stem)?;
    fs::write(dir.config(), config.to_toml_string()?)
        .with_context(|| format!("writing {}", dir.config().display()))?;
    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    let stopped = dir.root.join("stopped");
    let _ = fs::remove_file(&stopped);
    // What an earlier session of this folder lost at a kill is said before this one starts.
    let before = account(&dir, &ids);
    if before.lost_at_most > 0 || before.in_window > 0 {
        eprintln!(
            "alsac: earlier sessions of {} lost {}..={} transitions at a kill ({} left in the \
             bridge's window, the rest in this host's queues); the learner host never got them",
            dir.root.display(),
            before.lost_at_least,
            before.lost_at_most + before.in_window,
            before.unacknowledged + before.in_window,
        );
    }

    let stop = install_stop_flag()?;
    let transport = Transport::connect(
        &local_run,
        Topology::new(&config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "launcher",
    )?;
    let mut episodes_in = transport.episodes_subscriber()?;
    let exe = std::env::current_exe().context("locating the alsac binary")?;
    let os = |s: &str| std::ffi::OsString::from(s);
    let config_path = dir.config();
    let process_args = |v: &mut Vec<std::ffi::OsString>| {
        v.extend([
            os("--run"),
            os(local_run.as_str()),
            os("--config"),
            config_path.as_os_str().to_owned(),
        ])
    };
    let supervised = |name: String, arg0: &str, command, log: PathBuf| Supervised {
        name,
        arg0: arg0.into(),
        command,
        threads: 1,
        log,
        child: None,
        restarts: 0,
        budget: RestartBudget::of(&config.run),
        restart_at: None,
        // No learner on an actor host: its actors use every core.
        pin: None,
    };
    let mut bridge_cmd = vec![
        exe.as_os_str().to_owned(),
        os("child-bridge"),
        os("connect"),
    ];
    process_args(&mut bridge_cmd);
    bridge_cmd.extend([
        os("--remote-run"),
        os(&hello.run_id),
        os("--endpoint"),
        os(&opts.connect),
        os("--stopped-marker"),
        stopped.clone().into_os_string(),
        os("--ledger"),
        dir.ledger().join("bridge.bin").into_os_string(),
    ]);
    let mut children = vec![supervised(
        "bridge".into(),
        "alsac-bridge",
        bridge_cmd,
        dir.logs().join("bridge.log"),
    )];
    for a in &ids {
        let mut cmd = vec![exe.as_os_str().to_owned(), os("child-actor")];
        process_args(&mut cmd);
        cmd.extend([
            os("--actor"),
            os(&a.to_string()),
            os("--urdf"),
            urdf.as_os_str().to_owned(),
            os("--ledger"),
            dir.ledger().join(format!("actor-{a}.bin")).into_os_string(),
            os("--await-weights"),
        ]);
        children.push(supervised(
            format!("actor-{a}"),
            "alsac-actor",
            cmd,
            dir.logs().join(format!("actor-{a}.log")),
        ));
    }
    for c in &mut children {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        c.spawn()?;
    }
    write_pids(&dir, &children);

    // The host does not know the run's total: a status line every 10 s, terminal or not.
    let progress = crate::progress::ProgressOutput::Lines;
    let mut episodes = 0u64;
    let mut recent: VecDeque<(f32, f32)> = VecDeque::new();
    let mut last_progress = Instant::now();
    let mut failure: Option<String> = None;
    while !stop.load(Ordering::Relaxed) && !stopped.exists() && failure.is_none() {
        std::thread::sleep(Duration::from_millis(50));
        let tended = tend(
            &mut children,
            &progress,
            |c| c.name == "bridge" && stopped.exists(),
            |_| {},
        )?;
        failure = tended.failure;
        if tended.respawned {
            write_pids(&dir, &children);
        }
        episodes_in.drain(usize::MAX, |_, s: &EpisodeSummary| {
            episodes += 1;
            recent.push_back((s.success_rate, s.safety_rate));
            if recent.len() > 20 {
                recent.pop_front();
            }
        })?;
        if last_progress.elapsed() >= progress.period() {
            last_progress = Instant::now();
            let n = recent.len().max(1) as f32;
            let success = 100.0 * recent.iter().map(|r| r.0).sum::<f32>() / n;
            let safety = 100.0 * recent.iter().map(|r| r.1).sum::<f32>() / n;
            progress.note(&format!(
                "alsac actors: {episodes} episodes | success {success:.1}% safety {safety:.1}% (last 20) | run {} via {}",
                hello.run_id, opts.connect
            ));
        }
    }
    let stopped_by_learner = stopped.exists();
    // Actors first (their last batches reach the bridge), then the bridge (it sends them).
    let grace = Duration::from_secs(20);
    let (mut bridge, mut actor_children): (Vec<Supervised>, Vec<Supervised>) =
        children.into_iter().partition(|c| c.name == "bridge");
    stop_group(&mut actor_children, grace);
    stop_group(&mut bridge, grace);
    let children: Vec<Supervised> = bridge.into_iter().chain(actor_children).collect();
    let transitions = account(&dir, &ids);
    let outcome = ActorsOutcome {
        transitions,
        run_dir: dir.root.clone(),
        remote_run: hello.run_id.clone(),
        actor_ids: ids,
        episodes,
        stopped_by_learner,
        restarts: children
            .iter()
            .map(|c| (c.name.clone(), c.restarts))
            .collect(),
        bridge: children
            .iter()
            .find(|c| c.name == "bridge")
            .and_then(|c| last_json_line(&c.log)),
    };
    fs::write(
        dir.root.join("summary.json"),
        serde_json::to_string_pretty(&outcome)?,
    )
    .ok();
    if let Some(f) = failure {
        bail!("{f}");
    }
    Ok(outcome)
}
