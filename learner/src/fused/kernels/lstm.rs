//! [`Lstm`]: `common::nets::MaskedLstm` with its shared input projection, its tape, and the
//! multiversioned element-wise cell passes.

use super::math::{add_rows, ensure, sigmoid, tanh};
use super::matmul::{mm, mm_w, Threads};
use crate::fused::layout::{Layout, LayoutError};

/// `common::nets::MaskedLstm`: candle's LSTM (PyTorch gate order i, f, g, o; both biases),
/// carrying the state unchanged where the mask is 0. Inputs are time-major: row `t * B + b`.
#[derive(Debug, Clone, Copy)]
pub struct Lstm {
    w_ih: usize,
    w_hh: usize,
    b_ih: usize,
    b_hh: usize,
    /// Input width.
    pub inp: usize,
    /// Hidden width.
    pub hidden: usize,
}

/// The input projection of every state of a window batch: `x W_ih^T + b_ih + b_hh`, `[T B, 4h]`,
/// shared by the windows that overlap (state and next state).
#[derive(Debug, Default)]
pub struct LstmInput {
    xw: Vec<f32>,
}

/// What one window pass keeps for its backward pass.
#[derive(Debug, Default)]
pub struct LstmTape {
    /// Activated gates per step, `[K, B, 4h]`.
    gates: Vec<f32>,
    /// `tanh` of the unmasked next cell, `[K, B, h]`.
    tanh_c: Vec<f32>,
    /// Hidden and cell states `h_0 = 0 .. h_K`, `[K + 1, B, h]`.
    h: Vec<f32>,
    c: Vec<f32>,
    /// Backward scratch.
    dpre: Vec<f32>,
    dh: Vec<f32>,
    dc: Vec<f32>,
    dh_prev: Vec<f32>,
    b: usize,
    k: usize,
}

impl LstmTape {
    /// Steps of the last window pass.
    pub fn len_k(&self) -> usize {
        self.k
    }

    /// The last hidden state, `[B, h]`.
    pub fn last(&self) -> &[f32] {
        let hb = self.h.len() / (self.k + 1);
        &self.h[self.k * hb..]
    }
}

