//! The bridge process's one entry point: its arguments and [`run`]. The `alsac-bridge`
//! binary and the launcher's `alsac child-bridge` both call it.

use std::path::PathBuf;

use alsac_common::process_args::{ProcessArgs, ProcessError};
use alsac_common::RunId;
use serde::Serialize;

use crate::BridgeError;

/// The bridge's arguments: which side it is.
#[derive(Debug, Clone, clap::Args)]
pub struct BridgeArgs {
    /// The side.
    #[command(subcommand)]
    pub side: SideArgs,
}

/// The two sides.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum SideArgs {
    /// The learner host: remote batches into this host's services, weights out.
    Listen {
        /// The run and its config.
        #[command(flatten)]
        process: ProcessArgs,
        /// The endpoint to listen on, `tcp/ADDR:PORT` or `tls/ADDR:PORT`.
        #[arg(long)]
        endpoint: String,
        /// The blocks of actor ids given to hosts (JSON, kept for the run's life).
        #[arg(long)]
        hosts_file: PathBuf,
        /// When this file exists at the stop, the actor hosts are told the run has ended.
        #[arg(long)]
        finished_marker: Option<PathBuf>,
    },
    /// An actor host: this host's batches out, weights in.
    Connect {
        /// This host's own run (its local services) and config.
        #[command(flatten)]
        process: ProcessArgs,
        /// The learner host's run id.
        #[arg(long)]
        remote_run: String,
        /// The learner host's endpoint.
        #[arg(long)]
        endpoint: String,
        /// Written when the learner host ends the run.
        #[arg(long)]
        stopped_marker: PathBuf,
        /// The ledger of transitions taken and acknowledged (kept across restarts).
        #[arg(long)]
        ledger: Option<PathBuf>,
    },
    /// For tests: a stranger that sends bad input to a learner host and listens for weights.
    #[command(hide = true)]
    Probe {
        /// The learner host's endpoint.
        #[arg(long)]
        endpoint: String,
        /// The learner host's run id.
        #[arg(long)]
        remote_run: String,
        /// A config whose `[remote]` section (credentials) the probe uses.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seconds to listen for weights.
        #[arg(long, default_value_t = 3)]
        listen_secs: u64,
    },
}

/// What either side reports at its end.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum BridgeReport {
    /// The learner host's.
    Listen(crate::listen::ListenReport),
    /// An actor host's.
    Connect(crate::connect::ConnectReport),
    /// The probe's.
    Probe(crate::probe::ProbeReport),
}

/// Runs one side until SIGTERM / SIGINT (or, for an actor host, the learner host's stop).
pub fn run(args: &BridgeArgs) -> Result<BridgeReport, ProcessError<BridgeError>> {
    match &args.side {
        SideArgs::Listen {
            process,
            endpoint,
            hosts_file,
            finished_marker,
        } => {
            let (config, run, shutdown) = process.start()?;
            let config_toml = std::fs::read_to_string(&process.config).map_err(|source| {
                ProcessError::Failed(BridgeError::Io {
                    path: process.config.clone(),
                    source,
                })
            })?;
            crate::listen::run(
                crate::listen::ListenSettings {
                    run,
                    config,
                    config_toml,
                    endpoint: endpoint.clone(),
                    hosts_file: hosts_file.clone(),
                    finished_marker: finished_marker.clone(),
                },
                &shutdown,
            )
            .map(BridgeReport::Listen)
            .map_err(ProcessError::Failed)
        }
        SideArgs::Connect {
            process,
            remote_run,
            endpoint,
            stopped_marker,
            ledger,
        } => {
            let (config, local_run, shutdown) = process.start()?;
            let remote_run = RunId::new(remote_run).map_err(|e| {
                ProcessError::Failed(BridgeError::Config(format!(
                    "--remote-run {remote_run:?}: {e}"
                )))
            })?;
            crate::connect::run(
                crate::connect::ConnectSettings {
                    remote_run,
                    local_run,
                    config,
                    endpoint: endpoint.clone(),
                    stopped_marker: stopped_marker.clone(),
                    ledger: ledger.clone(),
                },
                &shutdown,
            )
            .map(BridgeReport::Connect)
            .map_err(ProcessError::Failed)
        }
        SideArgs::Probe {
            endpoint,
            remote_run,
            config,
            listen_secs,
        } => {
            let failed = |e: BridgeError| ProcessError::Failed(e);
            let remote = match config {
                Some(p) => {
                    alsac_common::config::RunConfig::from_toml_file(p)
                        .map_err(|e| failed(BridgeError::Config(e.to_string())))?
                        .remote
                }
                None => Default::default(),
            };
            let run = RunId::new(remote_run).map_err(|e| {
                failed(BridgeError::Config(format!(
                    "--remote-run {remote_run:?}: {e}"
                )))
            })?;
            crate::probe::run(
                endpoint,
                &remote,
                &run,
                std::time::Duration::from_secs(*listen_secs),
            )
            .map(BridgeReport::Probe)
            .map_err(failed)
        }
    }
}
