//! What every learning algorithm offers the learner loop ([`Algorithm`]), the batch it learns
//! from, and the pieces SAC and TD3 share: Gaussian noise from the seeded generator, target
//! pairing, Polyak averaging, and loading named tensors into variables with shape checks.

use std::collections::{BTreeMap, HashMap};

use alsac_common::nets::adam::{Adam, AdamStateError};
use alsac_common::nets::candle::{Device, Tensor, Var};
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};

/// candle's error type.
pub type CandleError = alsac_common::nets::candle::Error;

/// A training batch in plain floats: windows of K + 1 states (the state window is the first K,
/// the next-state window the last K).
#[derive(Debug, Clone, Copy)]
pub struct TrainBatch<'a> {
    /// B.
    pub batch_size: usize,
    /// K.
    pub history_len: usize,
    /// `[B][K+1][30]`.
    pub states: &'a [f32],
    /// `[B][K+1]`.
    pub mask: &'a [f32],
    /// `[B][3]`.
    pub actions: &'a [f32],
    /// `[B]`.
    pub rewards: &'a [f32],
    /// `[B]` 1 where the next state is terminal (a time-limit truncation is not: it bootstraps).
    pub terminals: &'a [f32],
    /// `[B]` importance weights (1 for uniform sampling).
    pub weights: &'a [f32],
    /// SAC-Lagrangian's cost term when it has a cost critic (`learner.cost_critic`); `None`
    /// otherwise (RCPO charges the rewards instead, before the batch is made).
    pub cost: Option<CostTerm<'a>>,
}

/// The costs of a batch and the multiplier the actor is charged per unit of `Q_c`.
#[derive(Debug, Clone, Copy)]
pub struct CostTerm<'a> {
    /// `[B]` 1 where the step collided.
    pub costs: &'a [f32],
    /// The Lagrangian multiplier in the critics' units (times `learner.reward_scale`).
    pub multiplier: f32,
}

impl<'a> TrainBatch<'a> {
    /// The columns of a sampled batch an update reads: the keys serve the process's priority
    /// updates, and a truncation bootstraps like any other step, so only `terminals` stops it.
    pub fn of(b: &alsac_common::wire::SampledBatch<'a>) -> Self {
        Self {
            batch_size: b.layout.batch_size,
            history_len: b.layout.history_len,
            states: b.states,
            mask: b.mask,
            actions: b.actions,
            rewards: b.rewards,
            terminals: b.terminals,
            weights: b.weights,
            cost: None,
        }
    }

    /// Fails unless every column has the length B and K imply.
    pub fn check(&self) -> Result<(), AlgorithmError> {
        let (b, k) = (self.batch_size, self.history_len);
        let expect = |what: &'static str, len: usize, want: usize| {
            if len == want {
                Ok(())
            } else {
                Err(AlgorithmError::Batch { what, len, want })
            }
        };
        expect("states", self.states.len(), b * (k + 1) * OBS_DIM)?;
        expect("mask", self.mask.len(), b * (k + 1))?;
        expect("actions", self.actions.len(), b * ACTION_DIM)?;
        expect("rewards", self.rewards.len(), b)?;
        expect("terminals", self.terminals.len(), b)?;
        expect("weights", self.weights.len(), b)?;
        if let Some(c) = &self.cost {
            expect("costs", c.costs.len(), b)?;
            if !c.multiplier.is_finite() || c.multiplier < 0.0 {
                return Err(AlgorithmError::Multiplier(c.multiplier));
            }
        }
        if b == 0 || k == 0 {
            return Err(AlgorithmError::Batch {
                what: "batch_size and history_len",
                len: 0,
                want: 1,
            });
        }
        Ok(())
    }
}

/// The batch as tensors: state and next-state windows, and the per-item columns.
pub(crate) struct BatchTensors {
    pub s: Tensor,
    pub s_mask: Tensor,
    pub s2: Tensor,
    pub s2_mask: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub not_done: Tensor,
    pub weights: Tensor,
}

