//! `alsac bench`: measurements of the system's parts on this machine.
//!
//! `alsac bench transport` measures the iceoryx2 transport between two real processes: this
//! process publishes, a child `alsac transport-probe` receives (or serves sample requests).

pub mod cli;
pub mod hosts;
pub mod hosts_peer;
pub mod learner;
pub mod ppo;
pub mod system;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use alsac_common::wire::{ActorId, PolicyVersion, SampleStatus, SenderId, Transition};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::probe::{self, SubscribeReport};
use alsac_common::config::{ReplayConfig, SamplerKind};
use alsac_common::wire::{BatchLayout, EnvId, EpisodeId, SampledBatchMut, ACTION_DIM, OBS_DIM};
use alsac_replay::ReplayTable;

/// Throughput of one message shape.
#[derive(Debug, Clone, Serialize)]
pub struct Throughput {
    /// Transitions per message.
    pub batch: usize,
    /// Median over the repeats: transitions per second received.
    pub transitions_per_sec: f64,
    /// The same in megabytes (10^6 bytes) of transition payload per second.
    pub mb_per_sec: f64,
    /// Every repeat's transitions per second.
    pub repeats: Vec<f64>,
}

/// Round trip of a sample request.
#[derive(Debug, Clone, Serialize)]
pub struct RoundTrip {
    /// Transitions per sampled batch.
    pub batch: usize,
    /// History length K (each item holds K + 1 states).
    pub history: usize,
    /// Bytes of one response payload.
    pub response_bytes: usize,
    /// Median request-to-response time, microseconds.
    pub median_us: f64,
    /// 99th percentile, microseconds.
    pub p99_us: f64,
}

/// What `alsac bench transport` measures.
#[derive(Debug, Clone, Serialize)]
pub struct TransportBench {
    /// Single transitions and batches of 64.
    pub throughput: Vec<Throughput>,
    /// The sample request round trip.
    pub sample_round_trip: RoundTrip,
}

fn spawn_probe(
    exe: &Path,
    args: &[String],
) -> Result<(Child, BufReader<std::process::ChildStdout>)> {
    let mut child = Command::new(exe)
        .arg("transport-probe")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} transport-probe", exe.display()))?;
    let stdout = child.stdout.take().context("probe stdout")?;
    Ok((child, BufReader::new(stdout)))
}

fn read_line(reader: &mut BufReader<std::process::ChildStdout>) -> Result<String> {
    let mut line = String::new();
    reader.read_line(&mut line)?;
    if line.is_empty() {
        bail!("the probe exited without answering");
    }
    Ok(line)
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(|a, b| a.total_cmp(b));
    values[values.len() / 2]
}

fn throughput(exe: &Path, batch: usize, count: u64, repeats: usize) -> Result<Throughput> {
    let mut rates = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let run = crate::unique_run_id("bench-tp");
        let (mut child, mut out) = spawn_probe(
            exe,
            &[
                "subscribe".into(),
                "--run".into(),
                run.to_string(),
                "--count".into(),
                count.to_string(),
            ],
        )?;
        read_line(&mut out)?; // subscribed
        let transport = probe::probe_transport(run.as_str(), "bench-pub")?;
        let mut publisher = transport.transitions_publisher(SenderId::actor(ActorId(0)))?;
        let mut buffer: Vec<Transition> = Vec::with_capacity(batch);
        let mut i = 0;
        while i < count {
            buffer.clear();
            let n = (count - i).min(batch as u64);
            buffer.extend((i..i + n).map(|k| probe::probe_transition(0, k)));
            publisher.publish(&buffer)?;
            i += n;
        }
        let report: SubscribeReport = serde_json::from_str(&read_line(&mut out)?)?;
        child.wait()?;
        if report.received != count || report.out_of_order != 0 {
            bail!(
                "the probe received {} of {count} ({} out of order)",
                report.received,
                report.out_of_order
            );
        }
        rates.push(count as f64 / report.seconds.max(1e-9));
    }
    let median_rate = median(&mut rates.clone());
    Ok(Throughput {
        batch,
        transitions_per_sec: median_rate,
        mb_per_sec: median_rate * std::mem::size_of::<Transition>() as f64 / 1e6,
        repeats: rates,
    })
}

