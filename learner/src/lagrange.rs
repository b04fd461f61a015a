//! The Lagrangian multiplier of PPO-Lagrangian (`[ppo.lagrangian]`) and SAC-Lagrangian
//! (`[learner.lagrangian]`): the constraint "at most `cost_limit` of the
//! steps collide" held by a multiplier on the collision cost that follows the measured cost
//! rate, with the PID update of Stooke, Achiam and Abbeel 2020 ("Responsive safety in
//! reinforcement learning by PID Lagrangian methods") without its derivative term: the
//! integral is the classic Lagrangian's gradient ascent on the multiplier, the proportional
//! term damps its overshoot (optionally one-sided: `kp_below`, its gain under the limit).
//! Each PPO iteration, or each SAC update, trains on `reward - multiplier x cost` (for SAC this
//! is RCPO's penalised reward, Tessler, Mankowitz and Mannor 2019, with the cost rate measured
//! from the actors' episodes: `process`).
//!
//! Its state (the integral and the multiplier) is training state like Adam's moments and is
//! kept in a checkpoint's `optimizer` group under `lagrange.` (PPO's and SAC's alike), so that a
//! resumed run goes on with the multiplier the killed one had, and SAC's partly filled
//! measurement window ([`CostWindow`]) with it: a resumed run steps the multiplier on the same
//! episodes the killed one would have.

use std::collections::HashMap;

use alsac_common::config::LagrangianConfig;
use alsac_common::nets::candle::{DType, Device, Tensor};

use crate::algorithm::{AlgorithmError, CandleError};

/// Where the multiplier's state lives in the `optimizer` group of a checkpoint.
pub(crate) const LAGRANGE_PREFIX: &str = "lagrange.";

/// The multiplier and its integral.
#[derive(Debug, Clone, PartialEq)]
pub struct Lagrange {
    cfg: LagrangianConfig,
    integral: f64,
    multiplier: f64,
    /// The episodes measured since the last step (SAC's; PPO steps on whole rollouts).
    window: CostWindow,
}

impl Lagrange {
    /// Before the first iteration: both at `multiplier_init`.
    pub fn new(cfg: &LagrangianConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            integral: cfg.multiplier_init,
            multiplier: cfg.multiplier_init,
            window: CostWindow::default(),
        }
    }

    /// The multiplier now.
    pub fn multiplier(&self) -> f64 {
        self.multiplier
    }

    /// The share of colliding steps allowed.
    pub fn limit(&self) -> f64 {
        self.cfg.cost_limit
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

    /// Adds one of the actors' finished episodes to the measurement window; when that is full
    /// (every [`LAGRANGE_WINDOW_STEPS`] env steps), steps the multiplier on its cost rate and
    /// returns the rate.
    pub fn observe_episode(&mut self, collision_steps: u32, length_steps: u32) -> Option<f64> {
        let rate = self.window.add(collision_steps, length_steps)?;
        self.observe(rate);
        Some(rate)
    }

    /// `rewards - multiplier x costs`, into `out`.
    pub fn shape(&self, rewards: &[f32], costs: &[f32], out: &mut Vec<f32>) {
        let m = self.multiplier as f32;
        out.clear();
        out.extend(rewards.iter().zip(costs).map(|(r, c)| r - m * c));
    }

    pub(crate) fn tensors(&self, dev: &Device) -> Result<HashMap<String, Tensor>, CandleError> {
        let mut out = HashMap::new();
        out.insert(
            "integral".into(),
            Tensor::from_slice(&[self.integral], 1, dev)?,
        );
        out.insert(
            "multiplier".into(),
            Tensor::from_slice(&[self.multiplier], 1, dev)?,
        );
        // Counts below 2^53 are exact in f64 (a window holds a few thousand steps).
        let window = [self.window.collided as f64, self.window.steps as f64];
        out.insert("window".into(), Tensor::from_slice(&window, 2, dev)?);
        Ok(out)
    }

    /// The state a checkpoint kept, for `cfg` (its gains and limit are the config's, which a
    /// resumed run may change).
    pub(crate) fn from_tensors(
        cfg: &LagrangianConfig,
        t: &HashMap<String, Tensor>,
    ) -> Result<Self, AlgorithmError> {
        let values = |name: &str| -> Result<Option<Vec<f64>>, AlgorithmError> {
            t.get(name)
                .map(|t| Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1()?))
                .transpose()
        };
        let bad = |name: &str, v: &[f64], want: &str| -> AlgorithmError {
            CandleError::Msg(format!("{LAGRANGE_PREFIX}{name}: {v:?}, want {want}")).into()
        };
        let get = |name: &str| -> Result<f64, AlgorithmError> {
            let v = values(name)?.ok_or_else(|| AlgorithmError::Missing {
                group: "optimizer".into(),
                tensor: format!("{LAGRANGE_PREFIX}{name}"),
            })?;
            match v[..] {
                [x] if x.is_finite() && x >= 0.0 => Ok(x),
                _ => Err(bad(name, &v, "one finite value >= 0")),
            }
        };
        // A checkpoint from before the window was kept (or PPO's, whose window stays empty)
        // resumes with an empty one.
        let window = match values("window")? {
            None => CostWindow::default(),
            Some(v) => {
                let count = |x: f64| (x.is_finite() && x >= 0.0 && x.fract() == 0.0).then_some(x);
                match v[..] {
                    [c, n] if count(c).is_some() && count(n).is_some() && c <= n => CostWindow {
                        collided: c as u64,
                        steps: n as u64,
                    },
                    _ => {
                        return Err(bad(
                            "window",
                            &v,
                            "[colliding steps, steps]: whole numbers, the first <= the second",
                        ))
                    }
                }
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            integral: get("integral")?,
            multiplier: get("multiplier")?,
            window,
        })
    }
}

