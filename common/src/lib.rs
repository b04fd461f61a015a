//! What crosses a process boundary in alsac: the wire vocabulary, the run config, the service
//! topology and the transport over iceoryx2 shared memory.
#![warn(missing_docs)]

pub mod config;
pub mod counter_file;
#[cfg(feature = "nets")]
pub mod nets;
pub mod process_args;
pub mod rng;
pub mod transport;
pub mod wire;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The id of one training run: part of every service name and of the iceoryx2 prefix, so two
/// runs on one machine never meet. ASCII letters, digits, `-` and `_`, 1 to 40 characters.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

/// Why a string cannot be a [`RunId`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunIdError {
    /// Empty or longer than 40 characters.
    #[error("run id must be 1 to 40 characters, got {0}")]
    Length(usize),
    /// A character outside `[A-Za-z0-9_-]`.
    #[error("run id may hold only ASCII letters, digits, '-' and '_', got {0:?}")]
    Character(char),
}

impl RunId {
    /// Checks and wraps a run id.
    pub fn new(id: &str) -> Result<Self, RunIdError> {
        if id.is_empty() || id.len() > 40 {
            return Err(RunIdError::Length(id.len()));
        }
        if let Some(c) = id
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
        {
            return Err(RunIdError::Character(c));
        }
        Ok(Self(id.to_string()))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A cooperative stop signal shared by a process's loops (set by SIGTERM/SIGINT or a test).
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A signal not yet raised.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every holder to stop.
    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// True once [`Shutdown::trigger`] was called.
    pub fn is_triggered(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The flag itself, for signal handlers (`signal_hook::flag::register`).
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.0.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_checked() {
        assert!(RunId::new("sac-env1_20261214").is_ok());
        assert_eq!(RunId::new(""), Err(RunIdError::Length(0)));
        assert_eq!(RunId::new("a/b"), Err(RunIdError::Character('/')));
        assert!(RunId::new(&"x".repeat(41)).is_err());
    }
}
