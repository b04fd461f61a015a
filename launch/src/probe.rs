//! The transport probe: small peer roles that exercise the services between real processes.
//!
//! `alsac transport-probe <role>` runs one role; the end-to-end tests and `alsac bench
//! transport` start these as child processes. Each role prints one JSON line on stdout.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{
    ActorId, BatchLayout, EnvId, EpisodeId, PolicyVersion, SampleStatus, SenderId, Transition,
    ACTION_DIM, OBS_DIM,
};
use alsac_common::RunId;
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use serde::Serialize;

/// One peer role.
#[derive(Debug, Clone, Subcommand)]
pub enum ProbeRole {
    /// Publish `count` transitions as actor `sender`, in batches of `batch`, as fast as possible.
    Publish {
        /// Run id (selects the services and the iceoryx2 prefix).
        #[arg(long)]
        run: String,
        /// Actor id to send as.
        #[arg(long, default_value_t = 0)]
        sender: u32,
        /// Transitions to send.
        #[arg(long)]
        count: u64,
        /// Transitions per message.
        #[arg(long, default_value_t = 1)]
        batch: usize,
        /// The services as this config sizes them (default: the probe topology).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
    },
    /// Publish one batch, print `{"ready":true}`, then stay alive until killed.
    Linger {
        /// Run id.
        #[arg(long)]
        run: String,
        /// Actor id to send as.
        #[arg(long, default_value_t = 0)]
        sender: u32,
    },
    /// Receive until `senders * count` transitions arrived, checking order per sender.
    Subscribe {
        /// Run id.
        #[arg(long)]
        run: String,
        /// Transitions expected from each sender.
        #[arg(long)]
        count: u64,
        /// Senders expected.
        #[arg(long, default_value_t = 1)]
        senders: u32,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 60)]
        timeout_secs: u64,
    },
    /// Answer sample requests with batches of `history` K until `requests` were answered.
    ServeSamples {
        /// Run id.
        #[arg(long)]
        run: String,
        /// History length K of the batches.
        #[arg(long, default_value_t = 4)]
        history: usize,
        /// Requests to answer before exiting.
        #[arg(long)]
        requests: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 60)]
        timeout_secs: u64,
    },
}

/// What `subscribe` reports.
#[derive(Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct SubscribeReport {
    /// Transitions received in total.
    pub received: u64,
    /// Transitions per sender id.
    pub per_sender: BTreeMap<u32, u64>,
    /// Messages whose sequence number or step was not the next expected one.
    pub out_of_order: u64,
    /// Messages rejected by header validation.
    pub rejected: u64,
    /// Seconds from the first to the last message.
    pub seconds: f64,
    /// Messages received.
    pub messages: u64,
}

/// The services of a probe run: the default topology with room for a few senders.
pub fn probe_topology() -> Topology {
    let mut config = RunConfig::default();
    config.run.actors = 4;
    Topology::new(&config)
}

/// Opens the probe's transport for `run` as `process`.
pub fn probe_transport(run: &str, process: &str) -> Result<Transport> {
    let run = RunId::new(run).with_context(|| format!("run id {run:?}"))?;
    Ok(Transport::connect(
        &run,
        probe_topology(),
        Duration::from_secs(60),
        process,
    )?)
}

/// The `i`-th transition a probe sender emits: its step index and first float are `i`.
pub fn probe_transition(sender: u32, i: u64) -> Transition {
    let mut t = Transition {
        actor: ActorId(sender),
        env: EnvId(0),
        episode: EpisodeId(i / 100),
        step: i as u32,
        policy_version: PolicyVersion(1),
        ..Transition::default()
    };
    t.obs[0] = i as f32;
    t.next_obs[0] = i as f32 + 1.0;
    t.reward = -(i as f32);
    t.truncated = u8::from(i % 100 == 99);
    t
}

