//! A run directory: its folders, its lock (one live run per directory) and the run id its
//! services are named by.

use std::fs;
use std::io::Write;
use std::path::PathBuf;

use alsac_common::RunId;
use anyhow::{bail, Context, Result};

/// The folders of a run directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// The run directory.
    pub root: PathBuf,
}

impl RunDir {
    /// `config.toml`, the resolved config.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// `replay/`.
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay")
    }
    /// `metrics/`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics")
    }
    /// `plots/`.
    pub fn plots(&self) -> PathBuf {
        self.root.join("plots")
    }
    /// `logs/`.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }
    /// `ledger/`: each actor's transitions ledger (`actor::ledger`).
    pub fn ledger(&self) -> PathBuf {
        self.root.join("ledger")
    }
    pub(crate) fn run_id_file(&self) -> PathBuf {
        self.root.join("run_id")
    }
    pub(crate) fn lock_file(&self) -> PathBuf {
        self.root.join("lock")
    }
}

/// Holds the run directory's lock while the run is live.
pub struct RunLock {
    _file: fs::File,
}

/// Takes the lock of `dir`, or says which process holds it.
pub fn lock(dir: &RunDir) -> Result<RunLock> {
    let path = dir.lock_file();
    let mut file = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "{} is in use by another live alsac run (pid {}); stop it first or use another --run-dir",
                dir.root.display(),
                holder.trim()
            );
        }
        Err(fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()))
        }
    }
    file.set_len(0).ok();
    writeln!(file, "{}", std::process::id()).ok();
    Ok(RunLock { _file: file })
}

/// A fresh run id from `stem`: its safe characters, cut to fit, and a time-and-pid tag.
pub(crate) fn new_run_id(stem: &str) -> Result<RunId> {
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect();
    let clean = clean.trim_matches('-');
    let mut stem: String = clean.chars().take(28).collect();
    if stem.is_empty() {
        stem = "run".into();
    }
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let tag = (nanos ^ (u64::from(std::process::id()) << 32)) & 0xff_ffff;
    Ok(RunId::new(&format!("{stem}-{tag:06x}"))?)
}
