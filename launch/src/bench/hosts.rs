//! `alsac bench hosts`: the bridge between two hosts (issue 18), over a real network stack.
//!
//! Two network namespaces joined by a veth pair stand for the learner host and an actor host
//! ([`crate::netns`]); each host runs in a mount namespace with a private `/dev/shm` and
//! `/tmp/iceoryx2`, so the network is the only path between them. Three measurements:
//! - **bridge throughput**: on the actor host, `actors` probe publishers (real processes, as
//!   the actors would be) send synthetic transitions in batches into the local `transitions`
//!   service, and the real `alsac child-bridge connect` carries them to the real
//!   `child-bridge listen` on the learner host, which publishes them into that host's
//!   `transitions` service; a subscriber there counts them, checks their order per actor, and
//!   times first to last;
//! - **weights latency**: then the learner host publishes weights of the AL-SAC actor's size
//!   (a real safetensors export) every 100 ms; the actor host notes when each version comes
//!   out of its local `weights` service. Both hosts share this machine's clock, so the
//!   difference of the two wall-clock times is the latency;
//! - **the whole system**: replay, learner and 2 actors on the learner host (local), then
//!   replay, learner and the bridge there with the same actors on the actor host, joined with
//!   `alsac actors --connect` (remote); each measured like `bench system`'s full phase.
//!
//! The peer roles run inside the namespaces as `alsac bench hosts-peer ROLE`
//! ([`super::hosts_peer`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use alsac_common::config::{RemoteConfig, RunConfig};
use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;

use super::hosts_peer::{os, stop, ActorBridgeReport, LearnerBridgeReport};
use crate::netns::{Hosts, LEARNER_ADDR};
use crate::supervisor::stdout_lines;

/// The port the learner host's bridge listens on.
const PORT: u16 = 7447;

/// What `alsac bench hosts` measures.
#[derive(Debug, Clone, Serialize)]
pub struct HostsBench {
    /// Median over the repeats: transitions per second from the actor host's services into
    /// the learner host's.
    pub bridge_transitions_per_sec: f64,
    /// Every repeat's.
    pub bridge_repeats: Vec<f64>,
    /// The same in MB/s of transition payload.
    pub bridge_mb_per_sec: f64,
    /// Transitions per repeat (all actors) and per message.
    pub bridge_transitions: u64,
    /// Transitions per message.
    pub bridge_batch: usize,
    /// The full system with its actors local: median env steps/s that reached the learner
    /// host's replay (its stored transitions per second; episode ends are too few in a window
    /// for a count of their steps, and remote actors run ahead by their queues).
    pub local_env_steps_per_sec: f64,
    /// The same actors on the actor host: median env steps/s stored, likewise.
    pub remote_env_steps_per_sec: f64,
    /// Every repeat's (local, remote).
    pub system_repeats: Vec<(f64, f64)>,
    /// Actors and replay alone (the rate limiter off, no learner): (local, remote) medians of
    /// env steps/s, where the actors, not the learner, set the pace.
    pub collection_env_steps_per_sec: (f64, f64),
    /// Every repeat's (local, remote) collection.
    pub collection_repeats: Vec<(f64, f64)>,
    /// Every collection repeat's (local, remote) CPU, percent of one core per process over
    /// the window; the remote side's `remote-*` processes run on the actor host.
    pub collection_cpu: Vec<(CpuShares, CpuShares)>,
    /// The full system's updates/s, (local, remote) medians.
    pub updates_per_sec: (f64, f64),
    /// Median publication-to-arrival time of the weights, ms.
    pub weights_latency_ms: f64,
    /// Its 90th percentile.
    pub weights_latency_p90_ms: f64,
    /// Weights versions timed (all repeats).
    pub weights_samples: usize,
    /// Bytes of one weights message (the AL-SAC actor's safetensors).
    pub weights_bytes: usize,
    /// The full system's algorithm and encoder.
    pub algorithm: String,
    /// Actors.
    pub actors: u32,
    /// Seconds each whole-system window was measured.
    pub seconds: f64,
    /// Seconds each collection-alone window was measured.
    pub collection_seconds: f64,
}

/// Percent of one core per process over a window, by the process's name.
pub type CpuShares = Vec<(String, f64)>;

