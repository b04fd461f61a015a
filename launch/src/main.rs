//! `alsac`: the one command users run.
//!
//! Over 600 lines: the clap definitions of every subcommand and their dispatch; moving each
//! subcommand's arguments next to its module is the seam.

use std::path::PathBuf;

use alsac_common::config::{embedded_origin, RunConfig};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "alsac",
    version,
    about = "Distributed AL-SAC training of a Panda arm"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train with the embedded default config, or the one given.
    Train {
        /// Config file (TOML); default: the embedded one (SAC, Env1, 2 actors, 2,000 episodes).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The task.
        #[arg(long, value_enum)]
        env: Option<alsac_launch::train::EnvName>,
        /// The algorithm (sets `learner.algorithm` and `nets.encoder`).
        #[arg(long, value_enum)]
        algo: Option<alsac_launch::train::Algo>,
        /// Actor processes.
        #[arg(long)]
        actors: Option<u32>,
        /// Environments per actor.
        #[arg(long)]
        envs_per_actor: Option<u32>,
        /// Stop after this many episodes in total.
        #[arg(long)]
        episodes: Option<u64>,
        /// The run's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// The reward preset: additive (ours, the default), paper or euclidean-sparse.
        #[arg(long, value_parser = parse_reward)]
        reward: Option<alsac_common::config::RewardVariant>,
        /// The run directory (default `runs/<name>`).
        #[arg(long)]
        run_dir: Option<PathBuf>,
    },
    /// Evaluate a policy on fresh episodes: a trained one (deterministic) or a baseline.
    Eval {
        /// A run directory (its newest checkpoint).
        #[arg(long, conflicts_with_all = ["checkpoint", "policy_dir", "policy"])]
        run: Option<PathBuf>,
        /// A checkpoint folder (`<run>/checkpoints/ckpt-...`).
        #[arg(long, conflicts_with_all = ["policy_dir", "policy"])]
        checkpoint: Option<PathBuf>,
        /// A shipped policy folder (`assets/policies/<algo>-<env>/`).
        #[arg(long, conflicts_with = "policy")]
        policy_dir: Option<PathBuf>,
        /// A baseline: random, scripted, apf, apf:GAIN or oracle.
        #[arg(long)]
        policy: Option<String>,
        /// The env config for a baseline (default: the embedded one).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The task (default: the run's, or the config's).
        #[arg(long, value_enum)]
        env: Option<alsac_launch::train::EnvName>,
        /// Episodes.
        #[arg(long, default_value_t = 20)]
        episodes: u64,
        /// Base seed of the scenes (training never draws these scenes).
        #[arg(long, default_value_t = 12345)]
        seed: u64,
        /// Threads sharing the episodes.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Draw episode 0 here (PNG).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Run a grid of training runs (algorithm x env x reward x seed) with their evaluations
    /// and the baselines, resumably, and write its report (Table 2's form).
    Experiment {
        /// The experiment file (TOML), or a shipped preset's name (`table2`: the paper's
        /// Table 2 with every algorithm, both envs, 3 seeds).
        file: PathBuf,
        /// Only rewrite the report from what the runs wrote so far.
        #[arg(long)]
        report_only: bool,
    },
    /// Copy a run's newest policy into a shipped policy folder (`assets/policies/...`).
    ShipPolicy {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// The policy folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Its algorithm's name (sac, lstm-sac, al-sac, td3).
        #[arg(long)]
        algo: String,
        /// How it was trained (the command), for the manifest.
        #[arg(long)]
        trained_by: String,
    },
    /// Continue a stopped or crashed run from its checkpoints and replay snapshot.
    Resume {
        /// The run directory.
        run_dir: PathBuf,
        /// Train the learner from scratch when no checkpoint of the run can be read (it is
        /// refused otherwise).
        #[arg(long)]
        from_scratch: bool,
    },
    /// Inspect configs.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
    /// Measure parts of the system on this machine.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Robot description tools.
    Robot {
        #[command(subcommand)]
        command: RobotCommand,
    },
    /// Environment tools.
    Env {
        #[command(subcommand)]
        command: EnvCommand,
    },
    /// The replay server, as `alsac train` starts it.
    #[command(hide = true)]
    ChildReplay {
        #[command(flatten)]
        common: alsac_launch::children::Common,
        /// Folder for snapshots.
        #[arg(long)]
        snapshot_dir: PathBuf,
    },
    /// The learner, as `alsac train` starts it.
    #[command(hide = true)]
    ChildLearner {
        #[command(flatten)]
        common: alsac_launch::children::Common,
        /// Folder of the checkpoints.
        #[arg(long)]
        checkpoint_dir: PathBuf,
        /// The metrics CSV.
        #[arg(long)]
        metrics: PathBuf,
        /// Stop after this many updates in total.
        #[arg(long)]
        max_updates: Option<u64>,
    },
    /// One actor, as `alsac train` starts it.
    #[command(hide = true)]
    ChildActor {
        #[command(flatten)]
        common: alsac_launch::children::Common,
        /// This actor's id.
        #[arg(long)]
        actor: u32,
        /// The robot description.
        #[arg(long)]
        urdf: Option<PathBuf>,
        /// Stop after this many env steps.
        #[arg(long)]
        max_env_steps: Option<u64>,
    },
    /// A transport peer role (used by the tests and `alsac bench transport`).
    #[command(hide = true)]
    TransportProbe {
        #[command(subcommand)]
        role: alsac_launch::probe::ProbeRole,
    },
}