impl Lstm {
    /// The LSTM named `prefix` (`weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`).
    pub fn new(layout: &Layout, prefix: &str) -> Result<Self, LayoutError> {
        let (w_ih, shape) = layout.find(&format!("{prefix}.weight_ih_l0"), 2)?;
        let (w_hh, _) = layout.find(&format!("{prefix}.weight_hh_l0"), 2)?;
        let (b_ih, _) = layout.find(&format!("{prefix}.bias_ih_l0"), 1)?;
        let (b_hh, _) = layout.find(&format!("{prefix}.bias_hh_l0"), 1)?;
        Ok(Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            inp: shape[1],
            hidden: shape[0] / 4,
        })
    }

    /// FLOPs of one window pass of `k` steps over `b` rows.
    pub fn flops(&self, b: usize, k: usize) -> f64 {
        2.0 * (b * k * 4 * self.hidden * (self.inp + self.hidden)) as f64
    }

    /// The input projection of `x[rows, in]`.
    pub fn project(&self, p: &[f32], x: &[f32], rows: usize, out: &mut LstmInput, th: Threads) {
        let g = 4 * self.hidden;
        ensure(&mut out.xw, rows * g);
        let (bi, bh) = (&p[self.b_ih..self.b_ih + g], &p[self.b_hh..self.b_hh + g]);
        for row in out.xw.chunks_exact_mut(g) {
            for j in 0..g {
                row[j] = bi[j] + bh[j];
            }
        }
        let w = &p[self.w_ih..self.w_ih + g * self.inp];
        mm_w(rows, g, self.inp, x, false, w, true, &mut out.xw, true, th);
    }

    /// One window of `k` steps starting at time `t0` of `input` (rows `t * b ..`), with `mask`
    /// time-major `[T, B]` read from the same times. The last hidden state is `tape.last()`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        p: &[f32],
        input: &LstmInput,
        t0: usize,
        k: usize,
        b: usize,
        mask: &[f32],
        tape: &mut LstmTape,
        th: Threads,
    ) {
        let h = self.hidden;
        let g4 = 4 * h;
        tape.b = b;
        tape.k = k;
        ensure(&mut tape.gates, k * b * g4);
        ensure(&mut tape.tanh_c, k * b * h);
        ensure(&mut tape.h, (k + 1) * b * h);
        ensure(&mut tape.c, (k + 1) * b * h);
        tape.h[..b * h].fill(0.0);
        tape.c[..b * h].fill(0.0);
        let w_hh = &p[self.w_hh..self.w_hh + g4 * h];
        for t in 0..k {
            let gates = &mut tape.gates[t * b * g4..(t + 1) * b * g4];
            gates.copy_from_slice(&input.xw[(t0 + t) * b * g4..(t0 + t + 1) * b * g4]);
            let (hs, hn) = tape.h.split_at_mut((t + 1) * b * h);
            let h_prev = &hs[t * b * h..];
            mm_w(b, g4, h, h_prev, false, w_hh, true, gates, true, th);
            let (cs, cn) = tape.c.split_at_mut((t + 1) * b * h);
            let c_prev = &cs[t * b * h..];
            let tanh_c = &mut tape.tanh_c[t * b * h..(t + 1) * b * h];
            lstm_cell_forward(
                gates,
                c_prev,
                h_prev,
                tanh_c,
                &mut hn[..b * h],
                &mut cn[..b * h],
                &mask[(t0 + t) * b..(t0 + t + 1) * b],
                h,
            );
        }
    }

    /// Backward of the window pass in `tape` from `dh_last[b, h]`: adds the parameter gradients
    /// to `g` and writes the input gradient `dx[k b, in]` (time-major) when given.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        x: &[f32],
        t0: usize,
        mask: &[f32],
        dh_last: &[f32],
        dx: Option<&mut [f32]>,
        tape: &mut LstmTape,
        th: Threads,
    ) {
        let (b, k, h) = (tape.b, tape.k, self.hidden);
        let g4 = 4 * h;
        ensure(&mut tape.dpre, k * b * g4);
        ensure(&mut tape.dh, b * h);
        ensure(&mut tape.dc, b * h);
        ensure(&mut tape.dh_prev, b * h);
        tape.dh.copy_from_slice(&dh_last[..b * h]);
        tape.dc.fill(0.0);
        let w_hh = &p[self.w_hh..self.w_hh + g4 * h];
        for t in (0..k).rev() {
            let gates = &tape.gates[t * b * g4..(t + 1) * b * g4];
            let tanh_c = &tape.tanh_c[t * b * h..(t + 1) * b * h];
            let c_prev = &tape.c[t * b * h..(t + 1) * b * h];
            let dpre = &mut tape.dpre[t * b * g4..(t + 1) * b * g4];
            lstm_cell_backward(
                gates,
                tanh_c,
                c_prev,
                dpre,
                &mut tape.dh,
                &mut tape.dc,
                &mask[(t0 + t) * b..(t0 + t + 1) * b],
                h,
            );
            if t > 0 {
                // dh_{t-1} += dpre W_hh.
                mm_w(b, h, g4, dpre, false, w_hh, false, &mut tape.dh, true, th);
            }
        }
        // dW_hh += sum_t dpre_t^T h_{t-1}: one product over all steps.
        mm(
            g4,
            h,
            k * b,
            &tape.dpre,
            true,
            &tape.h[..k * b * h],
            false,
            &mut g[self.w_hh..self.w_hh + g4 * h],
            true,
            th,
        );
        let xs = &x[t0 * b * self.inp..(t0 + k) * b * self.inp];
        mm(
            g4,
            self.inp,
            k * b,
            &tape.dpre,
            true,
            xs,
            false,
            &mut g[self.w_ih..self.w_ih + g4 * self.inp],
            true,
            th,
        );
        add_rows(&mut g[self.b_ih..self.b_ih + g4], &tape.dpre, g4, 1);
        g.copy_within(self.b_ih..self.b_ih + g4, self.b_hh);
        if let Some(dx) = dx {
            let w_ih = &p[self.w_ih..self.w_ih + g4 * self.inp];
            mm_w(
                k * b,
                self.inp,
                g4,
                &tape.dpre,
                false,
                w_ih,
                false,
                dx,
                false,
                th,
            );
        }
    }
}

