//! The two sides of `alsac bench hosts`, each run inside its namespace as
//! `alsac bench hosts-peer ROLE`: the learner host and the actor host of the bridge
//! measurement, and one full-system window (`bench system`'s phase) on the learner host.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use alsac_common::config::{RemoteConfig, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::PolicyVersion;
use alsac_common::RunId;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// This machine's wall clock in ns since the Unix epoch (both hosts share it).
pub(crate) fn unix_ns() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos())
}

/// An argument.
pub(crate) fn os(s: &str) -> std::ffi::OsString {
    s.into()
}

/// One of the peer roles, run inside a namespace.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum PeerRole {
    /// The learner host of the bridge measurement: `child-bridge listen`, a subscriber that
    /// counts what it publishes, then weights out.
    LearnerBridge {
        /// The learner host's config (0 local actors, `[remote]` with the endpoint).
        #[arg(long)]
        config: PathBuf,
        /// Its run id.
        #[arg(long)]
        run: String,
        /// Where logs and the hosts file go.
        #[arg(long)]
        dir: PathBuf,
        /// Transitions expected from each remote actor.
        #[arg(long)]
        count: u64,
        /// Remote actors.
        #[arg(long)]
        senders: u32,
        /// The weights file to publish.
        #[arg(long)]
        weights: PathBuf,
        /// Weights versions to publish, 100 ms apart.
        #[arg(long)]
        versions: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 120)]
        timeout_secs: u64,
    },
    /// The actor host of the bridge measurement: joins, `child-bridge connect`, probe
    /// publishers, then notes each weights version's arrival.
    ActorBridge {
        /// The learner host's endpoint.
        #[arg(long)]
        endpoint: String,
        /// Publishers (remote actors).
        #[arg(long)]
        actors: u32,
        /// Transitions each publishes.
        #[arg(long)]
        count: u64,
        /// Transitions per message.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Where logs and the config go.
        #[arg(long)]
        dir: PathBuf,
        /// Weights versions to wait for.
        #[arg(long)]
        versions: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 120)]
        timeout_secs: u64,
    },
    /// One full-system window on this host (`bench system`'s full phase; with `[remote]`
    /// listening, the bridge too), printed as JSON.
    System {
        /// The config.
        #[arg(long)]
        config: PathBuf,
        /// Where the phase's logs go.
        #[arg(long)]
        dir: PathBuf,
        /// Seconds measured.
        #[arg(long)]
        seconds: f64,
        /// Seconds of warm-up before.
        #[arg(long)]
        warmup_secs: f64,
        /// Actors and replay only (the rate limiter off), no learner.
        #[arg(long)]
        collection: bool,
        /// A launcher's `pids` file (`<name> <pid>` lines) whose processes' CPU the window
        /// also reports, as `remote-<name>`: the actor host's, which this host did not start.
        #[arg(long)]
        other_pids: Option<PathBuf>,
    },
}

/// What the learner host of the bridge measurement saw.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct LearnerBridgeReport {
    pub received: u64,
    pub per_sender: BTreeMap<u32, u64>,
    pub out_of_order: u64,
    pub seconds: f64,
    /// (version, unix time in ns) of each weights publication.
    pub weights_published: Vec<(u64, u128)>,
    pub bridge: Option<serde_json::Value>,
}

/// What the actor host of the bridge measurement saw.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct ActorBridgeReport {
    pub sent: u64,
    /// (version, unix time in ns) of each weights arrival.
    pub weights_received: Vec<(u64, u128)>,
    pub bridge: Option<serde_json::Value>,
}

/// Runs one peer role.
pub fn peer(role: &PeerRole) -> Result<()> {
    match role {
        PeerRole::LearnerBridge {
            config,
            run,
            dir,
            count,
            senders,
            weights,
            versions,
            timeout_secs,
        } => learner_bridge(
            config,
            run,
            dir,
            (*count, *senders),
            weights,
            *versions,
            Duration::from_secs(*timeout_secs),
        ),
        PeerRole::ActorBridge {
            endpoint,
            actors,
            count,
            batch,
            dir,
            versions,
            timeout_secs,
        } => actor_bridge(
            endpoint,
            (*actors, *count, *batch),
            dir,
            *versions,
            Duration::from_secs(*timeout_secs),
        ),
        PeerRole::System {
            config,
            dir,
            seconds,
            warmup_secs,
            collection,
            other_pids,
        } => {
            let c = RunConfig::from_toml_file(config)?;
            std::fs::create_dir_all(dir)?;
            let phase = super::system::phase(
                config,
                &c,
                dir,
                !collection,
                *seconds,
                Duration::from_secs_f64(*warmup_secs),
                other_pids.as_deref(),
            )?;
            println!("{}", serde_json::to_string(&phase)?);
            Ok(())
        }
    }
}

/// The last JSON line a bridge printed (its report), from its stdout file.
fn bridge_report(path: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
}

fn spawn_bridge(exe: &Path, args: &[std::ffi::OsString], dir: &Path, name: &str) -> Result<Child> {
    let out = std::fs::File::create(dir.join(format!("{name}.out")))?;
    let err = std::fs::File::create(dir.join(format!("{name}.log")))?;
    Command::new(exe)
        .arg("child-bridge")
        .args(args)
        .stdout(out)
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting the {name} bridge"))
}

