//! The launcher's children as hidden subcommands of `alsac` itself (`alsac child-replay`,
//! `child-learner`, `child-actor`), so that `cargo run -p alsac-launch -- train` needs no
//! other package's binary and a child can never be a stale build of another version. They
//! parse the same arguments as `alsac-replay`, `alsac-learner` and `alsac-actor` and call the
//! same library `run` functions.

use std::path::PathBuf;

use alsac_common::config::RunConfig;
use alsac_common::wire::ActorId;
use alsac_common::{RunId, Shutdown};
use anyhow::{Context, Result};

/// What every child is given.
#[derive(Debug, Clone, clap::Args)]
pub struct Common {
    /// Run id (selects the services).
    #[arg(long)]
    pub run: String,
    /// The run's config file.
    #[arg(long)]
    pub config: PathBuf,
}

impl Common {
    fn load(&self) -> Result<(RunConfig, RunId, Shutdown)> {
        let config = RunConfig::from_toml_file(&self.config)?;
        let run = RunId::new(&self.run).with_context(|| format!("--run {:?}", self.run))?;
        let shutdown = Shutdown::new();
        for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
            signal_hook::flag::register(signal, shutdown.flag())
                .context("installing signal handlers")?;
        }
        Ok((config, run, shutdown))
    }
}

/// Names this process `name` in `/proc/self/comm` (what `top`, `ps -e` and `pgrep` show;
/// the kernel keeps 15 bytes), so that a child is found by its role.
pub fn name_process(name: &str) {
    let mut bytes: Vec<u8> = name.bytes().filter(|b| *b != 0).take(15).collect();
    bytes.push(0);
    // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes, which `bytes` is.
    unsafe {
        libc::prctl(libc::PR_SET_NAME, bytes.as_ptr() as libc::c_ulong, 0, 0, 0);
    }
}

/// The replay server.
pub fn replay(common: &Common, snapshot_dir: PathBuf) -> Result<()> {
    name_process("alsac-replay");
    let (config, run, shutdown) = common.load()?;
    let r = alsac_replay::server::run(
        alsac_replay::server::ReplaySettings {
            run,
            config,
            snapshot_dir,
        },
        shutdown,
    )?;
    println!(
        "{}",
        serde_json::json!({
            "size": r.size,
            "inserted": r.inserted,
            "sampled": r.sampled,
            "rejected_non_finite": r.rejected_non_finite,
            "rejected_wire": r.rejected_wire,
        })
    );
    Ok(())
}

/// The learner.
pub fn learner(
    common: &Common,
    checkpoint_dir: PathBuf,
    metrics: PathBuf,
    max_updates: Option<u64>,
) -> Result<()> {
    name_process("alsac-learner");
    let (config, run, shutdown) = common.load()?;
    let r = alsac_learner::process::run(
        alsac_learner::process::LearnerSettings {
            run,
            config,
            checkpoint_dir,
            metrics_path: metrics,
            max_updates,
        },
        shutdown,
    )?;
    println!(
        "{}",
        serde_json::json!({
            "updates": r.updates,
            "updates_here": r.updates_here,
            "sampled_here": r.sampled_here,
            "published_version": r.published_version,
            "resumed_from": r.resumed_from.map(|p| p.display().to_string()),
            "final_checkpoint": r.final_checkpoint.map(|p| p.display().to_string()),
        })
    );
    Ok(())
}

/// One actor.
pub fn actor(
    common: &Common,
    actor: u32,
    urdf: Option<PathBuf>,
    max_env_steps: Option<u64>,
) -> Result<()> {
    name_process(&format!("alsac-actor-{actor}"));
    let (config, run, shutdown) = common.load()?;
    let urdf = urdf.unwrap_or_else(|| config.env.urdf.clone());
    let r = alsac_actor::process::run(
        alsac_actor::process::ActorSettings {
            run,
            config,
            actor: ActorId(actor),
            urdf,
            max_env_steps,
        },
        shutdown,
    )?;
    println!(
        "{}",
        serde_json::json!({
            "env_steps": r.env_steps,
            "published": r.published,
            "episodes": r.episodes,
            "policy_version": r.policy_version,
            "refused_weights": r.refused_weights,
            "held_back": r.held_back,
        })
    );
    Ok(())
}