/// `shares` with the actors summed (`actors 2x 93%`, `remote-actors ...`), one line.
fn cpu_summary(shares: &[(String, f64)]) -> String {
    let mut parts: Vec<String> = Vec::new();
    for prefix in ["actor-", "remote-actor-"] {
        let actors: Vec<f64> = shares
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, c)| *c)
            .collect();
        if !actors.is_empty() {
            parts.push(format!(
                "{}s {:.0}% ({} processes)",
                prefix.trim_end_matches('-'),
                actors.iter().sum::<f64>(),
                actors.len()
            ));
        }
    }
    for (n, c) in shares {
        if !n.starts_with("actor-") && !n.starts_with("remote-actor-") {
            parts.push(format!("{n} {c:.0}%"));
        }
    }
    let total: f64 = shares.iter().map(|(_, c)| c).sum();
    format!("{}; all {total:.0}%", parts.join(", "))
}

/// What `alsac bench hosts` was asked.
#[derive(Debug, Clone)]
pub struct HostsOptions {
    /// The full system's config (the algorithm, the actors' envs).
    pub config: RunConfig,
    /// The AL-SAC config whose actor sets the weights' size.
    pub al_sac: RunConfig,
    /// Actors (publishers in the bridge measurement, actors in the system's).
    pub actors: u32,
    /// Transitions each publisher sends per repeat.
    pub transitions: u64,
    /// Transitions per message.
    pub batch: usize,
    /// Weights versions per repeat.
    pub versions: u64,
    /// Seconds per collection-alone window.
    pub seconds: f64,
    /// Seconds per whole-system window (rate limiter on).
    pub system_seconds: f64,
    /// Repeats of each measurement.
    pub repeats: usize,
    /// Skip the full system (only the bridge and the weights).
    pub bridge_only: bool,
}

/// A child on one host whose stdout lines are read on a thread.
struct Peer {
    what: String,
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Peer {
    fn spawn(what: &str, mut cmd: Command, stderr: &Path) -> Result<Self> {
        let err = std::fs::File::create(stderr)
            .with_context(|| format!("creating {}", stderr.display()))?;
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {what}"))?;
        let lines = stdout_lines(&mut child).context("a peer's stdout")?;
        Ok(Self {
            what: what.into(),
            child,
            lines,
        })
    }

    /// The next stdout line that is a JSON object.
    fn json<T: serde::de::DeserializeOwned>(&mut self, timeout: Duration, log: &Path) -> Result<T> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) if line.trim_start().starts_with('{') => {
                    return serde_json::from_str(&line)
                        .with_context(|| format!("{}'s report {line:?}", self.what));
                }
                Ok(_) => {}
                Err(_) => bail!(
                    "{} gave no report within {} s; its log {}:\n{}",
                    self.what,
                    timeout.as_secs(),
                    log.display(),
                    tail(log)
                ),
            }
        }
    }

    fn terminate(&mut self) {
        stop(&mut self.child);
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        self.terminate();
    }
}

fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}

fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    values[((values.len() - 1) as f64 * q).round() as usize]
}

/// The AL-SAC actor's weights as the learner would publish them.
fn al_sac_weights(config: &RunConfig) -> Result<Vec<u8>> {
    use alsac_learner::Algorithm;
    let sac = alsac_learner::sac::Sac::new(&config.learner, &config.nets, 0)
        .map_err(|e| anyhow!("building the AL-SAC actor: {e}"))?;
    Ok(alsac_common::nets::export_safetensors(sac.policy_vars())?)
}