#[derive(Debug, Subcommand)]
enum RobotCommand {
    /// Print the world pose of every link frame as JSON, the base fixed at the origin.
    Fk {
        /// A serial-arm URDF.
        #[arg(long)]
        urdf: PathBuf,
        /// Joint values, rad (or m), comma separated, one per revolute joint in tree order.
        #[arg(long, allow_hyphen_values = true)]
        q: String,
    },
}

#[derive(Debug, Subcommand)]
enum EnvCommand {
    /// Run episodes, write one CSV row per step, print the episode metrics.
    Rollout {
        /// Config file (TOML); default: the embedded paper defaults.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed of the scene and the policy.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Episodes.
        #[arg(long, default_value_t = 1)]
        episodes: u64,
        /// The policy: random, scripted, apf, apf:GAIN or oracle (trained policies: `alsac eval`).
        #[arg(long, default_value = "random")]
        policy: String,
        /// The CSV file to write.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum ConfigCommand {
    /// Validate a config and print it fully resolved.
    Show {
        /// Config file (TOML); default: the embedded paper defaults.
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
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
        algo: Option<alsac_launch::train::Algo>,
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
        algo: Option<alsac_launch::train::Algo>,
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

fn load(config: Option<&PathBuf>) -> Result<RunConfig> {
    match config {
        Some(path) => Ok(RunConfig::from_toml_file(path)?),
        None => {
            let c = RunConfig::embedded();
            c.validate(embedded_origin())?;
            Ok(c)
        }
    }
}

fn finish(outcome: &alsac_launch::train::RunOutcome) -> Result<()> {
    println!("{}", serde_json::to_string(outcome)?);
    if outcome.interrupted {
        eprintln!(
            "alsac: stopped after {} episodes; continue with `alsac resume {}`",
            outcome.episodes,
            outcome.run_dir.display()
        );
    } else {
        eprintln!(
            "alsac: done, {} episodes; plots in {}",
            outcome.episodes,
            outcome.run_dir.join("plots").display()
        );
        // The run's final policy, deterministic, on scenes training never drew.
        let report = alsac_launch::eval::eval(&alsac_launch::eval::EvalOptions {
            source: alsac_launch::eval::PolicySource::Run(outcome.run_dir.clone()),
            config: None,
            env: None,
            episodes: 50,
            seed: 900_001,
            threads: 2,
            plot: Some(outcome.run_dir.join("plots").join("eval-episode0.png")),
        })?;
        let path = outcome.run_dir.join("eval.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!(
            "alsac: final policy on 50 fresh scenes: success {:.1}%, safety {:.1}%, return {:.1} ({})",
            100.0 * report.success,
            100.0 * report.safety,
            report.episode_return,
            path.display()
        );
    }
    Ok(())
}

fn parse_reward(text: &str) -> Result<alsac_common::config::RewardVariant, String> {
    alsac_common::config::RewardVariant::parse(text)
        .ok_or_else(|| format!("expected additive, paper or euclidean-sparse, got {text:?}"))
}

fn parse_baseline(text: &str) -> Result<alsac_actor::sim::baselines::Baseline> {
    alsac_actor::sim::baselines::Baseline::parse(text).with_context(|| {
        format!("--policy {text:?}: expected random, scripted, apf, apf:GAIN (GAIN >= 0) or oracle")
    })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Train {
            config,
            env,
            algo,
            actors,
            envs_per_actor,
            episodes,
            seed,
            reward,
            run_dir,
        } => {
            let outcome = alsac_launch::train::train(&alsac_launch::train::TrainOptions {
                config,
                env,
                algo,
                actors,
                envs_per_actor,
                episodes,
                seed,
                reward,
                run_dir,
            })?;
            finish(&outcome)
        }
        Command::Eval {
            run,
            checkpoint,
            policy_dir,
            policy,
            config,
            env,
            episodes,
            seed,
            threads,
            plot,
            json,
        } => {
            use alsac_launch::eval::PolicySource;
            let source = match (run, checkpoint, policy_dir, policy) {
                (Some(d), None, None, None) => PolicySource::Run(d),
                (None, Some(c), None, None) => PolicySource::Checkpoint(c),
                (None, None, Some(d), None) => PolicySource::PolicyDir(d),
                (None, None, None, Some(p)) => PolicySource::Baseline(parse_baseline(&p)?),
                _ => bail!("give exactly one of --run, --checkpoint, --policy-dir and --policy"),
            };
            let report = alsac_launch::eval::eval(&alsac_launch::eval::EvalOptions {
                source,
                config,
                env,
                episodes,
                seed,
                threads,
                plot,
            })?;
            alsac_launch::eval::print(&report);
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            Ok(())
        }
        Command::Experiment { file, report_only } => {
            if report_only {
                let exp = alsac_launch::experiment::ExperimentConfig::from_file(&file)?;
                alsac_launch::report::write(&exp, &exp.root())?;
                println!("{}", exp.root().join("report.md").display());
            } else {
                let root = alsac_launch::experiment::run(&file)?;
                println!("{}", root.join("report.md").display());
            }
            Ok(())
        }
        Command::ShipPolicy {
            run,
            out,
            algo,
            trained_by,
        } => {
            alsac_launch::eval::write_policy_dir(&run, &out, &algo, &trained_by)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Resume {
            run_dir,
            from_scratch,
        } => finish(&alsac_launch::train::resume(&run_dir, from_scratch)?),
        Command::Config {
            command: ConfigCommand::Show { config },
        } => {
            print!("{}", load(config.as_ref())?.to_toml_string()?);
            Ok(())
        }
        Command::Bench {
            command: BenchCommand::Transport { repeats, json },
        } => {
            let exe = std::env::current_exe().context("locating the alsac binary")?;
            let result = alsac_launch::bench::transport(&exe, repeats.max(1))?;
            alsac_launch::bench::report_transport(&result, json.as_ref())
        }
        Command::Bench {
            command:
                BenchCommand::Learner {
                    config,
                    algo,
                    single,
                    threads,
                    engine,
                    precision,
                    seconds,
                    json,
                },
        } => {
            let single = single || algo.is_some();
            let mut config =
                alsac_launch::train::resolve_config(&alsac_launch::train::TrainOptions {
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
                let suite =
                    alsac_launch::bench::learner::learner_suite(&config, seconds, &threads)?;
                return alsac_launch::bench::learner::report_suite(&suite, json.as_ref());
            }
            let r = alsac_launch::bench::learner::learner(&config, seconds)?;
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
        Command::Bench {
            command:
                BenchCommand::System {
                    config,
                    algo,
                    actors,
                    envs_per_actor,
                    seconds,
                    repeats,
                    json,
                },
        } => {
            let config = alsac_launch::train::resolve_config(&alsac_launch::train::TrainOptions {
                config,
                algo,
                actors,
                envs_per_actor,
                ..Default::default()
            })?;
            let r = alsac_launch::bench::system::system(&config, seconds, repeats)?;
            alsac_launch::bench::system::report_system(&r, json.as_ref())
        }
        Command::Bench {
            command: BenchCommand::Replay { seconds, json },
        } => {
            let result = alsac_launch::bench::replay(seconds)?;
            alsac_launch::bench::report_replay(&result, json.as_ref())
        }
        Command::Bench {
            command:
                BenchCommand::Env {
                    envs,
                    seconds,
                    json,
                    config,
                },
        } => {
            let config = load(config.as_ref())?;
            let result = alsac_launch::bench::env(&config, envs.max(1), seconds)?;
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
        Command::Robot {
            command: RobotCommand::Fk { urdf, q },
        } => {
            let q = alsac_launch::tools::parse_q(&q)?;
            let report = alsac_launch::tools::forward_kinematics(&urdf, &q)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
        Command::Env {
            command:
                EnvCommand::Rollout {
                    config,
                    seed,
                    episodes,
                    policy,
                    out,
                },
        } => {
            let baseline = parse_baseline(&policy)?;
            let config = load(config.as_ref())?;
            let summaries =
                alsac_launch::tools::rollout(&config, baseline, seed, episodes.max(1), &out)?;
            alsac_launch::tools::print_summaries(&summaries);
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::TransportProbe { role } => alsac_launch::probe::run(role),
        Command::ChildReplay {
            common,
            snapshot_dir,
        } => alsac_launch::children::replay(&common, snapshot_dir),
        Command::ChildLearner {
            common,
            checkpoint_dir,
            metrics,
            max_updates,
        } => alsac_launch::children::learner(&common, checkpoint_dir, metrics, max_updates),
        Command::ChildActor {
            common,
            actor,
            urdf,
            max_env_steps,
        } => alsac_launch::children::actor(&common, actor, urdf, max_env_steps),
    }
}
