//! What every alsac process (replay, learner, actor) is started with, and the start-up they
//! share: the run id that selects the services, the run's config file, and the SIGTERM / SIGINT
//! handlers that raise the process's [`Shutdown`]. Each process's own `cli.rs` flattens
//! [`ProcessArgs`] into its `clap` arguments.

use std::path::PathBuf;

use crate::config::{ConfigError, RunConfig};
use crate::{RunId, RunIdError, Shutdown};

/// The arguments every process takes.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// Run id (selects the services).
    #[arg(long)]
    pub run: String,
    /// The run's config file.
    #[arg(long)]
    pub config: PathBuf,
}

/// Why a process could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The config file is unreadable or invalid (the error names the file and field).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `--run` is not a valid run id.
    #[error("--run {id:?}: {source}")]
    RunId {
        /// What was given.
        id: String,
        /// Why it is not one.
        source: RunIdError,
    },
    /// The signal handlers could not be installed.
    #[error("installing the SIGTERM and SIGINT handlers: {0}")]
    Signals(std::io::Error),
}

/// Why a process stopped with an error: it could not start, or its loop (`E`) failed. Each
/// process's `cli::run` returns it.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError<E: std::error::Error + 'static> {
    /// It could not start.
    #[error(transparent)]
    Start(#[from] StartError),
    /// Its loop failed.
    #[error(transparent)]
    Failed(E),
}

impl ProcessArgs {
    /// Reads the config, checks the run id and installs the signal handlers.
    pub fn start(&self) -> Result<(RunConfig, RunId, Shutdown), StartError> {
        let config = RunConfig::from_toml_file(&self.config)?;
        let run = RunId::new(&self.run).map_err(|source| StartError::RunId {
            id: self.run.clone(),
            source,
        })?;
        let shutdown = Shutdown::new();
        for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
            signal_hook::flag::register(signal, shutdown.flag()).map_err(StartError::Signals)?;
        }
        // The launcher starts its children with SIGTERM blocked (so that its death between the
        // fork and the exec cannot be lost); with the handler in place it may come now, and a
        // pending one is delivered at once.
        // SAFETY: changes only this thread's signal mask; the set is initialised first.
        let unblocked = unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::sigaddset(&mut set, libc::SIGTERM);
            libc::sigaddset(&mut set, libc::SIGINT);
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut())
        };
        if unblocked != 0 {
            return Err(StartError::Signals(std::io::Error::from_raw_os_error(
                unblocked,
            )));
        }
        Ok((config, run, shutdown))
    }
}