/// Env steps of finished episodes per step of SAC's multiplier: one PPO iteration of the default
/// config (8 segments of 256 steps), so that `ki` and `kp` mean the same per env step in both.
pub const LAGRANGE_WINDOW_STEPS: u64 = 2_048;

/// The cost rate of the actors' recent episodes, for an off-policy learner that never sees
/// its own rollouts: colliding steps over steps of the episodes finished since the last full
/// window of [`LAGRANGE_WINDOW_STEPS`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CostWindow {
    collided: u64,
    steps: u64,
}

impl CostWindow {
    /// Adds one finished episode; returns the window's cost rate once it holds at least
    /// `LAGRANGE_WINDOW_STEPS` steps (and starts the next window).
    pub fn add(&mut self, collision_steps: u32, length_steps: u32) -> Option<f64> {
        self.collided += u64::from(collision_steps.min(length_steps));
        self.steps += u64::from(length_steps);
        if self.steps < LAGRANGE_WINDOW_STEPS {
            return None;
        }
        let rate = self.collided as f64 / self.steps as f64;
        *self = Self::default();
        Some(rate)
    }
}

impl Lagrange {
    /// Adds the state to a checkpoint's `optimizer` group (under `lagrange.`), where the
    /// algorithms' own restore never looks.
    pub fn save_into(
        &self,
        state: &mut crate::algorithm::AlgorithmState,
    ) -> Result<(), AlgorithmError> {
        let opt = state.groups.entry("optimizer".into()).or_default();
        Ok(self.insert_into(opt, &Device::Cpu)?)
    }

    /// Adds the state to an `optimizer` group being built (under `lagrange.`).
    pub(crate) fn insert_into(
        &self,
        opt: &mut HashMap<String, Tensor>,
        dev: &Device,
    ) -> Result<(), CandleError> {
        for (name, t) in self.tensors(dev)? {
            opt.insert(format!("{LAGRANGE_PREFIX}{name}"), t);
        }
        Ok(())
    }