/// Runs every measurement.
pub fn hosts(opts: &HostsOptions) -> Result<HostsBench> {
    if opts.actors == 0 || opts.actors > 64 {
        bail!("--actors {}: must lie in 1..=64", opts.actors);
    }
    let hosts = Hosts::create("b").map_err(|why| {
        anyhow!("bench hosts needs two network namespaces (root and `ip`), and cannot make them here: {why}")
    })?;
    let dir = std::env::temp_dir().join(format!("alsac-bench-hosts-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let exe = std::env::current_exe().context("locating the alsac binary")?;
    let endpoint = format!("tcp/{LEARNER_ADDR}:{PORT}");
    let weights = al_sac_weights(&opts.al_sac)?;
    let weights_path = dir.join("al-sac-actor.safetensors");
    std::fs::write(&weights_path, &weights)?;

    let mut rates = Vec::new();
    let mut latencies = Vec::new();
    for r in 0..opts.repeats.max(1) {
        let rep = dir.join(format!("bridge-{r}"));
        std::fs::create_dir_all(&rep)?;
        let run = crate::unique_run_id("bench-hb");
        let mut learner_config = RunConfig::default();
        learner_config.run.actors = 0;
        learner_config.remote = RemoteConfig {
            listen: Some(endpoint.clone()),
            actors: opts.actors,
            ..RemoteConfig::default()
        };
        let learner_toml = rep.join("learner.toml");
        std::fs::write(&learner_toml, learner_config.to_toml_string()?)?;
        let mut cmd = hosts.command(&hosts.learner, &exe);
        cmd.args([
            "bench",
            "hosts-peer",
            "learner-bridge",
            "--run",
            run.as_str(),
        ])
        .args([os("--config"), learner_toml.into_os_string()])
        .args([os("--dir"), rep.clone().into_os_string()])
        .args(["--count", &opts.transitions.to_string()])
        .args(["--senders", &opts.actors.to_string()])
        .args([os("--weights"), weights_path.clone().into_os_string()])
        .args(["--versions", &opts.versions.to_string()]);
        let learner_log = rep.join("learner-peer.log");
        let mut learner = Peer::spawn("the learner host", cmd, &learner_log)?;
        let _: serde_json::Value = learner.json(Duration::from_secs(60), &learner_log)?;
        let mut cmd = hosts.command(&hosts.actor, &exe);
        cmd.args([
            "bench",
            "hosts-peer",
            "actor-bridge",
            "--endpoint",
            &endpoint,
        ])
        .args(["--actors", &opts.actors.to_string()])
        .args(["--count", &opts.transitions.to_string()])
        .args(["--batch", &opts.batch.to_string()])
        .args([os("--dir"), rep.clone().into_os_string()])
        .args(["--versions", &opts.versions.to_string()]);
        let actor_log = rep.join("actor-peer.log");
        let mut actor = Peer::spawn("the actor host", cmd, &actor_log)?;
        let l: LearnerBridgeReport = learner.json(Duration::from_secs(300), &learner_log)?;
        let a: ActorBridgeReport = actor.json(Duration::from_secs(120), &actor_log)?;
        let expected = opts.transitions * u64::from(opts.actors);
        if l.received != expected || l.out_of_order != 0 || a.sent != expected {
            bail!(
                "the bridge lost or reordered transitions: {} sent, {} received, {} out of order \
                 (logs in {})",
                a.sent,
                l.received,
                l.out_of_order,
                rep.display()
            );
        }
        let rate = l.received as f64 / l.seconds.max(1e-9);
        eprintln!(
            "bench hosts: bridge repeat {}: {:.0} transitions/s ({} in {:.2} s)",
            r + 1,
            rate,
            l.received,
            l.seconds
        );
        rates.push(rate);
        let published: BTreeMap<u64, u128> = l.weights_published.into_iter().collect();
        for (v, at) in a.weights_received {
            if let Some(p) = published.get(&v) {
                latencies.push(at.saturating_sub(*p) as f64 / 1e6);
            }
        }
    }
    if latencies.len() < opts.versions as usize / 2 {
        bail!(
            "only {} of {} weights versions reached the actor host (logs in {})",
            latencies.len(),
            opts.versions * opts.repeats as u64,
            dir.display()
        );
    }

    let mut system_repeats = Vec::new();
    let mut collection_repeats = Vec::new();
    let mut collection_cpu = Vec::new();
    let mut updates = Vec::new();
    if !opts.bridge_only {
        for r in 0..opts.repeats.max(1) {
            let d = dir.join(format!("system-{r}"));
            let (local, remote) = system_pair(&hosts, &exe, opts, &d, false)?;
            eprintln!(
                "bench hosts: system repeat {}: local {:.0} env steps/s, remote {:.0}",
                r + 1,
                local.stored_transitions_per_sec,
                remote.stored_transitions_per_sec
            );
            system_repeats.push((
                local.stored_transitions_per_sec,
                remote.stored_transitions_per_sec,
            ));
            updates.push((local.updates_per_sec, remote.updates_per_sec));
            let d = dir.join(format!("collection-{r}"));
            let (local, remote) = system_pair(&hosts, &exe, opts, &d, true)?;
            eprintln!(
                "bench hosts: collection repeat {}: local {:.0} env steps/s, remote {:.0}",
                r + 1,
                local.stored_transitions_per_sec,
                remote.stored_transitions_per_sec
            );
            collection_repeats.push((
                local.stored_transitions_per_sec,
                remote.stored_transitions_per_sec,
            ));
            collection_cpu.push((local.cpu_percent, remote.cpu_percent));
        }
    }
    let mut cl: Vec<f64> = collection_repeats.iter().map(|p| p.0).collect();
    let mut cr: Vec<f64> = collection_repeats.iter().map(|p| p.1).collect();
    let mut locals: Vec<f64> = system_repeats.iter().map(|p| p.0).collect();
    let mut remotes: Vec<f64> = system_repeats.iter().map(|p| p.1).collect();
    let mut ul: Vec<f64> = updates.iter().map(|p| p.0).collect();
    let mut ur: Vec<f64> = updates.iter().map(|p| p.1).collect();
    let bridge = quantile(&mut rates.clone(), 0.5);
    let _ = std::fs::remove_dir_all(&dir);
    drop(hosts);
    Ok(HostsBench {
        bridge_transitions_per_sec: bridge,
        bridge_repeats: rates,
        bridge_mb_per_sec: bridge * std::mem::size_of::<alsac_common::wire::Transition>() as f64
            / 1e6,
        bridge_transitions: opts.transitions * u64::from(opts.actors),
        bridge_batch: opts.batch,
        local_env_steps_per_sec: quantile(&mut locals, 0.5),
        remote_env_steps_per_sec: quantile(&mut remotes, 0.5),
        system_repeats,
        collection_env_steps_per_sec: (quantile(&mut cl, 0.5), quantile(&mut cr, 0.5)),
        collection_repeats,
        collection_cpu,
        updates_per_sec: (quantile(&mut ul, 0.5), quantile(&mut ur, 0.5)),
        weights_latency_ms: quantile(&mut latencies.clone(), 0.5),
        weights_latency_p90_ms: quantile(&mut latencies.clone(), 0.9),
        weights_samples: latencies.len(),
        weights_bytes: weights.len(),
        algorithm: format!(
            "{:?}/{:?}",
            opts.config.learner.algorithm, opts.config.nets.encoder
        )
        .to_lowercase(),
        actors: opts.actors,
        seconds: opts.system_seconds,
        collection_seconds: opts.seconds,
    })
}

/// One local and one remote full-system window, back to back.
fn system_pair(
    hosts: &Hosts,
    exe: &Path,
    opts: &HostsOptions,
    dir: &Path,
    collection: bool,
) -> Result<(super::system::Phase, super::system::Phase)> {
    std::fs::create_dir_all(dir)?;
    let endpoint = format!("tcp/{LEARNER_ADDR}:{PORT}");
    let mut config = opts.config.clone();
    config.env.urdf = crate::tools::resolve_asset(&config.env.urdf).context("env.urdf")?;
    config.replay.snapshot_interval_secs = 0;
    config.learner.checkpoint_every_secs = 1_000_000;
    config.learner.checkpoint_every_updates = u64::MAX / 2;
    config.run.actors = opts.actors;
    if collection {
        // No learner samples, so a rate limiter would hold every insert after the first.
        config.replay.samples_per_insert = 0.0;
    }
    let local_toml = dir.join("local.toml");
    std::fs::write(&local_toml, config.to_toml_string()?)?;
    let mut remote = config.clone();
    remote.run.actors = 0;
    remote.remote = RemoteConfig {
        listen: Some(endpoint.clone()),
        actors: opts.actors,
        ..RemoteConfig::default()
    };
    let remote_toml = dir.join("remote.toml");
    std::fs::write(&remote_toml, remote.to_toml_string()?)?;
    // The remote actors must join and start before the window: a longer warm-up for both.
    let warmup = "12";
    let window = if collection {
        opts.seconds
    } else {
        opts.system_seconds
    };
    let seconds = window.to_string();
    let actor_host_dir = dir.join("actor-host");
    let system = |toml: &Path, sub: &str| -> Result<Peer> {
        let mut cmd = hosts.command(&hosts.learner, exe);
        cmd.args(["bench", "hosts-peer", "system", "--warmup-secs", warmup])
            .args(["--seconds", &seconds])
            .args(collection.then_some("--collection"))
            .args([os("--config"), toml.as_os_str().to_owned()])
            .args([os("--dir"), dir.join(sub).into_os_string()]);
        if sub == "remote" {
            // The actor host's launcher writes its children's pids there: their CPU too.
            cmd.args([
                os("--other-pids"),
                actor_host_dir.join("pids").into_os_string(),
            ]);
        }
        Peer::spawn(
            &format!("the {sub} system"),
            cmd,
            &dir.join(format!("{sub}.log")),
        )
    };
    let patience = Duration::from_secs_f64(window + 120.0);
    let mut local = system(&local_toml, "local")?;
    let local_phase: super::system::Phase = local.json(patience, &dir.join("local.log"))?;
    drop(local);
    let mut learner = system(&remote_toml, "remote")?;
    let mut cmd = hosts.command(&hosts.actor, exe);
    cmd.args(["actors", "--connect", &endpoint, "--name", "bench-host"])
        .args(["--actors", &opts.actors.to_string()])
        .args([os("--run-dir"), actor_host_dir.into_os_string()])
        .args(["--patience-secs", "60"]);
    let actor_host = Peer::spawn("the actor host", cmd, &dir.join("actor-host.log"))?;
    let remote_phase: super::system::Phase = learner.json(patience, &dir.join("remote.log"))?;
    drop(learner);
    drop(actor_host);
    Ok((local_phase, remote_phase))
}

/// Prints the results and writes the JSON the issue specifies.
pub fn report(r: &HostsBench, json: Option<&PathBuf>) -> Result<()> {
    println!(
        "bridge: {:.0} transitions/s ({:.0} MB/s) host to host, {} actors, batches of {} \
         (median of {:?})",
        r.bridge_transitions_per_sec,
        r.bridge_mb_per_sec,
        r.actors,
        r.bridge_batch,
        r.bridge_repeats
            .iter()
            .map(|x| x.round())
            .collect::<Vec<_>>()
    );
    println!(
        "weights ({} bytes, the AL-SAC actor): median {:.2} ms, p90 {:.2} ms from publication \
         to the actor host's service ({} versions)",
        r.weights_bytes, r.weights_latency_ms, r.weights_latency_p90_ms, r.weights_samples
    );
    if !r.system_repeats.is_empty() {
        println!(
            "whole system ({}, {} actors, {} s windows): local {:.0} env steps/s, remote {:.0} \
             ({:+.1}%); updates/s {:.2} local, {:.2} remote; pairs {:?}",
            r.algorithm,
            r.actors,
            r.seconds,
            r.local_env_steps_per_sec,
            r.remote_env_steps_per_sec,
            100.0 * (r.remote_env_steps_per_sec / r.local_env_steps_per_sec.max(1e-9) - 1.0),
            r.updates_per_sec.0,
            r.updates_per_sec.1,
            r.system_repeats
                .iter()
                .map(|(a, b)| (a.round(), b.round()))
                .collect::<Vec<_>>()
        );
    }
    if !r.collection_repeats.is_empty() {
        let (l, m) = r.collection_env_steps_per_sec;
        println!(
            "collection alone (limiter off, no learner, {} s windows): local {l:.0} env steps/s, \
             remote {m:.0} ({:+.1}%); pairs {:?}",
            r.collection_seconds,
            100.0 * (m / l.max(1e-9) - 1.0),
            r.collection_repeats
                .iter()
                .map(|(a, b)| (a.round(), b.round()))
                .collect::<Vec<_>>()
        );
    }
    for (i, (l, m)) in r.collection_cpu.iter().enumerate() {
        println!(
            "collection repeat {} CPU (% of one core): local: {}; remote: {}",
            i + 1,
            cpu_summary(l),
            cpu_summary(m)
        );
    }
    if let Some(path) = json {
        let v = serde_json::json!({
            "bridge_transitions_per_sec": r.bridge_transitions_per_sec,
            "local_env_steps_per_sec": r.local_env_steps_per_sec,
            "remote_env_steps_per_sec": r.remote_env_steps_per_sec,
            "weights_latency_ms": r.weights_latency_ms,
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
    fn cpu_summary_sums_each_hosts_actors_and_names_the_rest() {
        let shares: CpuShares = vec![
            ("replay".into(), 10.0),
            ("bridge".into(), 20.0),
            ("remote-bridge".into(), 30.0),
            ("remote-actor-0".into(), 60.0),
            ("remote-actor-1".into(), 70.0),
        ];
        assert_eq!(
            cpu_summary(&shares),
            "remote-actors 130% (2 processes), replay 10%, bridge 20%, remote-bridge 30%; all 190%"
        );
        let local: CpuShares = vec![("actor-0".into(), 90.0), ("actor-1".into(), 95.0)];
        assert_eq!(cpu_summary(&local), "actors 185% (2 processes); all 185%");
    }
}
