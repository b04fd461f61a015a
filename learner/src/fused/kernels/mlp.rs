//! [`Mlp`]: `common::nets::Mlp` on [`Linear`] layers, with its tape.

use super::linear::Linear;
use super::math::{ensure, relu_back};
use super::matmul::Threads;
use crate::fused::layout::{Layout, LayoutError};

/// `common::nets::Mlp`: layers with ReLU between them (and after the last with `relu_last`).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    relu_last: bool,
}

/// What an [`Mlp`] forward pass keeps for its backward pass: each layer's output.
#[derive(Debug, Default)]
pub struct MlpTape {
    acts: Vec<Vec<f32>>,
    grad: [Vec<f32>; 2],
    n: usize,
}

impl MlpTape {
    /// The output of the last forward pass, `[n, out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

impl Mlp {
    /// Layers `prefix.0`, `prefix.1`, ... as many as the layout has.
    pub fn new(layout: &Layout, prefix: &str, relu_last: bool) -> Result<Self, LayoutError> {
        let mut layers = Vec::new();
        while layout.has(&format!("{prefix}.{}.weight", layers.len())) {
            layers.push(Linear::new(layout, &format!("{prefix}.{}", layers.len()))?);
        }
        if layers.is_empty() {
            return Err(LayoutError::Missing(format!("{prefix}.0.weight")));
        }
        Ok(Self { layers, relu_last })
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }

    /// Input width.
    pub fn inp(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inp)
    }

    /// FLOPs of a forward pass over `n` rows (multiply-adds count 2).
    pub fn flops(&self, n: usize) -> f64 {
        self.layers
            .iter()
            .map(|l| 2.0 * (n * l.inp * l.out) as f64)
            .sum()
    }

    /// Forward over `x[n, in]`; the output is `tape.output()`.
    pub fn forward(&self, p: &[f32], x: &[f32], n: usize, tape: &mut MlpTape, th: Threads) {
        tape.acts.resize_with(self.layers.len(), Vec::new);
        tape.n = n;
        for (i, l) in self.layers.iter().enumerate() {
            let (before, rest) = tape.acts.split_at_mut(i);
            let y = &mut rest[0];
            ensure(y, n * l.out);
            let input = if i == 0 { x } else { &before[i - 1] };
            let relu = self.relu_last || i + 1 < self.layers.len();
            l.forward(p, input, n, y, relu, None, th);
        }
    }

    /// Backward from `dy[n, out]` (the gradient of the output). Adds parameter gradients to `g`
    /// when given; writes `dx[n, in]` when given.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        mut g: Option<&mut [f32]>,
        x: &[f32],
        dy: &[f32],
        dx: Option<&mut [f32]>,
        tape: &mut MlpTape,
        th: Threads,
    ) {
        let n = tape.n;
        let last = self.layers.len() - 1;
        let [cur, nxt] = &mut tape.grad;
        ensure(cur, n * self.out());
        cur.copy_from_slice(&dy[..n * self.out()]);
        let mut dx = dx;
        for i in (0..=last).rev() {
            let l = &self.layers[i];
            if self.relu_last || i < last {
                relu_back(cur, &tape.acts[i]);
            }
            let input = if i == 0 { x } else { &tape.acts[i - 1] };
            if i == 0 {
                l.backward(p, g.as_deref_mut(), input, n, cur, dx.take(), false, th);
            } else {
                ensure(nxt, n * l.inp);
                l.backward(p, g.as_deref_mut(), input, n, cur, Some(nxt), false, th);
                std::mem::swap(cur, nxt);
            }
        }
    }
}
