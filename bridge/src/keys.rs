//! The zenoh key expressions of a run. The run id is in every one, so that two runs on one
//! network never meet (and an envelope that still reaches the wrong run is rejected by its
//! header's run id).

use alsac_common::RunId;

/// The keys of one run: `alsac/<run id>/...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    /// The keys of `run` (a run id is ASCII letters, digits, `-` and `_`: a valid key chunk).
    pub fn new(run: &RunId) -> Self {
        Self {
            root: format!("alsac/{}", run.as_str()),
        }
    }

    /// Queryable of the learner host: an actor host joins (`Join` -> `Hello`).
    pub fn hello(&self) -> String {
        format!("{}/hello", self.root)
    }

    /// Queryable of the learner host: batches of one actor host, acknowledged one by one.
    pub fn up(&self, host: u64) -> String {
        format!("{}/up/{host:016x}", self.root)
    }

    /// What the learner host's queryable of batches declares.
    pub fn up_any(&self) -> String {
        format!("{}/up/*", self.root)
    }

    /// Weights, published by the learner host (and the newest one on query).
    pub fn weights(&self) -> String {
        format!("{}/weights", self.root)
    }

    /// The learner host's run has ended.
    pub fn stop(&self) -> String {
        format!("{}/stop", self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_holds_the_run_id_and_parses_as_a_key_expression() {
        let keys = Keys::new(&RunId::new("run-7_a").expect("valid id"));
        for k in [
            keys.hello(),
            keys.up(0xabc),
            keys.up_any(),
            keys.weights(),
            keys.stop(),
        ] {
            assert!(k.starts_with("alsac/run-7_a/"), "{k}");
            assert!(zenoh::key_expr::KeyExpr::try_from(k.clone()).is_ok(), "{k}");
        }
        assert_eq!(keys.up(0xabc), "alsac/run-7_a/up/0000000000000abc");
    }
}
