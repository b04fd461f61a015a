//! Atomic snapshots of a [`ReplayTable`]: written to a temporary file, fsynced, renamed, with a
//! CRC-32 trailer over the whole file; the last two are kept. On start the newest valid one is
//! restored; a corrupt or truncated one is reported and skipped.
//!
//! Format (native little-endian, `snapshot-<inserted, 20 digits>.bin`): magic `ALSACRPL`,
//! format version, capacity, inserted count, sampler state, rate-limiter counters, RNG state,
//! the episode stream tails, then the columns of the held slots, then the CRC. Version 2 added
//! the cost column; a version-1 snapshot (written before transitions carried a cost) is read
//! with every cost 0.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use alsac_common::wire::{ActorId, EnvId, EpisodeId, ACTION_DIM, OBS_DIM};

use crate::sampler::{PriorityTree, Rng};
use crate::table::{StreamTail, Table};
use crate::{ReplayError, ReplayTable};

const MAGIC: &[u8; 8] = b"ALSACRPL";
const FORMAT_VERSION: u32 = 2;
const KEEP: usize = 2;

struct CrcWriter<W: Write> {
    inner: W,
    crc: crc32fast::Hasher,
}

impl<W: Write> Write for CrcWriter<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.crc.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

fn snapshot_name(inserted: u64) -> String {
    format!("snapshot-{inserted:020}.bin")
}

/// Snapshots in `dir`, newest first.
pub fn list(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("snapshot-") && n.ends_with(".bin"))
        })
        .collect();
    found.sort();
    found.reverse();
    found
}

/// The inserted counts (keys) of the snapshots in `dir`, newest first.
pub fn keys(dir: &Path) -> Vec<u64> {
    list(dir)
        .iter()
        .filter_map(|p| {
            let name = p.file_name()?.to_str()?;
            name.strip_prefix("snapshot-")?
                .strip_suffix(".bin")?
                .parse()
                .ok()
        })
        .collect()
}

/// Writes `replay` into `dir` atomically and keeps the newest two; returns the file.
pub fn write(dir: &Path, replay: &ReplayTable) -> Result<PathBuf, ReplayError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReplayError::WriteSnapshot { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let parts = replay.table.parts();
    let name = snapshot_name(parts.next_key);
    let final_path = dir.join(&name);
    let tmp_path = dir.join(format!("{name}.tmp"));
    {
        let file = File::create(&tmp_path).map_err(io(&tmp_path))?;
        let mut w = CrcWriter {
            inner: BufWriter::with_capacity(1 << 20, file),
            crc: crc32fast::Hasher::new(),
        };
        write_body(&mut w, replay).map_err(io(&tmp_path))?;
        let crc = w.crc.clone().finalize();
        let mut inner = w.inner;
        inner.write_all(&crc.to_le_bytes()).map_err(io(&tmp_path))?;
        let file = inner
            .into_inner()
            .map_err(|e| io(&tmp_path)(e.into_error()))?;
        file.sync_all().map_err(io(&tmp_path))?;
    }
    std::fs::rename(&tmp_path, &final_path).map_err(io(&final_path))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))?;
    // A writer killed mid-write leaves its temporary file behind; it was never a snapshot.
    if let Ok(entries) = std::fs::read_dir(dir) {
        for stale in entries.filter_map(|e| e.ok().map(|e| e.path())) {
            if stale.extension().is_some_and(|e| e == "tmp") && stale != tmp_path {
                let _ = std::fs::remove_file(&stale);
            }
        }
    }
    for old in list(dir).into_iter().skip(KEEP) {
        std::fs::remove_file(&old).map_err(io(&old))?;
    }
    Ok(final_path)
}

