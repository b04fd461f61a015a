//! The checks `train` and `resume` make before any child starts: sizes this machine can
//! serve, a URDF that parses, checkpoints that fit the configured networks.

use std::fs;
use std::path::PathBuf;

use alsac_actor::sim::model::RobotModel;
use alsac_common::config::RunConfig;
use anyhow::{bail, Context, Result};

use crate::run_dir::RunDir;
use crate::tools::resolve_asset;

/// Actor processes per core at most: rate-limited actors mostly wait, free-running ones each
/// take a core; beyond this a machine only thrashes.
pub const MAX_ACTORS_PER_CORE: u32 = 16;
/// Memory one actor process needs, bytes (its env, policy and queues; about 40 MB measured).
pub const ACTOR_BYTES: u64 = 64 << 20;

/// `MemAvailable` of /proc/meminfo, bytes (None where it cannot be read).
fn available_memory() -> Option<u64> {
    let text = fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Refuses sizes this machine cannot serve, naming the field and the limit: the actor count
/// against the cores and the memory, the replay table against the memory.
pub fn check_resources(config: &RunConfig) -> Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
    let limit = MAX_ACTORS_PER_CORE * cores;
    if config.run.actors > limit {
        bail!(
            "run.actors = {}: at most {limit} on this machine ({MAX_ACTORS_PER_CORE} per core, {cores} cores)",
            config.run.actors
        );
    }
    let per_item = alsac_replay::table::Table::BYTES_PER_ITEM as u64
        + match config.replay.sampler {
            alsac_common::config::SamplerKind::Uniform => 0,
            // The sum and min trees, each 2 x capacity f64.
            alsac_common::config::SamplerKind::Prioritized => 32,
        };
    let replay = config.replay.capacity.saturating_mul(per_item);
    let actors = u64::from(config.run.actors).saturating_mul(ACTOR_BYTES);
    if let Some(free) = available_memory() {
        if replay > free {
            bail!(
                "replay.capacity = {}: the table needs {replay} bytes ({per_item} per transition), this machine has {free} available",
                config.replay.capacity
            );
        }
        if replay.saturating_add(actors) > free {
            bail!(
                "run.actors = {}: {actors} bytes of actors ({ACTOR_BYTES} each) beside the replay's {replay} exceed the {free} bytes available",
                config.run.actors
            );
        }
    }
    Ok(())
}

/// The checks made before any child starts: the URDF resolves
/// and parses, and the newest checkpoint (if any) fits the configured networks. A run whose
/// checkpoints are all damaged is refused unless `from_scratch` (its progress would be
/// silently replaced). Returns the resolved URDF path.
pub fn preflight(config: &RunConfig, dir: &RunDir, from_scratch: bool) -> Result<PathBuf> {
    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    RobotModel::from_file(&urdf).with_context(|| format!("env.urdf = {}", urdf.display()))?;
    let prepared = if config.learner.algorithm == alsac_common::config::AlgorithmKind::Ppo {
        alsac_learner::ppo_process::prepare(config, &dir.checkpoints()).map(|(_, c, w)| (c, w))
    } else {
        alsac_learner::process::prepare(config, &dir.checkpoints()).map(|(_, c, w)| (c, w))
    };
    let (resumed, warnings) = prepared
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("the run's checkpoints do not fit its config")?;
    if resumed.is_none() && !warnings.is_empty() && !from_scratch {
        bail!(
            "{}: no checkpoint can be resumed:\n  {}\nrestart the learner from scratch with `alsac resume {} --from-scratch`",
            dir.checkpoints().display(),
            warnings.join("\n  "),
            dir.root.display()
        );
    }
    for w in warnings {
        eprintln!("alsac: warning: {w}");
    }
    Ok(urdf)
}
