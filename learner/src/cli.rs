//! The learner process's one entry point: its command-line arguments and [`run`], which starts
//! the process (config, run id, signal handlers) and runs the loop the config's algorithm
//! needs: `process` (SAC and TD3, sampling the replay server) or `ppo_process` (PPO, from the
//! rollout queue). The `alsac-learner` binary and the launcher's `alsac child-learner` both
//! call it.

use std::path::PathBuf;

use alsac_common::process_args::{ProcessArgs, ProcessError};

use crate::error::LearnerError;
use crate::process::{LearnerReport, LearnerSettings};

/// The learner's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct LearnerArgs {
    /// The run and its config.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Folder of the checkpoints (resumed from, written to).
    #[arg(long)]
    pub checkpoint_dir: PathBuf,
    /// The metrics CSV (appended to).
    #[arg(long)]
    pub metrics: PathBuf,
    /// Stop after this many updates in total.
    #[arg(long)]
    pub max_updates: Option<u64>,
}

/// Starts the learner and trains until SIGTERM / SIGINT (or `--max-updates`); the last
/// checkpoint is written before it returns. `LearnerError` is boxed: it is large, and this is
/// returned once.
pub fn run(args: &LearnerArgs) -> Result<LearnerReport, ProcessError<Box<LearnerError>>> {
    let (config, run, shutdown) = args.process.start()?;
    let ppo = config.learner.algorithm == alsac_common::config::AlgorithmKind::Ppo;
    let settings = LearnerSettings {
        run,
        config,
        checkpoint_dir: args.checkpoint_dir.clone(),
        metrics_path: args.metrics.clone(),
        max_updates: args.max_updates,
    };
    if ppo {
        crate::ppo_process::run(settings, shutdown)
    } else {
        crate::process::run(settings, shutdown)
    }
    .map_err(|e| ProcessError::Failed(Box::new(e)))
}