fn round_trip(exe: &Path, batch: usize, history: usize, requests: usize) -> Result<RoundTrip> {
    let run = crate::unique_run_id("bench-rtt");
    let warmup = 50;
    let (mut child, mut out) = spawn_probe(
        exe,
        &[
            "serve-samples".into(),
            "--run".into(),
            run.to_string(),
            "--history".into(),
            history.to_string(),
            "--requests".into(),
            (requests + warmup).to_string(),
        ],
    )?;
    read_line(&mut out)?; // serving
    let transport = probe::probe_transport(run.as_str(), "bench-client")?;
    let mut client = transport.sample_client(SenderId::LEARNER)?;
    let mut times = Vec::with_capacity(requests);
    let mut response_bytes = 0;
    for i in 0..requests + warmup {
        let start = Instant::now();
        let response = client.sample(
            batch as u32,
            1.0,
            Duration::ZERO,
            PolicyVersion(0),
            Duration::from_secs(10),
        )?;
        if response.status() != SampleStatus::Ok {
            bail!("sample request answered {:?}", response.status());
        }
        let b = response.batch()?;
        response_bytes = b.layout.byte_len();
        std::hint::black_box(b.states[b.states.len() - 1]);
        drop(response);
        if i >= warmup {
            times.push(start.elapsed().as_secs_f64() * 1e6);
        }
    }
    child.wait()?;
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(RoundTrip {
        batch,
        history,
        response_bytes,
        median_us: times[times.len() / 2],
        p99_us: times[(times.len() * 99) / 100],
    })
}

/// Runs the transport benchmark; `exe` is the `alsac` binary that provides the probe.
pub fn transport(exe: &Path, repeats: usize) -> Result<TransportBench> {
    let throughput = vec![
        throughput(exe, 1, 500_000, repeats)?,
        throughput(exe, 64, 4_000_000, repeats)?,
    ];
    let sample_round_trip = round_trip(exe, 256, 4, 2_000)?;
    Ok(TransportBench {
        throughput,
        sample_round_trip,
    })
}

/// Prints the transport benchmark as a table, and writes JSON to `json` if given.
pub fn report_transport(result: &TransportBench, json: Option<&PathBuf>) -> Result<()> {
    println!(
        "transport, two processes ({} bytes per transition)",
        std::mem::size_of::<Transition>()
    );
    println!("{:>8} {:>18} {:>10}", "batch", "transitions/s", "MB/s");
    for t in &result.throughput {
        println!(
            "{:>8} {:>18.0} {:>10.1}",
            t.batch, t.transitions_per_sec, t.mb_per_sec
        );
    }
    let r = &result.sample_round_trip;
    println!(
        "sample request, batch {} K={} ({} bytes): median {:.1} us, p99 {:.1} us",
        r.batch, r.history, r.response_bytes, r.median_us, r.p99_us
    );
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_string_pretty(result)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Sampled transitions per second by sampler.
#[derive(Debug, Clone, Serialize)]
pub struct SampledRates {
    /// Uniform sampling.
    pub uniform: f64,
    /// Prioritized sampling (sum tree).
    pub prioritized: f64,
}

/// What `alsac bench replay` measures.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayBench {
    /// Transitions inserted per second into a table of the default capacity (10^6).
    pub inserted_transitions_per_sec: f64,
    /// Transitions per second sampled in batches of 256 with K = 4, from a full table.
    pub sampled_transitions_per_sec: SampledRates,
}

fn bench_transition(i: u64) -> Transition {
    let mut t = Transition {
        actor: ActorId((i % 4) as u32),
        env: EnvId(0),
        episode: EpisodeId(i / 400),
        step: ((i / 4) % 100) as u32,
        ..Transition::default()
    };
    t.obs[0] = i as f32;
    t.next_obs[0] = i as f32 + 1.0;
    t
}

