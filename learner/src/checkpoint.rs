//! Exact checkpoints of a learner: one folder per checkpoint, `ckpt-<updates>/`, holding
//! `actor`, `critics`, `targets` and `optimizer` as safetensors files (and `actor_average`
//! when the learner keeps an averaged actor, `learner.actor_average`), a `manifest.json`
//! (format version, algorithm, counters, temperature, RNG state, network config hash, and the
//! length and CRC-32 of every file), and a `COMPLETE` marker written last.
//!
//! A checkpoint is written into a temporary folder, every file fsynced, the folder renamed into
//! place, then the marker written and fsynced: a crash at any point leaves either the previous
//! checkpoints untouched or a folder without a marker, which readers ignore. A folder whose files
//! do not match their manifest (truncated, corrupted) is skipped with a warning and the one
//! before it is used.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use alsac_common::nets::candle::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::algorithm::AlgorithmState;

/// The checkpoint format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The tensor files of a checkpoint, in order.
pub const GROUPS: [&str; 4] = ["actor", "critics", "targets", "optimizer"];
/// The tensor files a checkpoint holds when its state has them: read when the manifest lists
/// them.
pub const OPTIONAL_GROUPS: [&str; 1] = [crate::average::GROUP];
const MANIFEST: &str = "manifest.json";
const MARKER: &str = "COMPLETE";
const PREFIX: &str = "ckpt-";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file operation failed.
    #[error("{path}: {what}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What was being done.
        what: &'static str,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint is damaged: truncated, corrupted, or incomplete.
    #[error("{path}: {reason}")]
    Damaged {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A checkpoint of another format version.
    #[error("{path}: format version {found}, this build reads {FORMAT_VERSION}")]
    Version {
        /// The manifest.
        path: PathBuf,
        /// Its version.
        found: u32,
    },
    /// candle failed serialising tensors.
    #[error("serialising {group}: {source}")]
    Serialize {
        /// The group.
        group: String,
        /// The cause.
        source: safetensors::SafeTensorError,
    },
}

fn io<'a>(
    path: &'a Path,
    what: &'static str,
) -> impl FnOnce(std::io::Error) -> CheckpointError + 'a {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        what,
        source,
    }
}

/// One file of a checkpoint as its manifest records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    /// The file name.
    pub name: String,
    /// Its length in bytes.
    pub bytes: u64,
    /// Its CRC-32.
    pub crc32: u32,
}

/// The manifest of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// `sac` or `td3`.
    pub algorithm: String,
    /// Updates done.
    pub updates: u64,
    /// SAC's log-temperature (its f32 value, exactly).
    pub log_alpha: Option<f32>,
    /// The temperature, for people reading the file.
    pub alpha: Option<f32>,
    /// The algorithm's generator state.
    pub rng: [u64; 4],
    /// `alsac_common::nets::config_hash` of the networks.
    pub nets_hash: u32,
    /// The learner's own counters (transitions sampled, weights published, seconds trained, ...).
    pub counters: BTreeMap<String, u64>,
    /// Wall-clock time of writing, ms since the Unix epoch.
    pub written_unix_ms: u64,
    /// The tensor files.
    pub files: Vec<FileEntry>,
}

/// A checkpoint read back.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Its folder.
    pub path: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    /// The algorithm state it holds.
    pub state: AlgorithmState,
}

/// The folder name of the checkpoint after `updates` updates.
pub fn folder_name(updates: u64) -> String {
    format!("{PREFIX}{updates:012}")
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path)
        .and_then(|d| d.sync_all())
        .map_err(io(path, "fsyncing the folder"))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(io(path, "creating"))?;
    f.write_all(bytes).map_err(io(path, "writing"))?;
    f.sync_all().map_err(io(path, "fsyncing"))
}

/// Writes `state` as a checkpoint in `dir`, then keeps only the newest `keep`. Returns the new
/// checkpoint's folder. A complete checkpoint of the same update count is left as it is (the
/// state cannot have changed without an update).
pub fn save(
    dir: &Path,
    state: &AlgorithmState,
    nets_hash: u32,
    counters: &BTreeMap<String, u64>,
    keep: usize,
) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(dir).map_err(io(dir, "creating the checkpoint folder"))?;
    let name = folder_name(state.updates);
    let final_dir = dir.join(&name);
    if final_dir.join(MARKER).is_file() {
        prune(dir, keep)?;
        return Ok(final_dir);
    }
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp, "removing a stale temporary folder"))?;
    }
    fs::create_dir(&tmp).map_err(io(&tmp, "creating"))?;
    let mut files = Vec::with_capacity(GROUPS.len() + OPTIONAL_GROUPS.len());
    let present = OPTIONAL_GROUPS
        .into_iter()
        .filter(|g| state.groups.contains_key(*g));
    for group in GROUPS.into_iter().chain(present) {
        let empty = HashMap::new();
        let tensors: &HashMap<String, Tensor> = state.groups.get(group).unwrap_or(&empty);
        let bytes =
            safetensors::serialize(tensors, None).map_err(|source| CheckpointError::Serialize {
                group: group.into(),
                source,
            })?;
        let file = format!("{group}.safetensors");
        write_synced(&tmp.join(&file), &bytes)?;
        files.push(FileEntry {
            name: file,
            bytes: bytes.len() as u64,
            crc32: crc32fast::hash(&bytes),
        });
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        algorithm: state.algorithm.clone(),
        updates: state.updates,
        log_alpha: state.log_alpha,
        alpha: state.log_alpha.map(f32::exp),
        rng: state.rng,
        nets_hash,
        counters: counters.clone(),
        written_unix_ms: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64),
        files,
    };
    let text = serde_json::to_vec_pretty(&manifest).map_err(|e| CheckpointError::Damaged {
        path: tmp.join(MANIFEST),
        reason: format!("serialising the manifest: {e}"),
    })?;
    write_synced(&tmp.join(MANIFEST), &text)?;
    sync_dir(&tmp)?;
    if final_dir.exists() {
        // An incomplete folder of the same name (a crash between rename and marker).
        fs::remove_dir_all(&final_dir)
            .map_err(io(&final_dir, "removing an incomplete checkpoint"))?;
    }
    fs::rename(&tmp, &final_dir).map_err(io(&final_dir, "renaming into place"))?;
    sync_dir(dir)?;
    write_synced(
        &final_dir.join(MARKER),
        format!("{}\n", crc32fast::hash(&text)).as_bytes(),
    )?;
    sync_dir(&final_dir)?;
    prune(dir, keep)?;
    Ok(final_dir)
}