/// Runs one role to completion.
pub fn run(role: ProbeRole) -> Result<()> {
    match role {
        ProbeRole::Publish {
            run,
            sender,
            count,
            batch,
            config,
        } => publish(&run, sender, count, batch, config.as_deref()),
        ProbeRole::Linger { run, sender } => linger(&run, sender),
        ProbeRole::Subscribe {
            run,
            count,
            senders,
            timeout_secs,
        } => {
            let report = subscribe(&run, count, senders, Duration::from_secs(timeout_secs))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        ProbeRole::ServeSamples {
            run,
            history,
            requests,
            timeout_secs,
        } => serve_samples(&run, history, requests, Duration::from_secs(timeout_secs)),
    }
}

fn publish(
    run: &str,
    sender: u32,
    count: u64,
    batch: usize,
    config: Option<&std::path::Path>,
) -> Result<()> {
    let process = format!("probe-pub-{sender}");
    let transport = match config {
        None => probe_transport(run, &process)?,
        Some(path) => {
            let config = RunConfig::from_toml_file(path)?;
            let run = RunId::new(run).with_context(|| format!("run id {run:?}"))?;
            Transport::connect(
                &run,
                Topology::new(&config),
                Duration::from_secs(60),
                &process,
            )?
        }
    };
    let mut publisher = transport.transitions_publisher(SenderId::actor(ActorId(sender)))?;
    let batch = batch.max(1);
    let mut buffer = Vec::with_capacity(batch);
    let start = Instant::now();
    let mut i = 0;
    while i < count {
        buffer.clear();
        let n = (count - i).min(batch as u64);
        buffer.extend((i..i + n).map(|k| probe_transition(sender, k)));
        publisher.publish(&buffer)?;
        i += n;
    }
    let seconds = start.elapsed().as_secs_f64();
    publisher.close(Duration::from_millis(300))?;
    println!(
        "{}",
        serde_json::json!({"sent": count, "seconds": seconds, "batch": batch})
    );
    Ok(())
}

fn linger(run: &str, sender: u32) -> Result<()> {
    let transport = probe_transport(run, &format!("probe-linger-{sender}"))?;
    let mut publisher = transport.transitions_publisher(SenderId::actor(ActorId(sender)))?;
    let batch: Vec<_> = (0..10).map(|k| probe_transition(sender, k)).collect();
    publisher.publish(&batch)?;
    println!("{}", serde_json::json!({"ready": true}));
    loop {
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Receives `senders * count` transitions and checks that each sender's arrive in order.
pub fn subscribe(
    run: &str,
    count: u64,
    senders: u32,
    timeout: Duration,
) -> Result<SubscribeReport> {
    let transport = probe_transport(run, "probe-sub")?;
    let mut subscriber = transport.transitions_subscriber()?;
    println!("{}", serde_json::json!({"subscribed": true}));
    let expected = count * senders as u64;
    let mut report = SubscribeReport {
        received: 0,
        per_sender: BTreeMap::new(),
        out_of_order: 0,
        rejected: 0,
        seconds: 0.0,
        messages: 0,
    };
    let mut next_seq: BTreeMap<u32, u64> = BTreeMap::new();
    let mut next_step: BTreeMap<u32, u64> = BTreeMap::new();
    let start = Instant::now();
    let mut first: Option<Instant> = None;
    let mut last = Instant::now();
    while report.received < expected {
        let got = subscriber.drain(usize::MAX, |header, batch| {
            let sender = header.sender.0;
            let seq = next_seq.entry(sender).or_insert(0);
            if header.seq != *seq {
                report.out_of_order += 1;
            }
            *seq = header.seq + 1;
            let step = next_step.entry(sender).or_insert(0);
            for t in batch {
                if t.step as u64 != *step || t.obs[0] != *step as f32 {
                    report.out_of_order += 1;
                }
                *step = t.step as u64 + 1;
            }
            *report.per_sender.entry(sender).or_insert(0) += batch.len() as u64;
            report.received += batch.len() as u64;
            report.messages += 1;
        })?;
        if got > 0 {
            first.get_or_insert_with(Instant::now);
            last = Instant::now();
        } else {
            if start.elapsed() > timeout {
                break;
            }
            std::hint::spin_loop();
        }
    }
    report.rejected = subscriber.rejected();
    report.seconds = first.map_or(0.0, |f| (last - f).as_secs_f64());
    Ok(report)
}

fn serve_samples(run: &str, history: usize, requests: u64, timeout: Duration) -> Result<()> {
    let transport = probe_transport(run, "probe-replay")?;
    let mut server = transport.sample_server()?;
    println!("{}", serde_json::json!({"serving": true}));
    let start = Instant::now();
    let mut answered = 0;
    // A fixed source table, so the copy into shared memory costs what the real server's does.
    let source: Vec<f32> = (0..(4096 * (history + 1) * OBS_DIM))
        .map(|i| i as f32)
        .collect();
    while answered < requests {
        let Some(active) = server.receive()? else {
            if start.elapsed() > timeout {
                bail!("served {answered} of {requests} requests before the timeout");
            }
            std::hint::spin_loop();
            continue;
        };
        let b = active.request().batch_size as usize;
        if b == 0 || b > 4096 {
            server.respond_status(active, SampleStatus::BadRequest, 0, 0)?;
        } else {
            let layout = BatchLayout {
                batch_size: b,
                history_len: history,
                obs_dim: OBS_DIM,
                action_dim: ACTION_DIM,
            };
            server.respond_batch(active, layout, 4096, 0, PolicyVersion(0), |cols| {
                cols.states.copy_from_slice(&source[..cols.states.len()]);
                cols.mask.fill(1.0);
                cols.weights.fill(1.0);
                for (i, k) in cols.keys.iter_mut().enumerate() {
                    *k = i as u64;
                }
            })?;
        }
        answered += 1;
    }
    Ok(())
}