/// Inserts the default capacity, then samples for `seconds` with each sampler (one core).
pub fn replay(seconds: f64) -> Result<ReplayBench> {
    let capacity = ReplayConfig::default().capacity;
    let mut inserted = 0.0;
    let mut rates = [0.0; 2];
    for (i, sampler) in [SamplerKind::Uniform, SamplerKind::Prioritized]
        .into_iter()
        .enumerate()
    {
        let config = ReplayConfig {
            sampler,
            min_size: 1,
            ..ReplayConfig::default()
        };
        let mut replay = ReplayTable::new(&config, 256, 1)?;
        let batch: Vec<Transition> = (0..capacity).map(bench_transition).collect();
        let start = Instant::now();
        for t in &batch {
            replay.insert(t);
        }
        if sampler == SamplerKind::Uniform {
            inserted = capacity as f64 / start.elapsed().as_secs_f64();
        }
        drop(batch);
        let layout = BatchLayout {
            batch_size: 256,
            history_len: 4,
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
        };
        let mut storage = vec![0u64; layout.byte_len().div_ceil(8)];
        let start = Instant::now();
        let mut sampled = 0u64;
        while start.elapsed().as_secs_f64() < seconds {
            for _ in 0..16 {
                let bytes = &mut bytemuck::cast_slice_mut(&mut storage)[..layout.byte_len()];
                let cols = SampledBatchMut::parse(layout, bytes)?;
                replay.sample_into(cols, 0.4);
                sampled += 256;
            }
        }
        rates[i] = sampled as f64 / start.elapsed().as_secs_f64();
    }
    Ok(ReplayBench {
        inserted_transitions_per_sec: inserted,
        sampled_transitions_per_sec: SampledRates {
            uniform: rates[0],
            prioritized: rates[1],
        },
    })
}

/// Prints the replay benchmark, and writes JSON to `json` if given.
pub fn report_replay(result: &ReplayBench, json: Option<&PathBuf>) -> Result<()> {
    println!("replay table, one core, capacity 10^6, batches of 256 with K = 4");
    println!(
        "inserted transitions/s:            {:>12.0}",
        result.inserted_transitions_per_sec
    );
    println!(
        "sampled transitions/s, uniform:     {:>12.0}",
        result.sampled_transitions_per_sec.uniform
    );
    println!(
        "sampled transitions/s, prioritized: {:>12.0}",
        result.sampled_transitions_per_sec.prioritized
    );
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_string_pretty(result)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// What `alsac bench env` measures.
#[derive(Debug, Clone, Serialize)]
pub struct EnvBench {
    /// Environment steps per second with a random policy, all environments together.
    pub env_steps_per_sec: f64,
    /// Environments stepped together (one `VecEnv`).
    pub envs: usize,
}

/// Steps a `VecEnv` of `envs` with random actions for `seconds` (one core).
pub fn env(
    config: &alsac_common::config::RunConfig,
    envs: usize,
    seconds: f64,
) -> Result<EnvBench> {
    use alsac_actor::sim::{RobotModel, VecEnv};
    let urdf = crate::tools::resolve_asset(&config.env.urdf).context("env.urdf")?;
    let model = RobotModel::from_file(&urdf)?;
    let mut venv = VecEnv::new(&config.env, &model, envs, config.run.seed, ActorId(0))?;
    let mut rng = alsac_common::rng::Rng::new(1);
    let mut actions = vec![0.0f32; envs * 3];
    let mut steps = 0u64;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for a in actions.iter_mut() {
            *a = rng.next_f64() as f32 * 2.0 - 1.0;
        }
        venv.step(&actions)?;
        steps += envs as u64;
    }
    Ok(EnvBench {
        env_steps_per_sec: steps as f64 / start.elapsed().as_secs_f64(),
        envs,
    })
}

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
    /// `bf16` (the fused engine's products on AMX tiles) or `fp32`.
    #[serde(default)]
    pub precision: String,
    /// FLOPs of one update (matrix products; the fused engine counts them).
    pub flops_per_update: Option<f64>,
    /// Achieved GFLOP/s of the matrix work.
    pub gflops: Option<f64>,
    /// PPO: env steps per second the learner consumes (a rollout per iteration).
    #[serde(default)]
    pub env_steps_per_sec: Option<f64>,
    /// PPO: optimiser steps (minibatches) per second.
    #[serde(default)]
    pub minibatch_steps_per_sec: Option<f64>,
}
