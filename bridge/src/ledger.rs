//! An actor host bridge's ledger: a small file that outlives the process, so that what it took
//! from its actors and what the learner host acknowledged are known even after a SIGKILL of
//! the host, when no report is printed. It is the bridge's half of the actor ledger
//! (`alsac_actor::ledger`): the actors count what they published into the host's services,
//! this counts what the bridge took from them and what came back acknowledged, so the host's
//! launcher can say how many transitions a kill lost (`alsac actors`' `summary.json`).
//!
//! Six little-endian u64, counted in transitions (episode summaries are not counted): starts,
//! taken (into the window, not yet answered), stored, duplicates (answered as stored before),
//! rejected (refused, not sent again), and unacknowledged: what a killed bridge left in its
//! window. Each answer moves its transitions out of `taken` into one of the answers in one
//! `pwrite` over adjacent words, so no transition is in two counters; a start moves what
//! `taken` still holds to `unacknowledged` (the window died with the process; the learner host
//! may have stored some of it and its acknowledgement was lost).

use std::io;
use std::path::{Path, PathBuf};

use alsac_common::counter_file::{self, CounterFile};

const STARTS: usize = 0;
const TAKEN: usize = 1;
const STORED: usize = 2;
const DUPLICATES: usize = 3;
const REJECTED: usize = 4;
const UNACKNOWLEDGED: usize = 5;
const WORDS: usize = 6;

/// The counters of one actor host's bridge over all its starts, in transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct BridgeCounts {
    /// Processes that opened the ledger (1 + restarts).
    pub starts: u64,
    /// In the window now (sent, not yet answered).
    pub in_window: u64,
    /// Acknowledged as stored.
    pub stored: u64,
    /// Acknowledged as stored before (a resend whose first copy got in).
    pub duplicates: u64,
    /// Refused by the learner host.
    pub rejected: u64,
    /// Left in the window by a bridge that was killed: lost, unless the learner host stored
    /// them and only the acknowledgement was lost.
    pub unacknowledged: u64,
}

/// Why the ledger could not be kept.
#[derive(Debug, thiserror::Error)]
#[error("bridge ledger {path}: {source}")]
pub struct LedgerError {
    /// The file.
    pub path: PathBuf,
    /// The cause.
    pub source: io::Error,
}

/// An open ledger.
#[derive(Debug)]
pub struct BridgeLedger {
    file: CounterFile<WORDS>,
    words: [u64; WORDS],
}

fn counts_of(w: &[u64; WORDS]) -> BridgeCounts {
    BridgeCounts {
        starts: w[STARTS],
        in_window: w[TAKEN],
        stored: w[STORED],
        duplicates: w[DUPLICATES],
        rejected: w[REJECTED],
        unacknowledged: w[UNACKNOWLEDGED],
    }
}

impl BridgeLedger {
    /// Opens (or creates) the ledger at `path` for a new start: counts the start and moves
    /// what a previous process left in its window to `unacknowledged`.
    pub fn open(path: &Path) -> Result<Self, LedgerError> {
        let err = |source| LedgerError {
            path: path.to_path_buf(),
            source,
        };
        let (file, mut words) = CounterFile::open(path).map_err(err)?;
        words[STARTS] += 1;
        words[UNACKNOWLEDGED] += words[TAKEN];
        words[TAKEN] = 0;
        let ledger = Self { file, words };
        ledger.write(0, WORDS)?;
        Ok(ledger)
    }

    fn write(&self, from: usize, to: usize) -> Result<(), LedgerError> {
        self.file
            .write(from, &self.words[from..to])
            .map_err(|source| LedgerError {
                path: self.file.path().to_path_buf(),
                source,
            })
    }

    /// `n` transitions go into the window.
    pub fn taken(&mut self, n: u64) -> Result<(), LedgerError> {
        self.words[TAKEN] += n;
        self.write(TAKEN, TAKEN + 1)
    }

    fn answered(&mut self, n: u64, counter: usize) -> Result<(), LedgerError> {
        self.words[TAKEN] = self.words[TAKEN].saturating_sub(n);
        self.words[counter] += n;
        // TAKEN and the answer's counter in one write (they are words 1..=4).
        self.write(TAKEN, counter + 1)
    }

    /// `n` transitions of the window were acknowledged as stored.
    pub fn stored(&mut self, n: u64) -> Result<(), LedgerError> {
        self.answered(n, STORED)
    }

    /// `n` transitions of the window were acknowledged as stored before.
    pub fn duplicate(&mut self, n: u64) -> Result<(), LedgerError> {
        self.answered(n, DUPLICATES)
    }

    /// `n` transitions of the window were refused.
    pub fn rejected(&mut self, n: u64) -> Result<(), LedgerError> {
        self.answered(n, REJECTED)
    }

    /// The counts so far.
    pub fn counts(&self) -> BridgeCounts {
        counts_of(&self.words)
    }
}

/// Reads a ledger without opening it for a start (what is in the window counts as such).
pub fn read(path: &Path) -> Result<BridgeCounts, LedgerError> {
    counter_file::read(path)
        .map(|w| counts_of(&w))
        .map_err(|source| LedgerError {
            path: path.to_path_buf(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_leave_the_window_and_a_restart_moves_the_window_to_unacknowledged() {
        let dir = std::env::temp_dir().join(format!("alsac-bridge-ledger-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("bridge.bin");
        let mut l = BridgeLedger::open(&path).expect("open");
        for _ in 0..4 {
            l.taken(64).expect("taken");
        }
        l.stored(64).expect("stored");
        l.duplicate(64).expect("duplicate");
        l.rejected(64).expect("rejected");
        let c = l.counts();
        assert_eq!(
            (c.in_window, c.stored, c.duplicates, c.rejected),
            (64, 64, 64, 64)
        );
        // Killed with 64 in the window: the file says so, and the next start counts them as
        // unacknowledged.
        drop(l);
        assert_eq!(read(&path).expect("read").in_window, 64);
        let mut again = BridgeLedger::open(&path).expect("reopen");
        let c = again.counts();
        assert_eq!((c.starts, c.in_window, c.unacknowledged), (2, 0, 64));
        again.taken(10).expect("taken");
        again.stored(10).expect("stored");
        drop(again);
        let c = read(&path).expect("read");
        assert_eq!(
            c,
            BridgeCounts {
                starts: 2,
                in_window: 0,
                stored: 74,
                duplicates: 64,
                rejected: 64,
                unacknowledged: 64,
            }
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_short_or_missing_file_reads_as_zeros_where_it_ends() {
        let dir =
            std::env::temp_dir().join(format!("alsac-bridge-ledger-s-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("bridge.bin");
        assert!(
            read(&path).is_err(),
            "a missing ledger is an error naming it"
        );
        std::fs::write(&path, 7u64.to_le_bytes()).expect("write");
        assert_eq!(read(&path).expect("read").starts, 7);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