impl BatchTensors {
    pub(crate) fn new(batch: &TrainBatch, device: &Device) -> Result<Self, AlgorithmError> {
        batch.check()?;
        let (b, k) = (batch.batch_size, batch.history_len);
        let states = Tensor::from_slice(batch.states, (b, k + 1, OBS_DIM), device)?;
        let mask = Tensor::from_slice(batch.mask, (b, k + 1), device)?;
        Ok(Self {
            s: states.narrow(1, 0, k)?,
            s_mask: mask.narrow(1, 0, k)?,
            s2: states.narrow(1, 1, k)?,
            s2_mask: mask.narrow(1, 1, k)?,
            actions: Tensor::from_slice(batch.actions, (b, ACTION_DIM), device)?,
            rewards: Tensor::from_slice(batch.rewards, b, device)?,
            not_done: (1.0 - Tensor::from_slice(batch.terminals, b, device)?)?,
            weights: Tensor::from_slice(batch.weights, b, device)?,
        })
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    /// Critic loss (both critics).
    pub critic_loss: f32,
    /// Actor loss (the last one computed: TD3 updates its actor every few updates).
    pub actor_loss: f32,
    /// Temperature after the update (0 for TD3).
    pub alpha: f32,
    /// Mean -log pi of the batch, an entropy estimate (0 for TD3's deterministic actor).
    pub entropy: f32,
    /// Mean Q of the batch.
    pub mean_q: f32,
}

/// Why an update or a state transfer failed.
#[derive(Debug, thiserror::Error)]
pub enum AlgorithmError {
    /// A batch column has the wrong length for its batch size and history.
    #[error("batch column {what} holds {len} values, expected {want}")]
    Batch {
        /// The column.
        what: &'static str,
        /// Its length.
        len: usize,
        /// The length B, K imply.
        want: usize,
    },
    /// A tensor the networks need is not in the saved state.
    #[error("{group}: no tensor {tensor:?}")]
    Missing {
        /// `actor`, `critics`, `targets` or `optimizer`.
        group: String,
        /// The tensor's name.
        tensor: String,
    },
    /// A saved tensor's shape differs from the configured network's.
    #[error("{group}: tensor {tensor:?} has shape {found:?} but the configured network has {expected:?}")]
    Shape {
        /// `actor`, `critics`, `targets` or `optimizer`.
        group: String,
        /// The tensor's name.
        tensor: String,
        /// The network's shape.
        expected: Vec<usize>,
        /// The saved shape.
        found: Vec<usize>,
    },
    /// A saved tensor the networks do not have.
    #[error("{group}: tensor {tensor:?} belongs to no parameter of the configured network")]
    Unexpected {
        /// `actor`, `critics`, `targets` or `optimizer`.
        group: String,
        /// The tensor's name.
        tensor: String,
    },
    /// The state was saved by another algorithm.
    #[error("the state is {found}'s, this learner runs {expected}")]
    WrongAlgorithm {
        /// This learner's algorithm.
        expected: &'static str,
        /// The state's.
        found: String,
    },
    /// A loss or parameter became NaN or infinite.
    #[error("{what} is not finite after update {update}")]
    NonFinite {
        /// What.
        what: &'static str,
        /// The update.
        update: u64,
    },
    /// The cost term's multiplier is negative or not finite.
    #[error("the Lagrangian multiplier of the cost term is {0}, want a finite value >= 0")]
    Multiplier(f32),
    /// A cost critic was configured and the batch carries no cost term, or the other way.
    #[error("{0}")]
    CostTerm(&'static str),
    /// PPO asked of the off-policy loop.
    #[error("ppo is on-policy: it learns from the actors' rollout segments (learner::ppo_process), not from replay batches")]
    OnPolicy,
    /// candle failed.
    #[error(transparent)]
    Candle(#[from] CandleError),
}

impl AlgorithmError {
    fn from_adam(group: &str, e: AdamStateError) -> Self {
        match e {
            AdamStateError::Missing { name } => AlgorithmError::Missing {
                group: group.into(),
                tensor: name,
            },
            AdamStateError::Shape {
                name,
                found,
                expected,
            } => AlgorithmError::Shape {
                group: group.into(),
                tensor: name,
                expected,
                found,
            },
            AdamStateError::Candle(e) => AlgorithmError::Candle(e),
        }
    }
}

/// Everything an algorithm must save to continue exactly: named tensors in groups (one
/// safetensors file each), and the scalars a manifest carries.
#[derive(Debug, Clone)]
pub struct AlgorithmState {
    /// `sac` or `td3`.
    pub algorithm: String,
    /// `actor`, `critics`, `targets`, `optimizer` -> tensors by name.
    pub groups: BTreeMap<String, HashMap<String, Tensor>>,
    /// Updates done.
    pub updates: u64,
    /// The algorithm's noise generator.
    pub rng: [u64; 4],
    /// SAC's log-temperature (None for TD3).
    pub log_alpha: Option<f32>,
}

/// A learning algorithm as the learner loop drives it.
pub trait Algorithm: Send {
    /// `sac` or `td3`.
    fn name(&self) -> &'static str;
    /// One update from `batch`.
    fn update(&mut self, batch: &TrainBatch) -> Result<UpdateStats, AlgorithmError>;
    /// |TD error| of every item of the last batch, the new priorities.
    fn priorities(&self) -> &[f32];
    /// Updates done.
    fn updates(&self) -> u64;
    /// The actor's variables: the weights broadcast to the actors.
    fn policy_vars(&self) -> &VarMap;
    /// The deterministic action of each window `[B, K, 30]`, `[B, K]` -> `[B, 3]`.
    fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError>;
    /// An exploratory action of each window, drawn from this algorithm's generator.
    fn explore(&mut self, states: &Tensor, mask: &Tensor) -> Result<Tensor, AlgorithmError>;
    /// Everything needed to continue exactly.
    fn state(&self) -> Result<AlgorithmState, AlgorithmError>;
    /// Continues from `state`; nothing changes unless every tensor fits.
    fn restore(&mut self, state: &AlgorithmState) -> Result<(), AlgorithmError>;
}

/// `n` standard-normal floats (Box-Muller) from `rng`.
pub(crate) fn normal_noise(
    rng: &mut Rng,
    rows: usize,
    std: f64,
    device: &Device,
) -> Result<Tensor, CandleError> {
    let mut v = Vec::with_capacity(rows * ACTION_DIM + 1);
    normal_values(rng, rows, std, &mut v);
    Tensor::from_vec(v, (rows, ACTION_DIM), device)
}

/// `rows * 3` normal floats (Box-Muller) from `rng` into `out`, the values [`normal_noise`]
/// makes.
pub(crate) fn normal_values(rng: &mut Rng, rows: usize, std: f64, out: &mut Vec<f32>) {
    let n = rows * ACTION_DIM;
    out.clear();
    while out.len() < n {
        let u1 = rng.next_f64().max(1e-12);
        let u2 = rng.next_f64();
        let r = (-2.0 * u1.ln()).sqrt() * std;
        out.push((r * (std::f64::consts::TAU * u2).cos()) as f32);
        out.push((r * (std::f64::consts::TAU * u2).sin()) as f32);
    }
    out.truncate(n);
}

fn lock_err() -> CandleError {
    CandleError::Msg("VarMap lock poisoned".into())
}

/// (online, target) variables of two maps built from the same config, paired by name.
pub(crate) fn pairs(online: &VarMap, target: &VarMap) -> Result<Vec<(Var, Var)>, CandleError> {
    let a = online.data().lock().map_err(|_| lock_err())?;
    let b = target.data().lock().map_err(|_| lock_err())?;
    let mut names: Vec<&String> = a.keys().collect();
    names.sort();
    let mut out = Vec::with_capacity(a.len());
    for name in names {
        let vb = b
            .get(name)
            .ok_or_else(|| CandleError::Msg(format!("target has no {name}")))?;
        out.push((a[name].clone(), vb.clone()));
    }
    Ok(out)
}

/// Copies every online variable into its target.
pub(crate) fn hard_update(pairs: &[(Var, Var)]) -> Result<(), CandleError> {
    for (src, dst) in pairs {
        dst.set(src.as_tensor())?;
    }
    Ok(())
}

/// target <- tau online + (1 - tau) target.
pub(crate) fn polyak(pairs: &[(Var, Var)], tau: f64) -> Result<(), CandleError> {
    for (src, dst) in pairs {
        let mixed = ((src.as_tensor() * tau)? + (dst.as_tensor() * (1.0 - tau))?)?;
        dst.set(&mixed)?;
    }
    Ok(())
}

/// The variables of `map` as named tensors, each prefixed with `prefix`.
pub(crate) fn export(
    map: &VarMap,
    prefix: &str,
    out: &mut HashMap<String, Tensor>,
) -> Result<(), CandleError> {
    let data = map.data().lock().map_err(|_| lock_err())?;
    for (name, var) in data.iter() {
        // A copy: the saved state must not change when training goes on.
        out.insert(format!("{prefix}{name}"), var.as_tensor().copy()?);
    }
    Ok(())
}

/// The optimiser states as named tensors, each under its own prefix.
pub(crate) fn export_adam(
    opts: &[(&str, &Adam)],
    out: &mut HashMap<String, Tensor>,
) -> Result<(), CandleError> {
    for (prefix, opt) in opts {
        for (name, t) in opt.state()? {
            out.insert(format!("{prefix}{name}"), t.copy()?);
        }
    }
    Ok(())
}

/// Checks that `tensors` holds exactly the variables of each `(prefix, map)` with their shapes.
pub(crate) fn check_vars(
    group: &str,
    tensors: &HashMap<String, Tensor>,
    maps: &[(&str, &VarMap)],
) -> Result<(), AlgorithmError> {
    let mut expected = 0usize;
    for (prefix, map) in maps {
        let data = map.data().lock().map_err(|_| lock_err())?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let key = format!("{prefix}{name}");
            let t = tensors.get(&key).ok_or_else(|| AlgorithmError::Missing {
                group: group.into(),
                tensor: key.clone(),
            })?;
            let want = data[name].as_tensor().dims();
            if t.dims() != want {
                return Err(AlgorithmError::Shape {
                    group: group.into(),
                    tensor: key,
                    expected: want.to_vec(),
                    found: t.dims().to_vec(),
                });
            }
            expected += 1;
        }
    }
    if tensors.len() != expected {
        let mut extra: Vec<&String> = tensors
            .keys()
            .filter(|k| {
                !maps.iter().any(|(p, m)| {
                    k.strip_prefix(p).is_some_and(|n| {
                        m.data().lock().map(|d| d.contains_key(n)).unwrap_or(false)
                    })
                })
            })
            .collect();
        extra.sort();
        if let Some(first) = extra.first() {
            return Err(AlgorithmError::Unexpected {
                group: group.into(),
                tensor: (*first).clone(),
            });
        }
    }
    Ok(())
}

/// Sets the variables of each `(prefix, map)` from `tensors` (checked by [`check_vars`]).
pub(crate) fn load_vars(
    tensors: &HashMap<String, Tensor>,
    maps: &[(&str, &VarMap)],
) -> Result<(), CandleError> {
    for (prefix, map) in maps {
        let data = map.data().lock().map_err(|_| lock_err())?;
        for (name, var) in data.iter() {
            if let Some(t) = tensors.get(&format!("{prefix}{name}")) {
                var.set(t)?;
            }
        }
    }
    Ok(())
}

/// The states of each `(prefix, optimiser)` from `tensors`, checked against its variables
/// before anything is changed.
pub(crate) fn adam_states(
    tensors: &HashMap<String, Tensor>,
    prefixes: &[&str],
) -> Vec<HashMap<String, Tensor>> {
    prefixes
        .iter()
        .map(|prefix| {
            tensors
                .iter()
                .filter_map(|(k, t)| k.strip_prefix(prefix).map(|n| (n.to_string(), t.clone())))
                .collect()
        })
        .collect()
}

/// Restores optimisers from their states, converting errors to name the `optimizer` group.
pub(crate) fn load_adams(
    opts: &mut [(&str, &mut Adam)],
    states: &[HashMap<String, Tensor>],
) -> Result<(), AlgorithmError> {
    // Validate all before changing any: load into clones first.
    let mut staged = Vec::with_capacity(opts.len());
    for ((prefix, opt), state) in opts.iter().zip(states) {
        let mut copy = (**opt).clone();
        copy.load_state(state).map_err(|e| match e {
            AdamStateError::Missing { name } => AlgorithmError::Missing {
                group: "optimizer".into(),
                tensor: format!("{prefix}{name}"),
            },
            AdamStateError::Shape {
                name,
                found,
                expected,
            } => AlgorithmError::Shape {
                group: "optimizer".into(),
                tensor: format!("{prefix}{name}"),
                expected,
                found,
            },
            other => AlgorithmError::from_adam("optimizer", other),
        })?;
        staged.push(copy);
    }
    for ((_, opt), copy) in opts.iter_mut().zip(staged) {
        **opt = copy;
    }
    Ok(())
}

/// Reads one tensor group of a state, or says which is missing.
pub(crate) fn group<'a>(
    state: &'a AlgorithmState,
    name: &str,
) -> Result<&'a HashMap<String, Tensor>, AlgorithmError> {
    state
        .groups
        .get(name)
        .ok_or_else(|| AlgorithmError::Missing {
            group: name.into(),
            tensor: "(the whole group)".into(),
        })
}

/// Fails when `value` is not finite.
pub(crate) fn finite(value: f32, what: &'static str, update: u64) -> Result<f32, AlgorithmError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(AlgorithmError::NonFinite { what, update })
    }
}
