//! `alsac-actor`: one actor process (started by `alsac train`).

use std::path::PathBuf;

use alsac_actor::process::{run, ActorSettings};
use alsac_common::config::RunConfig;
use alsac_common::wire::ActorId;
use alsac_common::{RunId, Shutdown};
use anyhow::{Context, Result};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-actor", about = "An alsac actor")]
struct Args {
    /// Run id (selects the services).
    #[arg(long)]
    run: String,
    /// The run's config file.
    #[arg(long)]
    config: PathBuf,
    /// This actor's id, from 0.
    #[arg(long)]
    actor: u32,
    /// The robot description (default: the config's `env.urdf`, resolved).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Stop after this many env steps.
    #[arg(long)]
    max_env_steps: Option<u64>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let config = RunConfig::from_toml_file(&args.config)?;
    let run_id = RunId::new(&args.run).with_context(|| format!("--run {:?}", args.run))?;
    let urdf = args.urdf.unwrap_or_else(|| config.env.urdf.clone());
    let shutdown = Shutdown::new();
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(signal, shutdown.flag())
            .context("installing signal handlers")?;
    }
    let report = run(
        ActorSettings {
            run: run_id,
            config,
            actor: ActorId(args.actor),
            urdf,
            max_env_steps: args.max_env_steps,
        },
        shutdown,
    )?;
    println!(
        "{{\"env_steps\":{},\"published\":{},\"episodes\":{},\"policy_version\":{},\"refused_weights\":{},\"held_back\":{}}}",
        report.env_steps,
        report.published,
        report.episodes,
        report.policy_version.map_or("null".to_string(), |v| v.to_string()),
        report.refused_weights,
        report.held_back
    );
    Ok(())
}
