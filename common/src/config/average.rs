//! `[learner.actor_average]`: a running average of the actor's weights, kept by the learner
//! beside the actor it trains, saved in every checkpoint and used by `alsac eval` and the
//! shipped policy (the actors keep acting with the online weights).
//!
//! Why it exists (research/LOG.md, "The late actors averaged"): with the cost constraint the
//! final policy's place on the success-safety trade-off moves with the last swings of the
//! multiplier, while one actor whose weights are the mean of a run's late actors behaves as
//! the mean of their evaluations (within 0.2 points on three seeds). A run's result is then its
//! average rather than the luck of its last checkpoint.

use serde::{Deserialize, Serialize};

use super::check::Fields;
use super::ConfigError;

/// The average's schedule. After every update that brings the learner's count to
/// `from_update` or more, the average takes `rate x (online - average)`: with `tau = 0` the rate
/// is `1 / n` for the n-th actor averaged (the plain mean of every actor since averaging began,
/// as in stochastic weight averaging), otherwise `tau` (an exponential moving average). The
/// first actor averaged is copied. Before that there is no average and the online actor is the
/// run's policy. The learner saves the average with the number of actors in it, so a resumed
/// run continues the same mean; a run resumed from a checkpoint without an average (the table
/// added on resume) begins it at its next update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorAverage {
    /// The update count from which the actor is averaged.
    pub from_update: u64,
    /// 0 for the plain mean since averaging began, otherwise the moving average's rate in
    /// (0, 1].
    pub tau: f64,
}

impl ActorAverage {
    /// The share of the online actor the average takes after the update that brought the count
    /// to `updates`, when it already holds `averaged` actors: `None` before `from_update`, 1 (a
    /// copy) for the first.
    pub fn rate(&self, updates: u64, averaged: u64) -> Option<f64> {
        if updates < self.from_update {
            None
        } else if averaged == 0 {
            Some(1.0)
        } else if self.tau > 0.0 {
            Some(self.tau)
        } else {
            Some(1.0 / (averaged + 1) as f64)
        }
    }

    /// Range checks, each error naming `learner.actor_average.<field>`.
    pub(crate) fn validate(&self, f: &Fields<'_>) -> Result<(), ConfigError> {
        f.within("tau", self.tau, 0.0..=1.0)
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::config::RunConfig;

    #[test]
    fn the_plain_mean_weighs_every_actor_alike_and_the_moving_one_by_tau() {
        let mean = ActorAverage {
            from_update: 10,
            tau: 0.0,
        };
        assert_eq!(mean.rate(9, 0), None);
        assert_eq!(mean.rate(10, 0), Some(1.0));
        assert_eq!(mean.rate(11, 1), Some(0.5));
        assert_eq!(mean.rate(13, 3), Some(0.25));
        // Begun late (a resume that added the table): the count, not the update, decides.
        assert_eq!(mean.rate(500, 0), Some(1.0));
        assert_eq!(mean.rate(501, 1), Some(0.5));
        // Averaging 1, 2, 3, 4 with those rates gives their mean.
        let (mut avg, mut n) = (0.0, 0);
        for (u, x) in (10..14).zip([1.0, 2.0, 3.0, 4.0]) {
            let r = mean.rate(u, n).expect("averaging");
            avg += r * (x - avg);
            n += 1;
        }
        assert!((avg - 2.5f64).abs() < 1e-12, "{avg}");
        let ema = ActorAverage {
            from_update: 0,
            tau: 0.01,
        };
        assert_eq!(ema.rate(1, 0), Some(1.0));
        assert_eq!(ema.rate(2, 1), Some(0.01));
        assert_eq!(ema.rate(1_000_000, 999_999), Some(0.01));
    }

    #[test]
    fn the_table_parses_and_bad_values_name_their_field() {
        let text = "[learner.actor_average]\nfrom_update = 150000\ntau = 0.0\n";
        let c = RunConfig::from_toml_str(text, Path::new("a.toml")).expect("parses and is valid");
        assert_eq!(
            c.learner.actor_average.map(|a| a.from_update),
            Some(150_000)
        );
        for bad in ["tau = 1.5", "tau = -0.1", "tau = nan"] {
            let text = format!("[learner.actor_average]\nfrom_update = 1\n{bad}\n");
            let e = RunConfig::from_toml_str(&text, Path::new("b.toml"))
                .expect_err(bad)
                .to_string();
            assert!(
                e.contains("b.toml") && e.contains("learner.actor_average.tau"),
                "{bad}: {e}"
            );
        }
        let text =
            "[learner]\nalgorithm = \"ppo\"\n[learner.actor_average]\nfrom_update = 1\ntau = 0.0\n";
        let e = RunConfig::from_toml_str(text, Path::new("c.toml"))
            .expect_err("ppo keeps no average")
            .to_string();
        assert!(e.contains("learner.actor_average"), "{e}");
    }
}
