//! `alsac-replay`: the replay server process (started by `alsac train`).

use std::path::PathBuf;

use alsac_common::config::RunConfig;
use alsac_common::{RunId, Shutdown};
use alsac_replay::server::{run, ReplaySettings};
use anyhow::{Context, Result};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-replay", about = "The alsac replay server")]
struct Args {
    /// Run id (selects the services).
    #[arg(long)]
    run: String,
    /// The run's config file.
    #[arg(long)]
    config: PathBuf,
    /// Folder for snapshots.
    #[arg(long)]
    snapshot_dir: PathBuf,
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
        ReplaySettings {
            run: run_id,
            config,
            snapshot_dir: args.snapshot_dir,
        },
        shutdown,
    )?;
    println!(
        "{{\"size\":{},\"inserted\":{},\"sampled\":{},\"rejected_non_finite\":{},\"rejected_wire\":{}}}",
        report.size, report.inserted, report.sampled, report.rejected_non_finite, report.rejected_wire
    );
    Ok(())
}