/// SIGTERM, then at most 30 s for the child to end, then SIGKILL.
pub(crate) fn stop(child: &mut Child) {
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

fn learner_bridge(
    config_path: &Path,
    run: &str,
    dir: &Path,
    (count, senders): (u64, u32),
    weights_path: &Path,
    versions: u64,
    timeout: Duration,
) -> Result<()> {
    let config = RunConfig::from_toml_file(config_path)?;
    let endpoint = config
        .remote
        .listen
        .clone()
        .context("the learner host's config has no [remote] listen")?;
    let run_id = RunId::new(run).with_context(|| format!("run id {run:?}"))?;
    let transport = Transport::connect(
        &run_id,
        Topology::new(&config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "bench-learner-host",
    )?;
    let mut transitions = transport.transitions_subscriber()?;
    let mut weights_out = transport.weights_publisher()?;
    let weights = std::fs::read(weights_path)
        .with_context(|| format!("reading {}", weights_path.display()))?;
    let exe = std::env::current_exe()?;
    let mut bridge = spawn_bridge(
        &exe,
        &[
            os("listen"),
            os("--run"),
            os(run),
            os("--config"),
            config_path.as_os_str().to_owned(),
            os("--endpoint"),
            os(&endpoint),
            os("--hosts-file"),
            dir.join("remote-hosts.json").into_os_string(),
        ],
        dir,
        "listen",
    )?;
    println!("{}", serde_json::json!({"ready": true}));
    let expected = count * u64::from(senders);
    let mut per_sender: BTreeMap<u32, u64> = BTreeMap::new();
    let mut received = 0u64;
    let mut out_of_order = 0u64;
    let (mut first, mut last) = (None, Instant::now());
    let deadline = Instant::now() + timeout;
    while received < expected && Instant::now() < deadline {
        let n = transitions.drain(usize::MAX, |_, items| {
            for t in items {
                let next = per_sender.entry(t.actor.0).or_default();
                if u64::from(t.step) != *next % (1 << 32) {
                    out_of_order += 1;
                }
                *next += 1;
            }
            received += items.len() as u64;
        })?;
        if n > 0 {
            let now = Instant::now();
            first.get_or_insert(now);
            last = now;
        } else {
            std::thread::sleep(Duration::from_micros(100));
        }
    }
    let seconds = first.map_or(0.0, |f| (last - f).as_secs_f64());
    let mut weights_published = Vec::new();
    for v in 1..=versions {
        weights_published.push((v, unix_ns()));
        weights_out.publish(PolicyVersion(v), 0, &weights)?;
        std::thread::sleep(Duration::from_millis(100));
    }
    // Time for the last version to arrive before the bridge goes.
    std::thread::sleep(Duration::from_secs(2));
    stop(&mut bridge);
    let report = LearnerBridgeReport {
        received,
        per_sender,
        out_of_order,
        seconds,
        weights_published,
        bridge: bridge_report(&dir.join("listen.out")),
    };
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

fn actor_bridge(
    endpoint: &str,
    (actors, count, batch): (u32, u64, usize),
    dir: &Path,
    versions: u64,
    timeout: Duration,
) -> Result<()> {
    let hello = alsac_bridge::join::join(
        endpoint,
        &RemoteConfig::default(),
        None,
        "bench-host",
        actors,
        Duration::from_secs(60),
    )?;
    let origin = PathBuf::from(format!("<learner host {endpoint}>"));
    let mut config = RunConfig::from_toml_str(&hello.config_toml, &origin)?;
    config.run.actors = actors;
    config.remote = RemoteConfig::default();
    let config_path = dir.join("actor.toml");
    std::fs::write(&config_path, config.to_toml_string()?)?;
    let local = crate::unique_run_id("bench-ha");
    let transport = Transport::connect(
        &local,
        Topology::new(&config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "bench-actor-host",
    )?;
    let mut weights_in = transport.weights_subscriber()?;
    let exe = std::env::current_exe()?;
    let mut bridge = spawn_bridge(
        &exe,
        &[
            os("connect"),
            os("--run"),
            os(local.as_str()),
            os("--config"),
            config_path.clone().into_os_string(),
            os("--remote-run"),
            os(&hello.run_id),
            os("--endpoint"),
            os(endpoint),
            os("--stopped-marker"),
            dir.join("stopped").into_os_string(),
        ],
        dir,
        "connect",
    )?;
    let mut publishers = Vec::new();
    for a in hello.first_actor..hello.first_actor + actors {
        let log = std::fs::File::create(dir.join(format!("publisher-{a}.log")))?;
        publishers.push(
            Command::new(&exe)
                .args(["transport-probe", "publish", "--run", local.as_str()])
                .args(["--sender", &a.to_string(), "--count", &count.to_string()])
                .args(["--batch", &batch.to_string()])
                .arg("--config")
                .arg(&config_path)
                .stdout(Stdio::null())
                .stderr(log)
                .spawn()
                .context("starting a publisher")?,
        );
    }
    let mut sent = 0;
    let mut weights_received = Vec::new();
    let deadline = Instant::now() + timeout;
    let mut newest = 0u64;
    // Weights arrive only after the transitions; the publishers are waited on meanwhile.
    while Instant::now() < deadline && newest < versions {
        publishers.retain_mut(|p| match p.try_wait() {
            Ok(Some(status)) => {
                if status.success() {
                    sent += count;
                }
                false
            }
            _ => true,
        });
        if let Some(v) = weights_in.latest_weights(|w| w.header.header.policy_version.0)? {
            if v > newest {
                newest = v;
                weights_received.push((v, unix_ns()));
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    for p in &mut publishers {
        if p.wait()?.success() {
            sent += count;
        }
    }
    stop(&mut bridge);
    let report = ActorBridgeReport {
        sent,
        weights_received,
        bridge: bridge_report(&dir.join("connect.out")),
    };
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
