//! The actor process's one entry point: its command-line arguments and [`run`], which starts
//! the process (config, run id, signal handlers) and runs the loop the config's algorithm
//! needs: `process` (transitions for the replay server) or `onpolicy` (PPO's rollout
//! segments). The `alsac-actor` binary and the launcher's `alsac child-actor` both call it.

use std::path::PathBuf;

use alsac_common::process_args::{ProcessArgs, ProcessError};
use alsac_common::wire::ActorId;

use crate::process::{ActorError, ActorReport, ActorSettings};

/// An actor's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// The run and its config.
    #[command(flatten)]
    pub process: ProcessArgs,
    /// This actor's id, from 0.
    #[arg(long)]
    pub actor: u32,
    /// The robot description (default: the config's `env.urdf`, resolved).
    #[arg(long)]
    pub urdf: Option<PathBuf>,
    /// Stop after this many env steps.
    #[arg(long)]
    pub max_env_steps: Option<u64>,
    /// The transitions ledger that outlives the process (`ledger`; the launcher gives
    /// `<run>/ledger/actor-N.bin`).
    #[arg(long)]
    pub ledger: Option<PathBuf>,
    /// Take no step before the learner's first weights arrive (the launcher passes it; an
    /// actor run without a learner must not).
    #[arg(long)]
    pub await_weights: bool,
}

/// Starts the actor and runs it until SIGTERM / SIGINT (or `--max-env-steps`).
pub fn run(args: &ActorArgs) -> Result<ActorReport, ProcessError<ActorError>> {
    let (config, run, shutdown) = args.process.start()?;
    let urdf = args.urdf.clone().unwrap_or_else(|| config.env.urdf.clone());
    let ppo = config.learner.algorithm == alsac_common::config::AlgorithmKind::Ppo;
    let settings = ActorSettings {
        run,
        config,
        actor: ActorId(args.actor),
        urdf,
        max_env_steps: args.max_env_steps,
        ledger: args.ledger.clone(),
        await_weights: args.await_weights,
    };
    if ppo {
        crate::onpolicy::run(settings, shutdown)
    } else {
        crate::process::run(settings, shutdown)
    }
    .map_err(ProcessError::Failed)
}
