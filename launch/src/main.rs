//! `alsac`: the one command users run.
//!
//! The clap definitions of every subcommand and their dispatch; `alsac bench`'s live beside
//! the benchmarks (`alsac_launch::bench::cli`).

use std::path::PathBuf;

use alsac_common::config::RunConfig;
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
        /// Config file (TOML); default: the embedded PPO-Lagrangian one (Env1, 40,000 episodes;
        /// `assets/configs/ppo-lagrangian.toml`), or with an `--algo` other than ppo the
        /// compiled-in defaults (SAC's design, 2,000 episodes).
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
        /// The learner's compute threads (sets `learner.threads`; as many as the cores leaves
        /// none pinned, which suits LSTM-SAC and AL-SAC, whose actors wait on the learner).
        #[arg(long)]
        learner_threads: Option<u32>,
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
        /// Also take actors of other hosts (`alsac actors --connect`) on this endpoint,
        /// `tcp/ADDR:PORT` or `tls/ADDR:PORT`; it listens nowhere else.
        #[arg(long)]
        listen: Option<String>,
        /// Remote actor ids to accept (default 8 when listening).
        #[arg(long)]
        remote_actors: Option<u32>,
    },
    /// Run actors on this host for a learner host's run (`alsac train --listen`).
    Actors {
        /// The learner host's endpoint, `tcp/ADDR:PORT` or `tls/ADDR:PORT`.
        #[arg(long)]
        connect: String,
        /// Actor processes on this host.
        #[arg(long, default_value_t = 2)]
        actors: u32,
        /// Environments per actor (default: the run's).
        #[arg(long)]
        envs_per_actor: Option<u32>,
        /// This host's name; a restarted host with the same name gets its actor ids back
        /// (default: the host name).
        #[arg(long)]
        name: Option<String>,
        /// The learner host's run id (when more than one could answer).
        #[arg(long)]
        run: Option<String>,
        /// A config file whose `[remote]` section (credentials, TLS) this host uses.
        #[arg(long)]
        config: Option<PathBuf>,
        /// This host's run directory (default `runs/remote-<run>-<name>`).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Seconds to wait for the learner host to answer.
        #[arg(long, default_value_t = 60)]
        patience_secs: u64,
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
        /// A run's or checkpoint's online actor, where the learner also kept an averaged one
        /// (`learner.actor_average`; the average is evaluated otherwise).
        #[arg(long, conflicts_with_all = ["policy_dir", "policy"])]
        online_actor: bool,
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
        /// Ship the online actor even where the checkpoint holds an averaged one
        /// (`learner.actor_average`; the average is shipped otherwise).
        #[arg(long)]
        online_actor: bool,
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
        command: alsac_launch::bench::cli::BenchCommand,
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
    ChildReplay(alsac_replay::cli::ReplayArgs),
    /// The learner, as `alsac train` starts it.
    #[command(hide = true)]
    ChildLearner(alsac_learner::cli::LearnerArgs),
    /// One actor, as `alsac train` starts it.
    #[command(hide = true)]
    ChildActor(alsac_actor::cli::ActorArgs),
    /// The bridge to other hosts, as `alsac train --listen` and `alsac actors` start it.
    #[command(hide = true)]
    ChildBridge(alsac_bridge::cli::BridgeArgs),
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

fn load(config: Option<&PathBuf>) -> Result<RunConfig> {
    alsac_launch::load_config(config.map(PathBuf::as_path))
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
            online_actor: false,
        })?;
        let path = outcome.run_dir.join("eval.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!(
            "alsac: final policy{} on 50 fresh scenes: success {:.1}%, safety {:.1}%, return {:.1} ({})",
            if report.averaged_actor {
                " (the averaged actor)"
            } else {
                ""
            },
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
        format!(
            "--policy {text:?}: expected random, scripted, apf, apf:GAIN (GAIN >= 0), oracle, \
             oracle:WEIGHT (WEIGHT >= 0) or oracle:WEIGHT:HORIZON (1 to {} steps)",
            alsac_actor::sim::baselines::MAX_ORACLE_HORIZON
        )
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
            learner_threads,
            episodes,
            seed,
            reward,
            run_dir,
            listen,
            remote_actors,
        } => {
            let outcome = alsac_launch::train::train(&alsac_launch::train::TrainOptions {
                listen,
                remote_actors,
                config,
                env,
                algo,
                actors,
                envs_per_actor,
                learner_threads,
                episodes,
                seed,
                reward,
                run_dir,
            })?;
            finish(&outcome)
        }
        Command::Actors {
            connect,
            actors,
            envs_per_actor,
            name,
            run,
            config,
            run_dir,
            patience_secs,
        } => {
            let outcome = alsac_launch::remote::actors(&alsac_launch::remote::ActorsOptions {
                connect,
                actors,
                envs_per_actor,
                name,
                run,
                config,
                run_dir,
                patience: std::time::Duration::from_secs(patience_secs),
            })?;
            println!("{}", serde_json::to_string(&outcome)?);
            eprintln!(
                "alsac: actors stopped ({}) after {} episodes on this host",
                if outcome.stopped_by_learner {
                    "the learner host's run ended"
                } else {
                    "signal"
                },
                outcome.episodes
            );
            Ok(())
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
            online_actor,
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
                online_actor,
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
                // A preset's name works here as it does for a run.
                let (exp, _) = alsac_launch::experiment::ExperimentConfig::load(&file)?;
                if !exp.root().is_dir() {
                    anyhow::bail!(
                        "{}: no run of this experiment yet, so no report; start it with \
                         `alsac experiment {}`",
                        exp.root().display(),
                        file.display()
                    );
                }
                alsac_launch::experiment::report::write(&exp, &exp.root())?;
                println!("{}", exp.root().join("report.md").display());
            } else {
                match alsac_launch::experiment::run(&file)? {
                    alsac_launch::experiment::Outcome::Finished(root) => {
                        println!("{}", root.join("report.md").display());
                    }
                    alsac_launch::experiment::Outcome::Stopped { root, run } => eprintln!(
                        "alsac experiment: stopped in run {run} (report so far: {}); continue \
                         with `alsac experiment {}`",
                        root.join("report.md").display(),
                        file.display()
                    ),
                }
            }
            Ok(())
        }
        Command::ShipPolicy {
            run,
            out,
            algo,
            trained_by,
            online_actor,
        } => {
            alsac_launch::eval::write_policy_dir(&run, &out, &algo, &trained_by, online_actor)?;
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
        Command::Bench { command } => command.run(),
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
        Command::ChildReplay(args) => alsac_launch::children::replay(&args),
        Command::ChildLearner(args) => alsac_launch::children::learner(&args),
        Command::ChildActor(args) => alsac_launch::children::actor(&args),
        Command::ChildBridge(args) => alsac_launch::children::bridge(&args),
    }
}
