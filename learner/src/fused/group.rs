//! One network group of the fused learner as flat vectors: its parameters, their gradients,
//! and an in-place Adam with the reference's arithmetic (`common::nets::adam::Adam`), saved
//! and loaded under the reference's names.

use std::collections::HashMap;

use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;

use super::kernels;
use super::layout::{Layout, LayoutError};

/// Adam over one flat parameter vector, in place, with the reference's arithmetic.
#[derive(Debug, Clone)]
pub(super) struct FlatAdam {
    m: Vec<f32>,
    v: Vec<f32>,
    step: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    pub(super) eps: f64,
}

impl FlatAdam {
    pub(super) fn new(n: usize, lr: f64) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// Sets the learning rate of the next steps (`learner.actor_lr_anneal`).
    pub(super) fn set_lr(&mut self, lr: f64) {
        self.lr = lr;
    }

    pub(super) fn step(&mut self, p: &mut [f32], g: &[f32]) {
        kernels::bf16::weights_changed();
        self.step += 1;
        let t = self.step as i32;
        let inv1 = (1.0 / (1.0 - self.beta1.powi(t))) as f32;
        let inv2 = (1.0 / (1.0 - self.beta2.powi(t))) as f32;
        let (b1, c1) = (self.beta1 as f32, (1.0 - self.beta1) as f32);
        let (b2, c2) = (self.beta2 as f32, (1.0 - self.beta2) as f32);
        let (eps, lr) = (self.eps as f32, self.lr as f32);
        kernels::adam_update(
            p,
            g,
            &mut self.m,
            &mut self.v,
            b1,
            c1,
            b2,
            c2,
            inv1,
            inv2,
            eps,
            lr,
        );
    }

    /// Loads `adam.m.*`, `adam.v.*`, `adam.step` as `common::nets::adam::Adam::state` writes them.
    pub(super) fn load(
        &mut self,
        layout: &Layout,
        t: &HashMap<String, Tensor>,
    ) -> Result<(), LayoutError> {
        self.m = layout.pull_tensors(t, "adam.m.")?;
        self.v = layout.pull_tensors(t, "adam.v.")?;
        let halves = t
            .get("adam.step")
            .ok_or_else(|| LayoutError::Missing("adam.step".into()))?
            .to_vec1::<u32>()?;
        if let [hi, lo] = halves[..] {
            self.step = ((hi as u64) << 32) | lo as u64;
        }
        Ok(())
    }

    pub(super) fn save(
        &self,
        layout: &Layout,
        prefix: &str,
        out: &mut HashMap<String, Tensor>,
    ) -> Result<(), LayoutError> {
        layout.tensors(&self.m, &format!("{prefix}adam.m."), out)?;
        layout.tensors(&self.v, &format!("{prefix}adam.v."), out)?;
        let halves = [(self.step >> 32) as u32, self.step as u32];
        out.insert(
            format!("{prefix}adam.step"),
            Tensor::new(&halves, &Device::Cpu)?,
        );
        Ok(())
    }
}

/// Parameters, gradients and optimiser of one network group.
pub(super) struct Group {
    pub(super) layout: Layout,
    pub(super) p: Vec<f32>,
    pub(super) g: Vec<f32>,
    pub(super) adam: FlatAdam,
}

impl Group {
    pub(super) fn new(map: &VarMap, lr: f64) -> Result<Self, LayoutError> {
        let layout = Layout::of(map)?;
        let p = layout.pull(map)?;
        let n = p.len();
        Ok(Self {
            layout,
            p,
            g: vec![0.0; n],
            adam: FlatAdam::new(n, lr),
        })
    }
}
