//! The alsac launcher: the `alsac` command users run, and the measurements it offers.
#![warn(missing_docs)]

pub mod bench;
pub mod children;
pub mod episode_plot;
pub mod episodes;
pub mod eval;
pub mod experiment;
pub mod netns;
pub mod plot;
pub mod preflight;
pub mod probe;
pub mod progress;
pub mod remote;
pub mod run_dir;
pub mod supervisor;
pub mod tools;
pub mod train;

use std::sync::atomic::{AtomicU64, Ordering};

use alsac_common::RunId;

/// A run id no other run or test on this machine uses: `<stem>-<pid>-<nanos>-<n>`, cut to fit.
pub fn unique_run_id(stem: &str) -> RunId {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let mut id = format!("{stem}-{}-{nanos:x}-{n}", std::process::id());
    id.truncate(40);
    RunId::new(&id).unwrap_or_else(|_| RunId::new("alsac").expect("literal id is valid"))
}

/// The run config in `path`, or the embedded default (validated) without one.
pub fn load_config(
    path: Option<&std::path::Path>,
) -> anyhow::Result<alsac_common::config::RunConfig> {
    use alsac_common::config::{embedded_origin, RunConfig};
    match path {
        Some(path) => Ok(RunConfig::from_toml_file(path)?),
        None => {
            let c = RunConfig::embedded();
            c.validate(embedded_origin())?;
            Ok(c)
        }
    }
}
