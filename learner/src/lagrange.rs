//! PPO-Lagrangian's multiplier (`[ppo.lagrangian]`): the constraint "at most `cost_limit` of the
//! steps collide" held by a multiplier on the collision cost that follows the measured cost
//! rate, with the PID update of Stooke, Achiam and Abbeel 2020 ("Responsive safety in
//! reinforcement learning by PID Lagrangian methods") without its derivative term: the
//! integral is the classic Lagrangian's gradient ascent on the multiplier, the proportional
//! term damps its overshoot (optionally one-sided: `kp_below`, its gain under the limit).
//! Each iteration trains on `reward - multiplier x cost`.
//!
//! Its state (the integral and the multiplier) is training state like Adam's moments and is
//! kept in a checkpoint's `optimizer` group under `lagrange.`, so that a resumed run goes on
//! with the multiplier the killed one had.

use std::collections::HashMap;

use alsac_common::config::LagrangianConfig;
use alsac_common::nets::candle::{DType, Device, Tensor};

use crate::algorithm::{AlgorithmError, CandleError};

/// Where the multiplier's state lives in the `optimizer` group of a checkpoint.
pub(super) const LAGRANGE_PREFIX: &str = "lagrange.";

/// The multiplier and its integral.
#[derive(Debug, Clone, PartialEq)]
pub struct Lagrange {
    cfg: LagrangianConfig,
    integral: f64,
    multiplier: f64,
}

impl Lagrange {
    /// Before the first iteration: both at `multiplier_init`.
    pub fn new(cfg: &LagrangianConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            integral: cfg.multiplier_init,
            multiplier: cfg.multiplier_init,
        }
    }

    /// The multiplier now.
    pub fn multiplier(&self) -> f64 {
        self.multiplier
    }

    /// Takes one rollout's cost rate (the share of its steps that collided) and returns the
    /// multiplier the iteration trains with.
    pub fn observe(&mut self, cost_rate: f64) -> f64 {
        let error = cost_rate - self.cfg.cost_limit;
        self.integral = (self.integral + self.cfg.ki * error).max(0.0);
        let kp = match self.cfg.kp_below {
            Some(below) if error < 0.0 => below,
            _ => self.cfg.kp,
        };
        self.multiplier = (self.integral + kp * error).max(0.0);
        self.multiplier
    }

    /// `rewards - multiplier x costs`, into `out`.
    pub fn shape(&self, rewards: &[f32], costs: &[f32], out: &mut Vec<f32>) {
        let m = self.multiplier as f32;
        out.clear();
        out.extend(rewards.iter().zip(costs).map(|(r, c)| r - m * c));
    }

    pub(super) fn tensors(&self, dev: &Device) -> Result<HashMap<String, Tensor>, CandleError> {
        let mut out = HashMap::new();
        out.insert(
            "integral".into(),
            Tensor::from_slice(&[self.integral], 1, dev)?,
        );
        out.insert(
            "multiplier".into(),
            Tensor::from_slice(&[self.multiplier], 1, dev)?,
        );
        Ok(out)
    }

    /// The state a checkpoint kept, for `cfg` (its gains and limit are the config's, which a
    /// resumed run may change).
    pub(super) fn from_tensors(
        cfg: &LagrangianConfig,
        t: &HashMap<String, Tensor>,
    ) -> Result<Self, AlgorithmError> {
        let get = |name: &str| -> Result<f64, AlgorithmError> {
            let v: Vec<f64> = t
                .get(name)
                .ok_or_else(|| AlgorithmError::Missing {
                    group: "optimizer".into(),
                    tensor: format!("{LAGRANGE_PREFIX}{name}"),
                })?
                .flatten_all()?
                .to_dtype(DType::F64)?
                .to_vec1()?;
            match v[..] {
                [x] if x.is_finite() && x >= 0.0 => Ok(x),
                _ => Err(CandleError::Msg(format!(
                    "{LAGRANGE_PREFIX}{name}: {v:?}, want one finite value >= 0"
                ))
                .into()),
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            integral: get("integral")?,
            multiplier: get("multiplier")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LagrangianConfig {
        LagrangianConfig {
            cost_limit: 0.2,
            multiplier_init: 1.0,
            ki: 0.1,
            kp: 2.0,
            kp_below: None,
        }
    }

    #[test]
    fn the_multiplier_rises_above_the_limit_and_falls_to_zero_below_it() {
        let mut l = Lagrange::new(&cfg());
        // 0.3 collide, 0.1 over: the integral gains 0.01 an iteration, the P term adds 0.2.
        let first = l.observe(0.3);
        assert!((first - 1.21).abs() < 1e-12, "{first}");
        for _ in 0..9 {
            l.observe(0.3);
        }
        assert!((l.multiplier() - 1.3).abs() < 1e-9, "{}", l.multiplier());
        // Below the limit it falls, and never below 0.
        for _ in 0..1000 {
            l.observe(0.0);
        }
        assert_eq!(l.multiplier(), 0.0);
        // The integral did not wind below 0: one iteration over the limit lifts it at once.
        assert!(l.observe(0.25) > 0.0);
    }

    #[test]
    fn a_one_sided_proportional_term_never_lowers_the_multiplier_below_its_integral() {
        let one_sided = LagrangianConfig {
            kp_below: Some(0.0),
            ..cfg()
        };
        let (mut l, mut sym) = (Lagrange::new(&one_sided), Lagrange::new(&cfg()));
        // 0.1 under the limit: both integrals fall by 0.01; only the symmetric term takes
        // kp x 0.1 = 0.2 more off.
        assert!((l.observe(0.1) - 0.99).abs() < 1e-12);
        assert!((sym.observe(0.1) - 0.79).abs() < 1e-12);
        // 0.1 over: both add kp x 0.1 = 0.2 at once, over the same integral.
        assert!((l.observe(0.3) - 1.2).abs() < 1e-12, "{}", l.multiplier());
        assert!((sym.observe(0.3) - 1.2).abs() < 1e-12);
    }

    #[test]
    fn shaping_charges_the_multiplier_on_colliding_steps_only() {
        let mut l = Lagrange::new(&cfg());
        l.observe(0.2); // at the limit: the multiplier stays 1
        let mut out = Vec::new();
        l.shape(&[1.0, 0.5, -0.25], &[0.0, 1.0, 1.0], &mut out);
        assert_eq!(out, vec![1.0, -0.5, -1.25]);
    }

    #[test]
    fn the_state_survives_a_checkpoint_and_bad_state_is_refused() {
        let mut l = Lagrange::new(&cfg());
        for c in [0.5, 0.4, 0.1] {
            l.observe(c);
        }
        let t = l.tensors(&Device::Cpu).expect("tensors");
        let back = Lagrange::from_tensors(&cfg(), &t).expect("restored");
        assert_eq!(back, l);
        let mut bad = t.clone();
        bad.insert(
            "multiplier".into(),
            Tensor::from_slice(&[f64::NAN], 1, &Device::Cpu).expect("nan"),
        );
        assert!(Lagrange::from_tensors(&cfg(), &bad).is_err());
        let mut missing = t;
        missing.remove("integral");
        let e = Lagrange::from_tensors(&cfg(), &missing).expect_err("missing");
        assert!(e.to_string().contains("lagrange.integral"), "{e}");
    }
}