multiversion! {
    /// One LSTM step's element-wise part over `B` rows: activates the gates in place, writes
    /// `tanh(c')` and the masked next hidden and cell states.
    fn lstm_cell_forward(
        gates: &mut [f32],
        c_prev: &[f32],
        h_prev: &[f32],
        tanh_c: &mut [f32],
        hn: &mut [f32],
        cn: &mut [f32],
        mask: &[f32],
        h: usize,
    ) {
        for (r, &m) in mask.iter().enumerate() {
            let gr = &mut gates[r * 4 * h..(r + 1) * 4 * h];
            let (ifg, o) = gr.split_at_mut(3 * h);
            let (if_, gg) = ifg.split_at_mut(2 * h);
            for v in if_.iter_mut() {
                *v = sigmoid(*v);
            }
            for v in o.iter_mut() {
                *v = sigmoid(*v);
            }
            for v in gg.iter_mut() {
                *v = tanh(*v);
            }
            let (i, f) = if_.split_at(h);
            let cp = &c_prev[r * h..(r + 1) * h];
            let hp = &h_prev[r * h..(r + 1) * h];
            let cn = &mut cn[r * h..(r + 1) * h];
            let tc = &mut tanh_c[r * h..(r + 1) * h];
            let hn = &mut hn[r * h..(r + 1) * h];
            for j in 0..h {
                let c_next = f[j] * cp[j] + i[j] * gg[j];
                let t = tanh(c_next);
                tc[j] = t;
                hn[j] = o[j] * t * m + hp[j] * (1.0 - m);
                cn[j] = c_next * m + cp[j] * (1.0 - m);
            }
        }
    }
}

multiversion! {
    /// One LSTM step's element-wise backward over `B` rows: the gate pre-activation gradients
    /// into `dpre`, and `dh`, `dc` carried to the previous step (before the `W_hh` term).
    fn lstm_cell_backward(
        gates: &[f32],
        tanh_c: &[f32],
        c_prev: &[f32],
        dpre: &mut [f32],
        dh: &mut [f32],
        dc: &mut [f32],
        mask: &[f32],
        h: usize,
    ) {
        for (r, &m) in mask.iter().enumerate() {
            let gr = &gates[r * 4 * h..(r + 1) * 4 * h];
            let (i, rest) = gr.split_at(h);
            let (f, rest) = rest.split_at(h);
            let (gg, o) = rest.split_at(h);
            let dr = &mut dpre[r * 4 * h..(r + 1) * 4 * h];
            let (di, rest) = dr.split_at_mut(h);
            let (df, rest) = rest.split_at_mut(h);
            let (dg, do_) = rest.split_at_mut(h);
            let tc = &tanh_c[r * h..(r + 1) * h];
            let cp = &c_prev[r * h..(r + 1) * h];
            let dh = &mut dh[r * h..(r + 1) * h];
            let dc = &mut dc[r * h..(r + 1) * h];
            for j in 0..h {
                let dh_n = dh[j] * m;
                let t = tc[j];
                let dc_n = dc[j] * m + dh_n * o[j] * (1.0 - t * t);
                di[j] = dc_n * gg[j] * i[j] * (1.0 - i[j]);
                df[j] = dc_n * cp[j] * f[j] * (1.0 - f[j]);
                dg[j] = dc_n * i[j] * (1.0 - gg[j] * gg[j]);
                do_[j] = dh_n * t * o[j] * (1.0 - o[j]);
                dh[j] *= 1.0 - m;
                dc[j] = dc[j] * (1.0 - m) + dc_n * f[j];
            }
        }
    }
}
