//! `[ppo]`: PPO's hyperparameters and its on-policy data path (used when `learner.algorithm =
//! "ppo"`). The defaults are Stable-Baselines3's PPO defaults, with the exceptions named on the
//! fields; `learner::ppo` documents the algorithm.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::check::Fields;
use super::ConfigError;

/// `[ppo]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam's learning rate, for both networks. Default 3e-4.
    pub learning_rate: f64,
    /// Discount. Default 0.99.
    pub gamma: f64,
    /// GAE's lambda. Default 0.95.
    pub gae_lambda: f64,
    /// The surrogate's clip epsilon. Default 0.2.
    pub clip_range: f64,
    /// The value loss's clip around the collecting value (absent: unclipped). Default absent,
    /// as in SB3: Andrychowicz et al. 2021 ("What matters in on-policy RL") found value
    /// clipping hurts, and with returns of tens of reward units a clip of 0.2 lets the value
    /// move only 0.2 an iteration.
    pub clip_range_vf: Option<f64>,
    /// Weight of the entropy bonus. Default 0 (SB3).
    pub ent_coef: f64,
    /// Weight of the value loss. Default 0.5.
    pub vf_coef: f64,
    /// Passes over each rollout. Default 10.
    pub epochs: u32,
    /// Minibatch size. Default 64.
    pub minibatch_size: u32,
    /// The global gradient norm's bound. Default 0.5.
    pub max_grad_norm: f64,
    /// Stop an iteration's epochs once the approximate KL passes 1.5 x this (absent: never).
    /// Default 0.015 (SB3 has none by default).
    pub target_kl: Option<f64>,
    /// The policy's initial log-std. Default 0 (std 1).
    pub log_std_init: f64,
    /// Normalise the advantages within each minibatch. Default true.
    pub normalize_advantages: bool,
    /// Normalise each observation feature by the running mean and std of every state the
    /// learner has trained on (updated at each iteration's start, as SB3's `VecNormalize` does
    /// during collection), in both networks; the statistics travel with the weights. Default
    /// false.
    pub normalize_observations: bool,
    /// Steps of one env in one rollout segment (T). Default 256.
    pub segment_steps: u32,
    /// Segments per iteration (N); 0 means one per env of every actor, local and remote
    /// (`run.actors + remote.actors`: on a learner host every remote slot is expected to be
    /// filled). Default 0 (8 segments of 256 steps with 2 actors x 4 envs: 2,048 steps, SB3's
    /// `n_steps` per iteration).
    pub segments_per_iteration: u32,
    /// Segments collected by a policy more than this many iterations older than the learner's
    /// are dropped (and counted). Default 1: the actors collect the next segment while the
    /// learner runs its epochs on the last.
    pub max_policy_lag: u64,
    /// `[ppo.lagrangian]`: a constraint on the share of colliding steps, held by a multiplier
    /// the learner adapts (absent: none, the env's reward alone). Default absent.
    pub lagrangian: Option<LagrangianConfig>,
}

/// `[ppo.lagrangian]`: constrained PPO (PPO-Lagrangian, Ray et al. 2019, with the PID update of
/// Stooke et al. 2020). Each iteration trains on `reward - multiplier x cost`, where cost is 1 on
/// a step that ends with an arm link within `env.collision_distance_m` of an obstacle; the
/// multiplier follows the rollout's cost rate `c` against `cost_limit` `d`:
/// `I <- max(0, I + ki (c - d))`, `multiplier = max(0, I + kp (c - d))` (with `kp_below` for
/// `kp` where `c < d`, if given), with `I` starting at `multiplier_init`. The env's own
/// collision term (`env.reward_collision`) still applies; set it to 0 to let the multiplier be
/// the whole collision cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LagrangianConfig {
    /// The share of colliding steps allowed, in (0, 1). Default 0.2 (issue 14's 80% safety).
    pub cost_limit: f64,
    /// The multiplier before the first iteration, in reward units per colliding step. Default 1.
    pub multiplier_init: f64,
    /// The integral gain: the multiplier's change per iteration per unit of cost-rate error.
    /// Default 0.05 (an error of 0.1 moves it 0.005 an iteration, 1 in 200 iterations).
    pub ki: f64,
    /// The proportional gain on the iteration's error. Default 1.
    pub kp: f64,
    /// The proportional gain while the cost rate is under the limit; absent, `kp` (the PID
    /// update's symmetric term). 0 makes the term one-sided: it answers a cost rate over the
    /// limit at once, and never lowers the multiplier below its integral while the policy is
    /// safer than asked (at 5 on both sides it did, and a run crossed into tracking sooner,
    /// research/LOG.md). Default absent.
    pub kp_below: Option<f64>,
}

