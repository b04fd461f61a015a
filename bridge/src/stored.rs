//! What the learner host's bridge has stored, kept on disk so that a restarted bridge (the
//! launcher restarts a child that died) goes on with the same counts and the same
//! de-duplication: a batch stored before the restart and sent again because its
//! acknowledgement was lost is acknowledged as a duplicate, not stored twice, and the report
//! at the end counts the whole run, not the last process.
//!
//! The file is `bridge-stored.json` beside the hosts file (the run's folder). It is rewritten
//! after every stored batch, as a temporary file renamed over the old one, without fsync: it
//! must outlive the process, not the machine. A process killed between a publish and this write
//! may store that one batch again when it is resent. A file of another run (a folder used
//! again) is replaced, saying so; one that does not parse is an error that names it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::seen::Seen;
use crate::BridgeError;

/// The file's name, beside the hosts file.
pub const STORED_FILE: &str = "bridge-stored.json";

/// The stored counts and sequence numbers of one run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stored {
    /// The run they belong to.
    pub run: String,
    /// Transitions (PPO: env steps of segments) published, by remote actor id.
    pub transitions: BTreeMap<u32, u64>,
    /// PPO's rollout segments published.
    pub segments: u64,
    /// Episode summaries published.
    pub episodes: u64,
    /// Batches received again after they were stored.
    pub duplicates: u64,
    /// Stored sequence numbers per sending bridge (its host epoch).
    pub seen: HashMap<u64, Seen>,
}

impl Stored {
    /// Where it is kept for `hosts_file`.
    pub fn path_beside(hosts_file: &Path) -> PathBuf {
        hosts_file.with_file_name(STORED_FILE)
    }

    /// The state `path` holds for `run`: empty if there is no file, or if it is another
    /// run's (said on stderr).
    pub fn load(path: &Path, run: &str) -> Result<Self, BridgeError> {
        let fresh = || Self {
            run: run.to_string(),
            ..Self::default()
        };
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(fresh()),
            Err(source) => {
                return Err(BridgeError::Io {
                    path: path.to_path_buf(),
                    source,
                })
            }
        };
        let s: Self = serde_json::from_str(&text).map_err(|e| {
            BridgeError::Config(format!(
                "{}: not the bridge's stored state ({e}); move it away to start the counts again",
                path.display()
            ))
        })?;
        if s.run != run {
            eprintln!(
                "bridge: {} belongs to run {:?}, not {run:?}: starting its counts afresh",
                path.display(),
                s.run
            );
            return Ok(fresh());
        }
        Ok(s)
    }

    /// Writes it to `path` (a temporary file renamed over the old one).
    pub fn save(&self, path: &Path) -> Result<(), BridgeError> {
        let io = |source| BridgeError::Io {
            path: path.to_path_buf(),
            source,
        };
        let text = serde_json::to_vec(self).map_err(|e| BridgeError::Config(e.to_string()))?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("alsac-stored-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("dir");
        d
    }

    #[test]
    fn the_state_survives_a_restart_and_another_runs_is_replaced() {
        let d = dir("roundtrip");
        let path = Stored::path_beside(&d.join("remote-hosts.json"));
        assert_eq!(path, d.join(STORED_FILE));
        let mut s = Stored::load(&path, "run-a").expect("no file: empty");
        assert_eq!(s.transitions.len(), 0);
        s.transitions.insert(4, 640);
        s.segments = 3;
        s.episodes = 7;
        s.duplicates = 1;
        let seen = s.seen.entry(99).or_default();
        for q in [0, 1, 2, 5] {
            seen.insert(q);
        }
        s.save(&path).expect("save");
        let back = Stored::load(&path, "run-a").expect("load");
        assert_eq!(back, s);
        assert!(back.seen[&99].contains(5) && back.seen[&99].contains(1));
        assert!(!back.seen[&99].contains(3), "a gap stays a gap");
        let other = Stored::load(&path, "run-b").expect("another run's");
        assert_eq!(other.run, "run-b");
        assert!(other.transitions.is_empty() && other.seen.is_empty());
        std::fs::write(&path, "{not json").expect("write");
        let err = Stored::load(&path, "run-a").expect_err("garbage");
        assert!(err.to_string().contains(STORED_FILE), "{err}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
