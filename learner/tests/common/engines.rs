//! What the engine tests share: random batches with padded windows, terminals, importance
//! weights and costs; small configs; states flattened by name, and their largest difference.

use std::collections::HashMap;

use alsac_common::config::{EncoderKind, LearnerConfig, NetsConfig, Precision};
use alsac_common::nets::candle::DType;
use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};
use alsac_learner::algorithm::{AlgorithmState, CostTerm, TrainBatch};

pub struct Data {
    pub b: usize,
    pub k: usize,
    pub states: Vec<f32>,
    pub mask: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<f32>,
    pub weights: Vec<f32>,
    /// 1 on about a third of the items.
    pub costs: Vec<f32>,
}

impl Data {
    pub fn new(b: usize, k: usize, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let mut u = |lo: f32, hi: f32| lo + (hi - lo) * rng.next_f64() as f32;
        let mut states = vec![0.0; b * (k + 1) * OBS_DIM];
        let mut mask = vec![0.0; b * (k + 1)];
        let (mut actions, mut rewards, mut terminals, mut weights, mut costs) =
            (vec![], vec![], vec![], vec![], vec![]);
        for r in 0..b {
            // Item r has (r % (k + 1)) padded states at the start of its window.
            let pad = r % (k + 1);
            for t in 0..=k {
                if t >= pad {
                    mask[r * (k + 1) + t] = 1.0;
                    for x in 0..OBS_DIM {
                        states[(r * (k + 1) + t) * OBS_DIM + x] = u(-1.5, 1.5);
                    }
                }
            }
            for _ in 0..ACTION_DIM {
                actions.push(u(-0.99, 0.99));
            }
            rewards.push(u(-2.0, 1.0));
            terminals.push(if r % 5 == 3 { 1.0 } else { 0.0 });
            weights.push(u(0.2, 1.0));
            costs.push(if u(0.0, 1.0) < 0.3 { 1.0 } else { 0.0 });
        }
        Self {
            b,
            k,
            states,
            mask,
            actions,
            rewards,
            terminals,
            weights,
            costs,
        }
    }

    pub fn batch(&self) -> TrainBatch<'_> {
        TrainBatch {
            batch_size: self.b,
            history_len: self.k,
            states: &self.states,
            mask: &self.mask,
            actions: &self.actions,
            rewards: &self.rewards,
            terminals: &self.terminals,
            weights: &self.weights,
            cost: None,
        }
    }

    /// The batch with its costs, the actor charged `multiplier` per unit of Q_c.
    pub fn batch_with_cost(&self, multiplier: f32) -> TrainBatch<'_> {
        TrainBatch {
            cost: Some(CostTerm {
                costs: &self.costs,
                multiplier,
            }),
            ..self.batch()
        }
    }
}

pub fn configs(encoder: EncoderKind, k: usize, lr: f64) -> (LearnerConfig, NetsConfig) {
    let learner = LearnerConfig {
        actor_lr: lr,
        critic_lr: lr,
        alpha_lr: lr,
        batch_size: 24,
        // The reference computes in fp32; bf16 is compared in its own test below.
        precision: Precision::Fp32,
        ..LearnerConfig::default()
    };
    let nets = NetsConfig {
        encoder,
        history_len: k as u32,
        embed_dim: 16,
        lstm_hidden: 12,
        hidden: vec![20, 16],
        ..NetsConfig::default()
    };
    (learner, nets)
}

pub fn flat(state: &AlgorithmState) -> HashMap<String, Vec<f32>> {
    let mut out = HashMap::new();
    for (group, tensors) in &state.groups {
        for (name, t) in tensors {
            if name.ends_with("adam.step") {
                continue;
            }
            // Counts (the average's) compare as floats.
            let v = t
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F32))
                .and_then(|t| t.to_vec1::<f32>())
                .expect("a tensor of numbers");
            out.insert(format!("{group}/{name}"), v);
        }
    }
    out
}

/// Largest |a - b| over every tensor, relative to the tensor's largest |b| (plus `floor`).
pub fn worst(
    a: &HashMap<String, Vec<f32>>,
    b: &HashMap<String, Vec<f32>>,
    floor: f32,
) -> (f32, String) {
    assert_eq!(a.len(), b.len(), "the same tensors");
    let mut worst = (0.0f32, String::new());
    for (name, va) in a {
        let vb = &b[name];
        assert_eq!(va.len(), vb.len(), "{name}");
        let scale = vb.iter().fold(0.0f32, |m, x| m.max(x.abs())) + floor;
        for (x, y) in va.iter().zip(vb) {
            let e = (x - y).abs() / scale;
            if e > worst.0 || e.is_nan() {
                worst = (e, name.clone());
            }
        }
    }
    worst
}
