//! `[learner.actor_lr_anneal]`: the actor's learning rate lowered linearly over a stretch of
//! updates, so that the policy a run ends with moves less between its last checkpoints.
//!
//! Why it exists (research/LOG.md, "A steadier final policy"): with the cost constraint, the
//! final policies of three seeds lay about 5 points apart along the same success-safety
//! trade-off, while the mean of all their checkpoints sat where the constraint put it. A
//! smaller step at the end lets the actor average its gradient over more of the multiplier's
//! swings instead of following the last one.

use serde::{Deserialize, Serialize};

use super::check::Fields;
use super::ConfigError;

/// The actor learning rate's schedule: `actor_lr` up to `from_update`, then a straight line
/// down to `final_factor x actor_lr` at `to_update`, and that after it. Absent: constant.
/// Updates are the learner's update count (TD3's critic updates, of which every
/// `td3_policy_delay`-th steps the actor); a resumed run continues the schedule from its
/// checkpoint's count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorLrAnneal {
    /// The update count where the decrease starts.
    pub from_update: u64,
    /// The update count where it ends (after `from_update`).
    pub to_update: u64,
    /// The rate's share of `actor_lr` from `to_update` on, in [0, 1].
    pub final_factor: f64,
}

impl ActorLrAnneal {
    /// The factor of `actor_lr` for the update that follows `updates` finished ones.
    pub fn factor(&self, updates: u64) -> f64 {
        if updates <= self.from_update {
            1.0
        } else if updates >= self.to_update {
            self.final_factor
        } else {
            let done =
                (updates - self.from_update) as f64 / (self.to_update - self.from_update) as f64;
            1.0 - (1.0 - self.final_factor) * done
        }
    }

    /// Range checks, each error naming `learner.actor_lr_anneal.<field>`.
    pub(crate) fn validate(&self, f: &Fields<'_>) -> Result<(), ConfigError> {
        if self.to_update <= self.from_update {
            return Err(f.invalid(
                "to_update",
                format!(
                    "must be after from_update ({}), got {}",
                    self.from_update, self.to_update
                ),
            ));
        }
        f.within("final_factor", self.final_factor, 0.0..=1.0)
    }
}

/// The actor's learning rate over a run: `learner.actor_lr` under `learner.actor_lr_anneal`
/// if there is one. Each engine keeps one and asks it before each actor step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActorLrSchedule {
    base: f64,
    anneal: Option<ActorLrAnneal>,
}

impl ActorLrSchedule {
    /// The schedule a learner config asks for.
    pub fn new(learner: &super::LearnerConfig) -> Self {
        Self {
            base: learner.actor_lr,
            anneal: learner.actor_lr_anneal,
        }
    }

    /// The rate for the update that follows `updates` finished ones.
    pub fn at(&self, updates: u64) -> f64 {
        self.anneal
            .map_or(self.base, |a| self.base * a.factor(updates))
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::config::RunConfig;

    #[test]
    fn the_factor_is_one_then_a_line_then_the_floor() {
        let a = ActorLrAnneal {
            from_update: 100,
            to_update: 300,
            final_factor: 0.2,
        };
        assert_eq!(a.factor(0), 1.0);
        assert_eq!(a.factor(100), 1.0);
        assert!((a.factor(200) - 0.6).abs() < 1e-12);
        assert!((a.factor(250) - 0.4).abs() < 1e-12);
        assert_eq!(a.factor(300), 0.2);
        assert_eq!(a.factor(10_000), 0.2);
        let mut learner = crate::config::LearnerConfig {
            actor_lr: 5e-4,
            ..Default::default()
        };
        assert_eq!(ActorLrSchedule::new(&learner).at(200), 5e-4);
        learner.actor_lr_anneal = Some(a);
        assert!((ActorLrSchedule::new(&learner).at(200) - 3e-4).abs() < 1e-15);
    }

    #[test]
    fn the_table_parses_and_bad_values_name_their_field() {
        let text =
            "[learner.actor_lr_anneal]\nfrom_update = 10\nto_update = 20\nfinal_factor = 0.1\n";
        let c = RunConfig::from_toml_str(text, Path::new("a.toml")).expect("parses and is valid");
        assert_eq!(
            c.learner.actor_lr_anneal.map(|a| a.to_update),
            Some(20),
            "the table reaches the learner config"
        );
        for (bad, field) in [
            (
                "to_update = 10\nfinal_factor = 0.1",
                "learner.actor_lr_anneal.to_update",
            ),
            (
                "to_update = 20\nfinal_factor = 1.5",
                "learner.actor_lr_anneal.final_factor",
            ),
            (
                "to_update = 20\nfinal_factor = nan",
                "learner.actor_lr_anneal.final_factor",
            ),
        ] {
            let text = format!("[learner.actor_lr_anneal]\nfrom_update = 10\n{bad}\n");
            let e = RunConfig::from_toml_str(&text, Path::new("b.toml"))
                .expect_err(bad)
                .to_string();
            assert!(e.contains("b.toml") && e.contains(field), "{bad}: {e}");
        }
        let text = "[learner]\nalgorithm = \"ppo\"\n[learner.actor_lr_anneal]\nfrom_update = 1\nto_update = 2\nfinal_factor = 0.5\n";
        let e = RunConfig::from_toml_str(text, Path::new("c.toml"))
            .expect_err("ppo has its own rate")
            .to_string();
        assert!(e.contains("learner.actor_lr_anneal"), "{e}");
    }
}
