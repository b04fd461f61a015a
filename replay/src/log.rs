//! An append-only log of the transitions stored since the last snapshot, so a SIGKILL of the
//! replay server loses nothing it had stored: restore = newest valid snapshot + the logs after it.
//!
//! One file per snapshot interval, `log-<key of its first record, 20 digits>.bin`; each record
//! is a raw [`Transition`] followed by the CRC-32 of its bytes, so a record torn by a kill is
//! detected and ends the replay of that log. Records are written with one `write` per received
//! batch: a killed process loses nothing that reached the kernel. Power loss is not covered
//! (no fsync per batch); snapshots are fsynced.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use alsac_common::wire::Transition;

use crate::{ReplayError, ReplayTable};

const RECORD: usize = std::mem::size_of::<Transition>() + 4;

/// Log files in `dir`, oldest first, with the key of their first record.
pub fn list(dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut logs: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| {
            let name = p.file_name()?.to_str()?;
            let base = name
                .strip_prefix("log-")?
                .strip_suffix(".bin")?
                .parse()
                .ok()?;
            Some((base, p))
        })
        .collect();
    logs.sort();
    logs
}

/// The open log of the current snapshot interval.
pub struct TransitionLog {
    dir: PathBuf,
    writer: BufWriter<File>,
    path: PathBuf,
    buffered: usize,
}

impl TransitionLog {
    /// Starts a log whose first record will have key `base`.
    pub fn start(dir: &Path, base: u64) -> Result<Self, ReplayError> {
        let path = dir.join(format!("log-{base:020}.bin"));
        let io = |source| ReplayError::WriteSnapshot {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(&path)
            .map_err(io)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            writer: BufWriter::with_capacity(1 << 16, file),
            path,
            buffered: 0,
        })
    }

    /// Appends one stored transition (buffered until [`TransitionLog::flush`]).
    pub fn append(&mut self, t: &Transition) -> Result<(), ReplayError> {
        let bytes = bytemuck::bytes_of(t);
        let crc = crc32fast::hash(bytes);
        let io = |source| ReplayError::WriteSnapshot {
            path: self.path.clone(),
            source,
        };
        self.writer.write_all(bytes).map_err(io)?;
        self.writer.write_all(&crc.to_le_bytes()).map_err(io)?;
        self.buffered += 1;
        Ok(())
    }

    /// Hands what was appended to the kernel.
    pub fn flush(&mut self) -> Result<(), ReplayError> {
        if self.buffered > 0 {
            self.writer
                .flush()
                .map_err(|source| ReplayError::WriteSnapshot {
                    path: self.path.clone(),
                    source,
                })?;
            self.buffered = 0;
        }
        Ok(())
    }

    /// After a snapshot of `snapshot_key` items: starts a new log at that key and removes logs
    /// that only cover what every kept snapshot already holds.
    pub fn rotate(
        &mut self,
        snapshot_key: u64,
        oldest_kept_snapshot: u64,
    ) -> Result<(), ReplayError> {
        self.flush()?;
        *self = Self::start(&self.dir, snapshot_key)?;
        let logs = list(&self.dir);
        for (i, (base, path)) in logs.iter().enumerate() {
            // A log is needed while it or a later one extends the oldest kept snapshot.
            let next_base = logs.get(i + 1).map_or(u64::MAX, |(b, _)| *b);
            if next_base <= oldest_kept_snapshot && *base < snapshot_key {
                let _ = std::fs::remove_file(path);
            }
        }
        Ok(())
    }
}

/// Replays the logs in `dir` onto `replay` (restored from a snapshot, or empty): every record
/// whose key is the next one to insert is inserted. Returns how many were inserted, and
/// warnings for torn or corrupt records (which end the replay of their log).
pub fn replay_logs(dir: &Path, replay: &mut ReplayTable) -> (u64, Vec<String>) {
    let mut inserted = 0;
    let mut warnings = Vec::new();
    for (base, path) in list(dir) {
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => {
                warnings.push(format!("{}: {e}", path.display()));
                continue;
            }
        };
        for (i, record) in bytes.chunks(RECORD).enumerate() {
            let key = base + i as u64;
            if record.len() < RECORD {
                warnings.push(format!(
                    "{}: record {i} is torn ({} of {RECORD} bytes), ignored",
                    path.display(),
                    record.len()
                ));
                break;
            }
            let (body, crc) = record.split_at(RECORD - 4);
            if crc32fast::hash(body) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]) {
                warnings.push(format!(
                    "{}: record {i} is corrupt, rest of log ignored",
                    path.display()
                ));
                break;
            }
            let next = replay.table.inserted();
            if key < next {
                continue; // already in the snapshot
            }
            if key > next {
                warnings.push(format!(
                    "{}: gap before key {key} (table holds up to {next}), rest ignored",
                    path.display()
                ));
                break;
            }
            if replay
                .insert(&bytemuck::pod_read_unaligned::<Transition>(body))
                .is_some()
            {
                inserted += 1;
            }
        }
    }
    (inserted, warnings)
}