impl LagrangianConfig {
    /// Range checks, each error naming `<f's prefix><field>`.
    pub(crate) fn validate(&self, f: &Fields<'_>) -> Result<(), ConfigError> {
        f.unit("cost_limit", self.cost_limit, false)?;
        for (field, v) in [
            ("multiplier_init", self.multiplier_init),
            ("ki", self.ki),
            ("kp", self.kp),
            ("kp_below", self.kp_below.unwrap_or(0.0)),
        ] {
            if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                return Err(f.invalid(field, format!("must lie in [0, 1e6], got {v}")));
            }
        }
        Ok(())
    }
}

impl Default for LagrangianConfig {
    fn default() -> Self {
        Self {
            cost_limit: 0.2,
            multiplier_init: 1.0,
            ki: 0.05,
            kp: 1.0,
            kp_below: None,
        }
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            epochs: 10,
            minibatch_size: 64,
            max_grad_norm: 0.5,
            target_kl: Some(0.015),
            log_std_init: 0.0,
            normalize_advantages: true,
            normalize_observations: false,
            segment_steps: 256,
            segments_per_iteration: 0,
            max_policy_lag: 1,
            lagrangian: None,
        }
    }
}

impl PpoConfig {
    /// Segments per iteration for `actors` actors of `envs` envs each.
    pub fn segments(&self, actors: u32, envs: u32) -> u32 {
        if self.segments_per_iteration == 0 {
            actors.saturating_mul(envs).max(1)
        } else {
            self.segments_per_iteration
        }
    }

    /// Range checks, each error naming `ppo.<field>`.
    pub fn validate(&self, origin: &Path) -> Result<(), ConfigError> {
        let f = Fields::new(origin, "ppo.");
        f.positive("learning_rate", self.learning_rate)?;
        f.unit("gamma", self.gamma, true)?;
        f.unit("gae_lambda", self.gae_lambda, true)?;
        f.unit("clip_range", self.clip_range, false)?;
        if let Some(c) = self.clip_range_vf {
            f.positive("clip_range_vf", c)?;
        }
        f.non_negative("ent_coef", self.ent_coef)?;
        f.non_negative("vf_coef", self.vf_coef)?;
        f.positive("max_grad_norm", self.max_grad_norm)?;
        if let Some(k) = self.target_kl {
            f.positive("target_kl", k)?;
        }
        if !self.log_std_init.is_finite() {
            return Err(f.invalid(
                "log_std_init",
                format!("must be finite, got {}", self.log_std_init),
            ));
        }
        f.within("epochs", self.epochs, 1..=1_000)?;
        f.within("minibatch_size", self.minibatch_size, 1..=1 << 20)?;
        f.within("segment_steps", self.segment_steps, 1..=100_000)?;
        if self.segments_per_iteration > 4_096 {
            return Err(f.invalid(
                "segments_per_iteration",
                format!(
                    "must lie in 0..=4096 (0: one per env), got {}",
                    self.segments_per_iteration
                ),
            ));
        }
        if let Some(l) = &self.lagrangian {
            l.validate(&Fields::new(origin, "ppo.lagrangian."))?;
        }
        f.within("max_policy_lag", self.max_policy_lag, 0..=1000)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use crate::config::RunConfig;

    fn parse(ppo: &str) -> Result<RunConfig, String> {
        let text = format!("[learner]\nalgorithm = \"ppo\"\n\n{ppo}");
        RunConfig::from_toml_str(&text, Path::new("c.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn the_lagrangian_section_parses_and_bad_gains_name_their_field() {
        let c = parse("[ppo.lagrangian]\ncost_limit = 0.15\nkp = 5.0\nkp_below = 0.0\n")
            .expect("valid");
        let l = c.ppo.lagrangian.expect("the section");
        assert_eq!((l.cost_limit, l.kp, l.kp_below), (0.15, 5.0, Some(0.0)));
        // Absent, the proportional term is symmetric.
        let c = parse("[ppo.lagrangian]\n").expect("valid");
        assert_eq!(c.ppo.lagrangian.expect("the section").kp_below, None);
        for (bad, field) in [
            ("kp_below = -1.0", "ppo.lagrangian.kp_below"),
            ("kp = nan", "ppo.lagrangian.kp"),
            ("cost_limit = 1.0", "ppo.lagrangian.cost_limit"),
        ] {
            let e = parse(&format!("[ppo.lagrangian]\n{bad}\n")).expect_err(bad);
            assert!(e.contains(field) && e.contains("c.toml"), "{bad}: {e}");
        }
    }
}
