//! `alsac-learner`: the learner process (started by `alsac train`).

use std::path::PathBuf;

use alsac_common::config::RunConfig;
use alsac_common::{RunId, Shutdown};
use alsac_learner::process::{run, LearnerSettings};
use anyhow::{Context, Result};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-learner", about = "The alsac learner")]
struct Args {
    /// Run id (selects the services).
    #[arg(long)]
    run: String,
    /// The run's config file.
    #[arg(long)]
    config: PathBuf,
    /// Folder of the checkpoints (resumed from, written to).
    #[arg(long)]
    checkpoint_dir: PathBuf,
    /// The metrics CSV (appended to).
    #[arg(long)]
    metrics: PathBuf,
    /// Stop after this many updates in total.
    #[arg(long)]
    max_updates: Option<u64>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let config = RunConfig::from_toml_file(&args.config)?;
    let run_id = RunId::new(&args.run).with_context(|| format!("--run {:?}", args.run))?;
    let shutdown = Shutdown::new();
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(signal, shutdown.flag())
            .context("installing signal handlers")?;
    }
    let report = run(
        LearnerSettings {
            run: run_id,
            config,
            checkpoint_dir: args.checkpoint_dir,
            metrics_path: args.metrics,
            max_updates: args.max_updates,
        },
        shutdown,
    )?;
    println!(
        "{{\"updates\":{},\"updates_here\":{},\"sampled_here\":{},\"published_version\":{},\"resumed_from\":{:?},\"final_checkpoint\":{:?}}}",
        report.updates,
        report.updates_here,
        report.sampled_here,
        report.published_version,
        report.resumed_from.map(|p| p.display().to_string()).unwrap_or_default(),
        report.final_checkpoint.map(|p| p.display().to_string()).unwrap_or_default(),
    );
    Ok(())
}
