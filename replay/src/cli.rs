//! The replay server process's one entry point: its command-line arguments and [`run`], which
//! starts the process (config, run id, signal handlers) and serves until it is stopped. The
//! `alsac-replay` binary and the launcher's `alsac child-replay` both call it.

use std::path::PathBuf;

use alsac_common::process_args::{ProcessArgs, ProcessError};

use crate::server::{ReplayReport, ReplaySettings};
use crate::ReplayError;

/// The replay server's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The run and its config.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Folder for snapshots.
    #[arg(long)]
    pub snapshot_dir: PathBuf,
}

/// Starts the server and serves until SIGTERM / SIGINT; the final snapshot is written before
/// it returns.
pub fn run(args: &ReplayArgs) -> Result<ReplayReport, ProcessError<ReplayError>> {
    let (config, run, shutdown) = args.process.start()?;
    crate::server::run(
        ReplaySettings {
            run,
            config,
            snapshot_dir: args.snapshot_dir.clone(),
        },
        shutdown,
    )
    .map_err(ProcessError::Failed)
}
