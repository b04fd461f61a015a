//! `alsac bench`'s subcommands: their arguments and what each runs.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Subcommand;

/// What `alsac bench` measures.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment steps per second with a random policy (one core).
    Env {
        /// Environments in the VecEnv.
        #[arg(long, default_value_t = 1)]
        envs: usize,
        /// Seconds to run.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Also write `{"env_steps_per_sec": N, "envs": E}` here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Config file (TOML); default: the embedded paper defaults.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Replay table insert and sample rates (one core).
    Replay {
        /// Seconds of sampling per sampler.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The learner's updates per second on synthetic batches of the config's shape: SAC with
    /// each encoder (mlp, lstm, attn-lstm) and each thread count, the FLOPs of an update, and
    /// the actors' inference latency at batch 1 and 8.
    Learner {
        /// Config file (TOML); default: the embedded paper defaults.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Only this algorithm, as configured (implies --single).
        #[arg(long, value_enum)]
        algo: Option<crate::train::Algo>,
        /// Measure the config as it is, once (what `bench system` runs), instead of the sweep.
        #[arg(long)]
        single: bool,
        /// Thread counts of the sweep.
        #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 2])]
        threads: Vec<usize>,
        /// `fused` or `candle` (default: the config's `learner.engine`).
        #[arg(long)]
        engine: Option<String>,
        /// `auto`, `bf16` or `fp32`: the fused engine's matrix products (default: the
        /// config's `learner.precision`).
        #[arg(long)]
        precision: Option<String>,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The whole system: collection alone, the standalone learner, then everything.
    System {
        /// Config file (TOML); default: the embedded paper defaults.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The algorithm (sets `learner.algorithm` and `nets.encoder`).
        #[arg(long, value_enum)]
        algo: Option<crate::train::Algo>,
        /// Actor processes.
        #[arg(long)]
        actors: Option<u32>,
        /// Environments per actor.
        #[arg(long)]
        envs_per_actor: Option<u32>,
        /// Seconds each phase is measured (after 5 s of warm-up).
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Standalone-learner / full-system pairs, measured back to back (the median
        /// efficiency is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The bridge between two hosts (two network namespaces on this machine; needs root):
    /// its throughput, the weights' latency, and the whole system with its actors on the
    /// other host against the same actors local.
    Hosts {
        /// The full system's config (default: the embedded paper defaults).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The full system's algorithm (default: sac, whose learner leaves the actors room).
        #[arg(long, value_enum, default_value = "sac")]
        algo: crate::train::Algo,
        /// Actors (publishers in the bridge measurement, actors in the system's).
        #[arg(long, default_value_t = 2)]
        actors: u32,
        /// Transitions each publisher sends through the bridge per repeat.
        #[arg(long, default_value_t = 1_000_000)]
        transitions: u64,
        /// Transitions per message.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Weights versions timed per repeat.
        #[arg(long, default_value_t = 20)]
        versions: u64,
        /// Seconds each collection-alone window is measured.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Seconds each whole-system window (rate limiter on) is measured: the learner holds
        /// collection to about 40 env steps/s there, and the replay's count moves by one
        /// 64-transition batch at a time, a sixth of a 10-second window's count.
        #[arg(long, default_value_t = 40.0)]
        system_seconds: f64,
        /// Repeats of each measurement (medians are reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Only the bridge and the weights, not the full system.
        #[arg(long)]
        bridge_only: bool,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// One side of `bench hosts`, inside a namespace.
    #[command(hide = true)]
    HostsPeer {
        /// The role.
        #[command(subcommand)]
        role: crate::bench::hosts_peer::PeerRole,
    },
    /// Transport throughput and sample round trip between two processes.
    Transport {
        /// Repeats per measurement (the median is reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

impl BenchCommand {
    /// Runs the measurement and prints (and with `--json` writes) its results.
    pub fn run(self) -> Result<()> {
        match self {
            Self::HostsPeer { role } => crate::bench::hosts_peer::peer(&role),
            Self::Hosts {
                config,
                algo,
                actors,
                transitions,
                batch,
                versions,
                seconds,
                system_seconds,
                repeats,
                bridge_only,
                json,
            } => {
                for (flag, s) in [("--seconds", seconds), ("--system-seconds", system_seconds)] {
                    if !(1.0..=600.0).contains(&s) {
                        bail!("{flag} {s}: must lie in 1..=600");
                    }
                }
                let resolve = |algo| {
                    crate::train::resolve_config(&crate::train::TrainOptions {
                        config: config.clone(),
                        algo: Some(algo),
                        ..Default::default()
                    })
                };
                if batch == 0 || batch > 4_096 {
                    bail!("--batch {batch}: must lie in 1..=4096");
                }
                if transitions == 0 || transitions > 100_000_000 {
                    bail!("--transitions {transitions}: must lie in 1..=100000000");
                }
                let opts = crate::bench::hosts::HostsOptions {
                    config: resolve(algo)?,
                    al_sac: resolve(crate::train::Algo::AlSac)?,
                    actors,
                    transitions,
                    batch,
                    versions: versions.clamp(1, 1_000),
                    seconds,
                    system_seconds,
                    repeats,
                    bridge_only,
                };
                let r = crate::bench::hosts::hosts(&opts)?;
                crate::bench::hosts::report(&r, json.as_ref())
            }
            Self::Transport { repeats, json } => {
                let exe = std::env::current_exe().context("locating the alsac binary")?;
                let result = crate::bench::transport(&exe, repeats.max(1))?;
                crate::bench::report_transport(&result, json.as_ref())
            }
            Self::Learner {
                config,
                algo,
                single,
                threads,
                engine,
                precision,
                seconds,
                json,
            } => {
                let single = single || algo.is_some();
                let mut config = crate::train::resolve_config(&crate::train::TrainOptions {
                    config,
                    algo,
                    ..Default::default()
                })?;
                if let Some(engine) = engine {
                    config.learner.engine = match engine.as_str() {
                        "fused" => alsac_common::config::LearnerEngine::Fused,
                        "candle" => alsac_common::config::LearnerEngine::Candle,
                        other => bail!("--engine {other:?}: expected fused or candle"),
                    };
                }
                if let Some(p) = precision {
                    use alsac_common::config::Precision;
                    config.learner.precision = match p.as_str() {
                        "auto" => Precision::Auto,
                        "bf16" => Precision::Bf16,
                        "fp32" => Precision::Fp32,
                        other => bail!("--precision {other:?}: expected auto, bf16 or fp32"),
                    };
                }
                eprintln!(
                    "bench learner: {}",
                    alsac_learner::fused::precision_line(config.learner.precision)
                );
                if !single {
                    let suite = crate::bench::learner::learner_suite(&config, seconds, &threads)?;
                    return crate::bench::learner::report_suite(&suite, json.as_ref());
                }
                let r = crate::bench::learner::learner(&config, seconds)?;
                println!(
                "{}: {:.2} updates/s ({:.1} ms per update, batch {}, K {}, {} threads, {} updates)",
                r.algorithm,
                r.updates_per_sec,
                r.ms_per_update,
                r.batch_size,
                r.history_len,
                r.threads,
                r.updates
            );
                if let (Some(steps), Some(mb)) = (r.env_steps_per_sec, r.minibatch_steps_per_sec) {
                    println!(
                    "  (PPO: an update is one iteration; {steps:.0} env steps/s consumed, {mb:.0} minibatch steps/s)"
                );
                }
                if let Some(path) = json {
                    std::fs::write(&path, serde_json::to_string_pretty(&r)?)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
                Ok(())
            }
            Self::System {
                config,
                algo,
                actors,
                envs_per_actor,
                seconds,
                repeats,
                json,
            } => {
                let config = crate::train::resolve_config(&crate::train::TrainOptions {
                    config,
                    algo,
                    actors,
                    envs_per_actor,
                    ..Default::default()
                })?;
                let r = crate::bench::system::system(&config, seconds, repeats)?;
                crate::bench::system::report_system(&r, json.as_ref())
            }
            Self::Replay { seconds, json } => {
                let result = crate::bench::replay(seconds)?;
                crate::bench::report_replay(&result, json.as_ref())
            }
            Self::Env {
                envs,
                seconds,
                json,
                config,
            } => {
                let config = crate::load_config(config.as_deref())?;
                let result = crate::bench::env(&config, envs.max(1), seconds)?;
                println!(
                    "{:.0} env steps/s ({} envs, one core)",
                    result.env_steps_per_sec, result.envs
                );
                if let Some(path) = json {
                    std::fs::write(&path, serde_json::to_string_pretty(&result)?)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
                Ok(())
            }
        }
    }
}