/// The complete checkpoints in `dir`, newest (most updates) first. A missing folder has none.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let mut out = Vec::new();
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(io(dir, "listing")(e)),
    };
    for entry in entries {
        let entry = entry.map_err(io(dir, "listing"))?;
        let name = entry.file_name();
        let Some(updates) = name
            .to_str()
            .and_then(|n| n.strip_prefix(PREFIX))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if entry.path().join(MARKER).is_file() {
            out.push((updates, entry.path()));
        }
    }
    out.sort_by_key(|c| std::cmp::Reverse(c.0));
    Ok(out)
}

/// Removes all but the newest `keep` complete checkpoints, and temporary or incomplete folders
/// older than the newest complete one.
pub fn prune(dir: &Path, keep: usize) -> Result<(), CheckpointError> {
    let complete = list(dir)?;
    for (_, path) in complete.iter().skip(keep.max(1)) {
        fs::remove_dir_all(path).map_err(io(path, "removing an old checkpoint"))?;
    }
    let newest = complete.first().map(|(u, _)| *u);
    let entries = fs::read_dir(dir).map_err(io(dir, "listing"))?;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        let stale_tmp = name.starts_with(".tmp-")
            && name
                .rsplit('-')
                .next()
                .and_then(|pid| pid.parse::<u32>().ok())
                .is_some_and(|pid| {
                    pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists()
                });
        let incomplete_older = name
            .strip_prefix(PREFIX)
            .and_then(|n| n.parse::<u64>().ok())
            .is_some_and(|u| newest.is_some_and(|n| u < n) && !path.join(MARKER).is_file());
        if stale_tmp || incomplete_older {
            fs::remove_dir_all(&path).map_err(io(&path, "removing a stale folder"))?;
        }
    }
    Ok(())
}

/// Reads the checkpoint in `path`, checking every file against its manifest.
pub fn read(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let damaged = |p: &Path, reason: String| CheckpointError::Damaged {
        path: p.to_path_buf(),
        reason,
    };
    if !path.join(MARKER).is_file() {
        return Err(damaged(path, "incomplete: no COMPLETE marker".into()));
    }
    let manifest_path = path.join(MANIFEST);
    let text = fs::read(&manifest_path).map_err(io(&manifest_path, "reading"))?;
    let manifest: Manifest = serde_json::from_slice(&text)
        .map_err(|e| damaged(&manifest_path, format!("malformed manifest: {e}")))?;
    if manifest.format_version != FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path: manifest_path,
            found: manifest.format_version,
        });
    }
    let mut groups = BTreeMap::new();
    let listed = |g: &&str| {
        manifest
            .files
            .iter()
            .any(|f| f.name == format!("{g}.safetensors"))
    };
    let optional: Vec<&str> = OPTIONAL_GROUPS.into_iter().filter(listed).collect();
    for group in GROUPS.into_iter().chain(optional) {
        let file = format!("{group}.safetensors");
        let entry = manifest
            .files
            .iter()
            .find(|f| f.name == file)
            .ok_or_else(|| damaged(&manifest_path, format!("the manifest lists no {file}")))?;
        let file_path = path.join(&file);
        let bytes = fs::read(&file_path).map_err(io(&file_path, "reading"))?;
        if bytes.len() as u64 != entry.bytes {
            return Err(damaged(
                &file_path,
                format!(
                    "truncated: {} bytes, the manifest says {}",
                    bytes.len(),
                    entry.bytes
                ),
            ));
        }
        if crc32fast::hash(&bytes) != entry.crc32 {
            return Err(damaged(&file_path, "corrupted: CRC-32 mismatch".into()));
        }
        let tensors = alsac_common::nets::candle::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| damaged(&file_path, format!("not a safetensors file: {e}")))?;
        groups.insert(group.to_string(), tensors);
    }
    Ok(Checkpoint {
        path: path.to_path_buf(),
        state: AlgorithmState {
            algorithm: manifest.algorithm.clone(),
            groups,
            updates: manifest.updates,
            rng: manifest.rng,
            log_alpha: manifest.log_alpha,
        },
        manifest,
    })
}

/// The newest checkpoint in `dir` that reads back whole, and a warning for each newer one that
/// did not (which is skipped).
pub fn newest(dir: &Path) -> Result<(Option<Checkpoint>, Vec<String>), CheckpointError> {
    let mut warnings = Vec::new();
    for (_, path) in list(dir)? {
        match read(&path) {
            Ok(c) => return Ok((Some(c), warnings)),
            Err(e @ (CheckpointError::Damaged { .. } | CheckpointError::Io { .. })) => {
                warnings.push(format!("skipping checkpoint {}: {e}", path.display()));
            }
            Err(e) => return Err(e),
        }
    }
    Ok((None, warnings))
}
