//! The actor's transitions ledger: a small file that outlives the process, so that what an
//! actor published is known even after a SIGKILL, when no report is printed. The launcher gives
//! each actor `<run>/ledger/actor-N.bin` and reads them at the end (`summary.json`); the soak
//! test adds them up against the replay server's count.
//!
//! Five little-endian u64: the starts of this actor, transitions held back at a stop,
//! transitions published, transitions in flight and transitions uncertain. A batch is entered
//! as in flight before it is handed to the transport, and moved to published (or held back)
//! after, each move in one `pwrite` over adjacent counters (a killed process completes a write
//! it is in, or never starts it), so no transition is ever in two counters. A start that finds a batch
//! in flight moves it to `uncertain`: a kill came while that batch was being
//! sent, and it may or may not have reached the replay server. So every transition an actor
//! ever handed to the transport is in `published + uncertain`, and `uncertain` is at most one
//! batch per kill.

use std::io;
use std::path::{Path, PathBuf};

use alsac_common::counter_file::{self, CounterFile};

const STARTS: usize = 0;
const HELD_BACK: usize = 1;
const PUBLISHED: usize = 2;
const IN_FLIGHT: usize = 3;
const UNCERTAIN: usize = 4;
const WORDS: usize = 5;

/// The counters of one actor over all its starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct LedgerCounts {
    /// Processes that opened the ledger (1 + restarts).
    pub starts: u64,
    /// Transitions handed to the transport and accepted by it.
    pub published: u64,
    /// Transitions dropped at a stop because the replay's rate limiter held the queue full.
    pub held_back: u64,
    /// Transitions of a batch being sent when a process was killed: delivered or not.
    pub uncertain: u64,
}

/// Why the ledger could not be kept.
#[derive(Debug, thiserror::Error)]
#[error("transitions ledger {path}: {source}")]
pub struct LedgerError {
    /// The file.
    pub path: PathBuf,
    /// The cause.
    pub source: io::Error,
}

/// An open ledger.
#[derive(Debug)]
pub struct Ledger {
    file: CounterFile<WORDS>,
    counts: LedgerCounts,
}

/// The counts of a ledger's words (a batch in flight counts as uncertain).
fn counts_of(w: &[u64; WORDS]) -> LedgerCounts {
    LedgerCounts {
        starts: w[STARTS],
        published: w[PUBLISHED],
        held_back: w[HELD_BACK],
        uncertain: w[UNCERTAIN] + w[IN_FLIGHT],
    }
}

impl Ledger {
    /// Opens (or creates) the ledger at `path` for a new start: counts the start, and moves a
    /// batch the previous process left in flight to `uncertain`.
    pub fn open(path: &Path) -> Result<Self, LedgerError> {
        let err = |source| LedgerError {
            path: path.to_path_buf(),
            source,
        };
        let (file, words) = CounterFile::open(path).map_err(err)?;
        let mut counts = counts_of(&words);
        counts.starts += 1;
        let mut words = [0u64; WORDS];
        words[STARTS] = counts.starts;
        words[HELD_BACK] = counts.held_back;
        words[PUBLISHED] = counts.published;
        words[UNCERTAIN] = counts.uncertain;
        file.write(0, &words).map_err(err)?;
        Ok(Self { file, counts })
    }

    fn write(&self, from: usize, words: &[u64]) -> Result<(), LedgerError> {
        self.file.write(from, words).map_err(|source| LedgerError {
            path: self.file.path().to_path_buf(),
            source,
        })
    }

    /// Enters a batch of `n` transitions as in flight, before it is sent.
    pub fn sending(&mut self, n: u64) -> Result<(), LedgerError> {
        self.write(IN_FLIGHT, &[n])
    }

    /// Moves the batch in flight, `n` transitions, to published.
    pub fn sent(&mut self, n: u64) -> Result<(), LedgerError> {
        self.counts.published += n;
        self.write(PUBLISHED, &[self.counts.published, 0])
    }

    /// Moves the batch in flight, `n` transitions, to held back (the stop came while the
    /// limiter held it).
    pub fn held_back(&mut self, n: u64) -> Result<(), LedgerError> {
        self.counts.held_back += n;
        self.write(
            HELD_BACK,
            &[self.counts.held_back, self.counts.published, 0],
        )
    }

    /// The counts so far.
    pub fn counts(&self) -> LedgerCounts {
        self.counts
    }
}

/// Reads a ledger without opening it for a start (a batch in flight counts as uncertain).
pub fn read(path: &Path) -> Result<LedgerCounts, LedgerError> {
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
    fn counts_survive_a_reopen_and_a_batch_in_flight_becomes_uncertain() {
        let dir = std::env::temp_dir().join(format!("alsac-ledger-{}", std::process::id()));
        let path = dir.join("actor-0.bin");
        let _ = std::fs::remove_dir_all(&dir);
        let mut l = Ledger::open(&path).expect("open");
        l.sending(16).expect("sending");
        l.sent(16).expect("sent");
        l.sending(16).expect("sending");
        l.held_back(16).expect("held back");
        // Killed while sending a batch of 8: the next start finds it in flight.
        l.sending(8).expect("sending");
        drop(l);
        assert_eq!(
            read(&path).expect("read"),
            LedgerCounts {
                starts: 1,
                published: 16,
                held_back: 16,
                uncertain: 8
            }
        );
        let mut again = Ledger::open(&path).expect("reopen");
        again.sending(4).expect("sending");
        again.sent(4).expect("sent");
        assert_eq!(
            again.counts(),
            LedgerCounts {
                starts: 2,
                published: 20,
                held_back: 16,
                uncertain: 8
            }
        );
        assert_eq!(read(&path).expect("read"), again.counts());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