fn write_body(w: &mut impl Write, replay: &ReplayTable) -> std::io::Result<()> {
    let p = replay.table.parts();
    let len = p.next_key.min(p.capacity as u64) as usize;
    w.write_all(MAGIC)?;
    w.write_all(&FORMAT_VERSION.to_le_bytes())?;
    w.write_all(&(p.capacity as u64).to_le_bytes())?;
    w.write_all(&p.next_key.to_le_bytes())?;
    w.write_all(&replay.limiter.inserts.to_le_bytes())?;
    w.write_all(&replay.limiter.samples.to_le_bytes())?;
    w.write_all(&replay.rejected_non_finite.to_le_bytes())?;
    w.write_all(&replay.sampled.to_le_bytes())?;
    for s in replay.rng.state() {
        w.write_all(&s.to_le_bytes())?;
    }
    w.write_all(&(p.streams.len() as u64).to_le_bytes())?;
    for ((actor, env), tail) in p.streams {
        w.write_all(&actor.0.to_le_bytes())?;
        w.write_all(&env.0.to_le_bytes())?;
        w.write_all(&tail.episode.0.to_le_bytes())?;
        w.write_all(&tail.step.to_le_bytes())?;
        w.write_all(&tail.key.to_le_bytes())?;
        w.write_all(&[u8::from(tail.ended)])?;
    }
    w.write_all(bytemuck::cast_slice(&p.obs[..len * OBS_DIM]))?;
    w.write_all(bytemuck::cast_slice(&p.next_obs[..len * OBS_DIM]))?;
    w.write_all(bytemuck::cast_slice(&p.actions[..len * ACTION_DIM]))?;
    w.write_all(bytemuck::cast_slice(&p.rewards[..len]))?;
    w.write_all(&p.terminals[..len])?;
    w.write_all(&p.truncations[..len])?;
    w.write_all(&p.costs[..len])?;
    w.write_all(bytemuck::cast_slice(&p.prev[..len]))?;
    match &replay.priorities {
        None => w.write_all(&[0u8])?,
        Some(tree) => {
            w.write_all(&[1u8])?;
            w.write_all(&tree.alpha().to_le_bytes())?;
            let (leaves, max_priority) = tree.leaves_scaled(len);
            w.write_all(&max_priority.to_le_bytes())?;
            w.write_all(bytemuck::cast_slice(leaves))?;
        }
    }
    Ok(())
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(format!("truncated at byte {} (wanted {n} more)", self.at));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, String> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(u64::from_le_bytes(a))
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn vec<T: bytemuck::Pod>(&mut self, n: usize) -> Result<Vec<T>, String> {
        let bytes = self.take(n * std::mem::size_of::<T>())?;
        let mut v = vec![T::zeroed(); n];
        bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(bytes);
        Ok(v)
    }
}