    /// The multiplier kept under `lagrange.` in an `optimizer` group, or new (from the config)
    /// when the group keeps none: a run from before its config had a constraint.
    pub(crate) fn from_group(
        cfg: &LagrangianConfig,
        opt: Option<&HashMap<String, Tensor>>,
    ) -> Result<Self, AlgorithmError> {
        let saved: HashMap<String, Tensor> = opt
            .map(|opt| {
                opt.iter()
                    .filter_map(|(k, t)| {
                        k.strip_prefix(LAGRANGE_PREFIX)
                            .map(|n| (n.to_string(), t.clone()))
                    })
                    .collect()
            })
            .unwrap_or_default();
        if saved.is_empty() {
            Ok(Self::new(cfg))
        } else {
            Self::from_tensors(cfg, &saved)
        }
    }

    /// The multiplier of a resumed run: from `state`'s `optimizer` group, or new when it holds
    /// none (no checkpoint, or one from before the run had a constraint).
    pub fn resume(
        cfg: &LagrangianConfig,
        state: Option<&crate::algorithm::AlgorithmState>,
    ) -> Result<Self, AlgorithmError> {
        Self::from_group(cfg, state.and_then(|s| s.groups.get("optimizer")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cost_window_reports_once_per_2048_steps_of_episodes() {
        let mut w = CostWindow::default();
        for _ in 0..20 {
            assert_eq!(w.add(25, 100), None);
        }
        // The 21st episode fills the window: 21 x 25 of 2,100 steps collided.
        assert_eq!(w.add(25, 100), Some(0.25));
        // And the next window starts empty.
        assert_eq!(w.add(2_048, 2_048), Some(1.0));
        // A count above the length (a malformed summary) is capped at the length.
        assert_eq!(w.add(5_000, 2_048), Some(1.0));
        assert_eq!(w.add(0, 2_048), Some(0.0));
    }

    #[test]
    fn a_resumed_run_keeps_the_multiplier_and_a_new_one_starts_from_the_config() {
        let mut l = Lagrange::new(&cfg());
        l.observe(0.6);
        // And a window partly measured: 3 of the 21 episodes that fill it.
        for _ in 0..3 {
            assert_eq!(l.observe_episode(25, 100), None);
        }
        let mut state = crate::algorithm::AlgorithmState {
            algorithm: "sac".into(),
            groups: Default::default(),
            updates: 7,
            rng: [1, 2, 3, 4],
            log_alpha: Some(0.0),
        };
        assert_eq!(
            Lagrange::resume(&cfg(), Some(&state)).expect("new"),
            Lagrange::new(&cfg())
        );
        l.save_into(&mut state).expect("saved");
        let mut back = Lagrange::resume(&cfg(), Some(&state)).expect("resumed");
        assert_eq!(back, l);
        // The resumed window steps on the same episode the killed run's would have.
        for _ in 0..17 {
            assert_eq!(back.observe_episode(25, 100), None);
            l.observe_episode(25, 100);
        }
        assert_eq!(back.observe_episode(25, 100), Some(0.25));
        assert_eq!(l.observe_episode(25, 100), Some(0.25));
        assert_eq!(back, l);
        assert!(l.multiplier() > 0.0);
        assert_eq!(
            Lagrange::resume(&cfg(), None).expect("new"),
            Lagrange::new(&cfg())
        );
    }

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
        let mut missing = t.clone();
        missing.remove("integral");
        let e = Lagrange::from_tensors(&cfg(), &missing).expect_err("missing");
        assert!(e.to_string().contains("lagrange.integral"), "{e}");
        // A window of more colliding steps than steps, or of fractions, is refused by name;
        // a checkpoint without one (from before it was kept) starts an empty one.
        for window in [[5.0, 3.0], [0.5, 3.0], [f64::NAN, 3.0]] {
            let mut bad = t.clone();
            bad.insert(
                "window".into(),
                Tensor::from_slice(&window, 2, &Device::Cpu).expect("window"),
            );
            let e = Lagrange::from_tensors(&cfg(), &bad).expect_err("bad window");
            assert!(e.to_string().contains("lagrange.window"), "{e}");
        }
        let mut old = t;
        old.remove("window");
        assert_eq!(Lagrange::from_tensors(&cfg(), &old).expect("old"), l);
    }
}
