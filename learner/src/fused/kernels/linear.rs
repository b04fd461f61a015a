//! [`Linear`]: candle's `Linear` over flat parameters, forward and backward.

use super::math::{add_rows, bias_act};
use super::matmul::{mm, mm_w, Threads};
use crate::fused::layout::{Layout, LayoutError};

/// `y = x W^T + b`: candle's `Linear`, weight `[out, in]`.
#[derive(Debug, Clone, Copy)]
pub struct Linear {
    pub(super) w: usize,
    pub(super) b: usize,
    /// Input width.
    pub inp: usize,
    /// Output width.
    pub out: usize,
}

impl Linear {
    /// The `Linear` named `prefix` (`prefix.weight`, `prefix.bias`).
    pub fn new(layout: &Layout, prefix: &str) -> Result<Self, LayoutError> {
        let (w, shape) = layout.find(&format!("{prefix}.weight"), 2)?;
        let (b, _) = layout.find(&format!("{prefix}.bias"), 1)?;
        Ok(Self {
            w,
            b,
            inp: shape[1],
            out: shape[0],
        })
    }

    pub(super) fn weight<'a>(&self, p: &'a [f32]) -> &'a [f32] {
        &p[self.w..self.w + self.out * self.inp]
    }

    /// `y[n, out]` from `x[n, in]`, with a ReLU when `relu_out`; `extra` (`[period, out]`) is
    /// added to row `r` as row `r % period` before the ReLU.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        p: &[f32],
        x: &[f32],
        n: usize,
        y: &mut [f32],
        relu_out: bool,
        extra: Option<(&[f32], usize)>,
        th: Threads,
    ) {
        let bias = &p[self.b..self.b + self.out];
        mm_w(
            n,
            self.out,
            self.inp,
            x,
            false,
            self.weight(p),
            true,
            y,
            false,
            th,
        );
        bias_act(&mut y[..n * self.out], bias, extra, relu_out);
    }

    /// From `dy[n, out]` (already through any ReLU): adds `dW`, `db` to `g` when given, and
    /// writes (or with `dx_acc` adds) `dx[n, in]` when given.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        x: &[f32],
        n: usize,
        dy: &[f32],
        dx: Option<&mut [f32]>,
        dx_acc: bool,
        th: Threads,
    ) {
        if let Some(g) = g {
            let (gw, gb) = (self.w, self.b);
            mm(
                self.out,
                self.inp,
                n,
                dy,
                true,
                x,
                false,
                &mut g[gw..gw + self.out * self.inp],
                true,
                th,
            );
            add_rows(&mut g[gb..gb + self.out], &dy[..n * self.out], self.out, 1);
        }
        if let Some(dx) = dx {
            mm_w(
                n,
                self.inp,
                self.out,
                dy,
                false,
                self.weight(p),
                false,
                dx,
                dx_acc,
                th,
            );
        }
    }
}