/// Reads one snapshot; `template` is a fresh table built from the config, whose capacity,
/// sampler and limiter settings the snapshot must match.
pub fn read(path: &Path, template: &ReplayTable) -> Result<ReplayTable, ReplayError> {
    let fail = |reason: String| ReplayError::ReadSnapshot {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| fail(e.to_string()))?;
    if bytes.len() < MAGIC.len() + 4 {
        return Err(fail(format!("truncated: {} bytes", bytes.len())));
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    let stored = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if crc32fast::hash(body) != stored {
        return Err(fail(
            "checksum mismatch: the file is corrupt or truncated".into(),
        ));
    }
    let mut r = Reader { bytes: body, at: 0 };
    if r.take(8).map_err(&fail)? != MAGIC {
        return Err(fail("not a replay snapshot (bad magic)".into()));
    }
    let version = r.u32().map_err(&fail)?;
    if !(1..=FORMAT_VERSION).contains(&version) {
        return Err(fail(format!(
            "format version {version}, this build reads 1..={FORMAT_VERSION}"
        )));
    }
    let capacity = r.u64().map_err(&fail)? as usize;
    if capacity != template.table.capacity() {
        return Err(ReplayError::SnapshotMismatch {
            path: path.to_path_buf(),
            found: format!("capacity {capacity}"),
            expected: format!("replay.capacity {}", template.table.capacity()),
        });
    }
    let next_key = r.u64().map_err(&fail)?;
    let mut out = template.clone();
    out.limiter.inserts = r.u64().map_err(&fail)?;
    out.limiter.samples = r.u64().map_err(&fail)?;
    out.rejected_non_finite = r.u64().map_err(&fail)?;
    out.sampled = r.u64().map_err(&fail)?;
    let mut state = [0u64; 4];
    for s in &mut state {
        *s = r.u64().map_err(&fail)?;
    }
    out.rng = Rng::from_state(state);
    let n_streams = r.u64().map_err(&fail)?;
    let mut streams = BTreeMap::new();
    for _ in 0..n_streams {
        let actor = ActorId(r.u32().map_err(&fail)?);
        let env = EnvId(r.u32().map_err(&fail)?);
        let episode = EpisodeId(r.u64().map_err(&fail)?);
        let step = r.u32().map_err(&fail)?;
        let key = r.u64().map_err(&fail)?;
        let ended = r.u8().map_err(&fail)? != 0;
        streams.insert(
            (actor, env),
            StreamTail {
                episode,
                step,
                key,
                ended,
            },
        );
    }
    let len = next_key.min(capacity as u64) as usize;
    let pad = |mut v: Vec<f32>, n: usize| {
        v.resize(n, 0.0);
        v
    };
    let obs = pad(
        r.vec::<f32>(len * OBS_DIM).map_err(&fail)?,
        capacity * OBS_DIM,
    );
    let next_obs = pad(
        r.vec::<f32>(len * OBS_DIM).map_err(&fail)?,
        capacity * OBS_DIM,
    );
    let actions = pad(
        r.vec::<f32>(len * ACTION_DIM).map_err(&fail)?,
        capacity * ACTION_DIM,
    );
    let rewards = pad(r.vec::<f32>(len).map_err(&fail)?, capacity);
    let mut terminals = r.vec::<u8>(len).map_err(&fail)?;
    terminals.resize(capacity, 0);
    let mut truncations = r.vec::<u8>(len).map_err(&fail)?;
    truncations.resize(capacity, 0);
    let mut costs = if version >= 2 {
        r.vec::<u8>(len).map_err(&fail)?
    } else {
        Vec::new()
    };
    costs.resize(capacity, 0);
    let mut prev = r.vec::<u64>(len).map_err(&fail)?;
    prev.resize(capacity, crate::table::NO_KEY);
    let prioritized = r.u8().map_err(&fail)? != 0;
    match (&template.priorities, prioritized) {
        (None, false) => {}
        (Some(t), true) => {
            let alpha = r.f64().map_err(&fail)?;
            let max_priority = r.f64().map_err(&fail)?;
            let leaves = r.vec::<f64>(len).map_err(&fail)?;
            if alpha != t.alpha() {
                return Err(ReplayError::SnapshotMismatch {
                    path: path.to_path_buf(),
                    found: format!("priority exponent {alpha}"),
                    expected: format!("replay.priority_exponent {}", t.alpha()),
                });
            }
            out.priorities = Some(PriorityTree::from_leaves(
                capacity,
                alpha,
                max_priority,
                &leaves,
            ));
        }
        (template_tree, _) => {
            let name = |p: bool| if p { "prioritized" } else { "uniform" };
            return Err(ReplayError::SnapshotMismatch {
                path: path.to_path_buf(),
                found: format!("a {} sampler", name(prioritized)),
                expected: format!("replay.sampler = {}", name(template_tree.is_some())),
            });
        }
    }
    if r.at != body.len() {
        return Err(fail(format!(
            "{} unexpected trailing bytes",
            body.len() - r.at
        )));
    }
    out.table = Table::from_parts(
        capacity,
        next_key,
        obs,
        next_obs,
        actions,
        rewards,
        terminals,
        truncations,
        costs,
        prev,
        streams,
    );
    Ok(out)
}

/// What restoring found.
#[derive(Debug)]
pub struct Restored {
    /// The newest valid snapshot's table, or the fresh template if none was valid.
    pub replay: ReplayTable,
    /// The file restored, if any.
    pub from: Option<PathBuf>,
    /// Snapshots that were skipped, newest first, with the reason.
    pub skipped: Vec<ReplayError>,
}

/// Restores the newest valid snapshot in `dir`; corrupt ones are skipped and reported. A
/// snapshot of another capacity or sampler is an error: the config does not fit the run.
pub fn restore(dir: &Path, template: ReplayTable) -> Result<Restored, ReplayError> {
    let mut skipped = Vec::new();
    for path in list(dir) {
        match read(&path, &template) {
            Ok(replay) => {
                return Ok(Restored {
                    replay,
                    from: Some(path),
                    skipped,
                })
            }
            Err(e @ ReplayError::SnapshotMismatch { .. }) => return Err(e),
            Err(e) => skipped.push(e),
        }
    }
    Ok(Restored {
        replay: template,
        from: None,
        skipped,
    })
}
