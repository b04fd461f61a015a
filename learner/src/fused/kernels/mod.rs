//! The layers of `common::nets` with hand-written backward passes over flat parameter storage.
//!
//! Every layer reads its parameters from one flat `&[f32]` (offsets found by name in a
//! [`super::layout::Layout`]) and adds its gradients into a flat buffer of the same layout.
//! Activations live in tapes that keep their memory from one update to the next, so a hot loop
//! allocates nothing after the first update. Rows are row-major; matrices are `[rows, cols]`.
//!
//! Each forward pass computes exactly what the candle composition in `common::nets` computes
//! (same formulas, same order of the big reductions where it matters), so the two agree to float
//! rounding; `learner/tests/fused.rs` checks that, gradient by gradient.
//!
//! Over 600 lines: one file per layer plus the element-wise math (issue 17) is the planned
//! split.

use super::layout::{Layout, LayoutError};

/// Compiles `fn name(args) body` three times: for AVX-512, for AVX2, and for the baseline
/// x86-64 (or any other target), and picks the best the CPU has at run time. The bodies are
/// plain loops over slices that the compiler vectorises for each; no floating-point
/// contraction is enabled, so all three give the same bits.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v4($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v3($($arg: $ty),*) $body
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the CPU has the features `v4` was compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has the features `v3` was compiled for.
                    return unsafe { v3($($arg),*) };
                }
            }
            #[allow(clippy::too_many_arguments)]
            fn base($($arg: $ty),*) $body
            base($($arg),*)
        }
    };
}

/// Matrix-product threads: 1 runs on the calling thread, more use rayon.
#[derive(Debug, Clone, Copy)]
pub struct Threads(pub usize);

impl Threads {
    fn parallelism(self) -> gemm::Parallelism {
        if self.0 > 1 {
            gemm::Parallelism::Rayon(self.0)
        } else {
            gemm::Parallelism::None
        }
    }
}

/// `c[m, n] (=|+=) op(a) op(b)`: `a` is `[m, k]` (or, with `ta`, stored as `[k, m]`), `b` is
/// `[k, n]` (or, with `tb`, stored as `[n, k]`). `acc` adds to `c` instead of overwriting it.
#[allow(clippy::too_many_arguments)]
pub fn mm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    c: &mut [f32],
    acc: bool,
    th: Threads,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c[..m * n].fill(0.0);
        }
        return;
    }
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    let (a_cs, a_rs) = if ta { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if tb { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the asserts above keep every index the strides reach inside the three slices
    // (row-major `[m, k]`, `[k, n]`, `[m, n]` or their stored transposes), and `c` is borrowed
    // mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            th.parallelism(),
        );
    }
}

/// Resizes a tape buffer; a buffer already of that length is left as it is (no zero fill).
pub fn ensure(v: &mut Vec<f32>, n: usize) {
    if v.len() != n {
        v.resize(n, 0.0);
    }
}

multiversion! {
    /// Adam's update of `p` from `g` with moments `m`, `v` in place, the reference's
    /// arithmetic: `m = b1 m + c1 g`, `v = b2 v + c2 g^2`, `p -= lr (m inv1) / (sqrt(v inv2) + eps)`.
    pub fn adam_update(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        b1: f32,
        c1: f32,
        b2: f32,
        c2: f32,
        inv1: f32,
        inv2: f32,
        eps: f32,
        lr: f32,
    ) {
        for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = *m * b1 + *g * c1;
            *v = *v * b2 + (*g * *g) * c2;
            let update = (*m * inv1) / ((*v * inv2).sqrt() + eps);
            *p -= update * lr;
        }
    }
}

multiversion! {
    /// `target = tau online + keep target`.
    pub fn polyak(target: &mut [f32], online: &[f32], tau: f32, keep: f32) {
        for (t, s) in target.iter_mut().zip(online) {
            *t = *s * tau + *t * keep;
        }
    }
}

multiversion! {
    /// `dy *= (y > 0)`: the ReLU's backward pass from its output.
    pub fn relu_back(dy: &mut [f32], y: &[f32]) {
        for (d, &y) in dy.iter_mut().zip(y) {
            *d = if y > 0.0 { *d } else { 0.0 };
        }
    }
}

multiversion! {
    /// `y += bias` (plus row `r % period` of `extra` on row `r`), then `max(y, 0)` when `relu`:
    /// the tail of a linear layer, in one pass.
    fn bias_act(y: &mut [f32], bias: &[f32], extra: Option<(&[f32], usize)>, relu: bool) {
        let w = bias.len();
        for (r, row) in y.chunks_exact_mut(w).enumerate() {
            match extra {
                Some((e, period)) => {
                    let e = &e[(r % period) * w..(r % period + 1) * w];
                    for ((v, b), e) in row.iter_mut().zip(bias).zip(e) {
                        *v = *v + b + e;
                    }
                }
                None => {
                    for (v, b) in row.iter_mut().zip(bias) {
                        *v += b;
                    }
                }
            }
            if relu {
                for v in row.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }
}

multiversion! {
    /// `sum[r % period] += row r` of `x[rows, w]` (period 1: the column sums, a bias gradient).
    pub fn add_rows(sum: &mut [f32], x: &[f32], w: usize, period: usize) {
        for (r, row) in x.chunks_exact(w).enumerate() {
            let s = &mut sum[(r % period) * w..(r % period + 1) * w];
            for (s, v) in s.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

/// `y = x W^T + b`: candle's `Linear`, weight `[out, in]`.
#[derive(Debug, Clone, Copy)]
pub struct Dense {
    w: usize,
    b: usize,
    /// Input width.
    pub inp: usize,
    /// Output width.
    pub out: usize,
}

impl Dense {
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

    fn weight<'a>(&self, p: &'a [f32]) -> &'a [f32] {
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
        mm(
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
            mm(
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

/// `common::nets::Mlp`: layers with ReLU between them (and after the last with `relu_last`).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Dense>,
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
            layers.push(Dense::new(layout, &format!("{prefix}.{}", layers.len()))?);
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

/// `e^x` for f32 without a library call, so that loops over slices vectorise: `x = n ln 2 + r`
/// with `|r| <= ln 2 / 2`, a degree-6 Taylor polynomial for `e^r` (relative error below 2e-7,
/// about one rounding step), and `2^n` built in the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest through the 1.5 * 2^23 trick (no branch, no library call).
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = ((n as i32 + 127) as u32) << 23;
    p * f32::from_bits(bits)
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

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh x = 1 - 2 / (e^(2x) + 1)`: absolute error about 1e-7.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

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
        mm(rows, g, self.inp, x, false, w, true, &mut out.xw, true, th);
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
            mm(b, g4, h, h_prev, false, w_hh, true, gates, true, th);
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
                mm(b, h, g4, dpre, false, w_hh, false, &mut tape.dh, true, th);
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
            mm(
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

/// `common::nets::EntityAttention` over states of 5 tokens of 6 floats.
#[derive(Debug, Clone, Copy)]
pub struct Attention {
    embed_in: Dense,
    entity: usize,
    embed_out: Dense,
    q: Dense,
    k: Dense,
    v: Dense,
    pool: Dense,
    /// Token width d.
    pub dim: usize,
}

/// Tokens per state.
pub const TOKENS: usize = alsac_common::wire::ENTITIES;

/// What an attention forward pass keeps.
///
/// The queries and keys are never formed. With `q = Wq e + bq` and `k = Wk e + bk`,
/// `q_i . k_j = e_i^T Wq^T Wk e_j + bq^T Wk e_j + (terms that do not depend on j)`, and the
/// softmax over j ignores the last ones. So one product `kk = e N` with `N = Wk^T Wq` (`[d, d]`,
/// formed once per pass) and the per-token offset `c_j = e_j . (Wk^T bq)` give the same scores
/// as the two projections, for one token-sized matrix product instead of two forward and two
/// instead of four backward. The key bias gets no gradient, exactly as in the reference, whose
/// softmax removes it.
#[derive(Debug, Default)]
pub struct AttentionTape {
    h1: Vec<f32>,
    e: Vec<f32>,
    /// `N = Wk^T Wq`.
    n: Vec<f32>,
    /// `Wk^T bq`.
    u: Vec<f32>,
    kk: Vec<f32>,
    v: Vec<f32>,
    alpha: Vec<f32>,
    a: Vec<f32>,
    /// `[N, d]` pooled outputs.
    pub out: Vec<f32>,
    da: Vec<f32>,
    dkk: Vec<f32>,
    dv: Vec<f32>,
    de: Vec<f32>,
    dh1: Vec<f32>,
    dn: Vec<f32>,
    du: Vec<f32>,
}

impl Attention {
    /// The attention named `prefix`.
    pub fn new(layout: &Layout, prefix: &str) -> Result<Self, LayoutError> {
        let embed_in = Dense::new(layout, &format!("{prefix}.embed.0"))?;
        let (entity, _) = layout.find(&format!("{prefix}.entity"), 2)?;
        let dim = embed_in.out;
        let attention = Self {
            embed_in,
            entity,
            embed_out: Dense::new(layout, &format!("{prefix}.embed.1"))?,
            q: Dense::new(layout, &format!("{prefix}.q"))?,
            k: Dense::new(layout, &format!("{prefix}.k"))?,
            v: Dense::new(layout, &format!("{prefix}.v"))?,
            pool: Dense::new(layout, &format!("{prefix}.pool"))?,
            dim,
        };
        for (layer, name) in [
            (&attention.embed_out, "embed.1"),
            (&attention.q, "q"),
            (&attention.k, "k"),
            (&attention.v, "v"),
        ] {
            if layer.inp != dim || layer.out != dim {
                return Err(LayoutError::Shape {
                    name: format!("{prefix}.{name}.weight"),
                    want: format!("[{dim}, {dim}]"),
                    got: format!("[{}, {}]", layer.out, layer.inp),
                });
            }
        }
        Ok(attention)
    }

    /// FLOPs of a forward pass over `n` states (matrix products: the embedding, `kk`, the
    /// values, the pool, `N`, and the scores and mixing of each state).
    pub fn flops(&self, n: usize) -> f64 {
        let (t, d) = ((n * TOKENS) as f64, self.dim as f64);
        let dense = |l: &Dense| 2.0 * (l.inp * l.out) as f64;
        t * (dense(&self.embed_in) + 3.0 * dense(&self.embed_out))
            + n as f64 * dense(&self.pool)
            + 2.0 * 2.0 * (n * TOKENS * TOKENS) as f64 * d
            + 2.0 * d * d * d
    }

    /// `states[n, 30]` -> `tape.out[n, d]`.
    pub fn forward(
        &self,
        p: &[f32],
        states: &[f32],
        n: usize,
        tape: &mut AttentionTape,
        th: Threads,
    ) {
        let (d, rows) = (self.dim, n * TOKENS);
        for buf in [
            &mut tape.h1,
            &mut tape.e,
            &mut tape.kk,
            &mut tape.v,
            &mut tape.a,
        ] {
            ensure(buf, rows * d);
        }
        ensure(&mut tape.n, d * d);
        ensure(&mut tape.u, d);
        ensure(&mut tape.alpha, rows * TOKENS);
        ensure(&mut tape.out, n * d);
        let entity = &p[self.entity..self.entity + TOKENS * d];
        self.embed_in.forward(
            p,
            states,
            rows,
            &mut tape.h1,
            true,
            Some((entity, TOKENS)),
            th,
        );
        self.embed_out
            .forward(p, &tape.h1, rows, &mut tape.e, true, None, th);
        let (wq, wk) = (self.q.weight(p), self.k.weight(p));
        mm(d, d, d, wk, true, wq, false, &mut tape.n, false, th);
        tape.u.fill(0.0);
        for (o, &b) in p[self.q.b..self.q.b + d].iter().enumerate() {
            axpy(&mut tape.u, b, &wk[o * d..(o + 1) * d]);
        }
        mm(
            rows,
            d,
            d,
            &tape.e,
            false,
            &tape.n,
            false,
            &mut tape.kk,
            false,
            th,
        );
        self.v
            .forward(p, &tape.e, rows, &mut tape.v, false, None, th);
        attention_mix_forward(
            &tape.e,
            &tape.kk,
            &tape.u,
            &tape.v,
            &mut tape.alpha,
            &mut tape.a,
            n,
            d,
        );
        self.pool
            .forward(p, &tape.a, n, &mut tape.out, false, None, th);
    }

    /// Backward over the first `n` states of the last forward pass from `dout[n, d]`; adds the
    /// parameter gradients to `g` (the states are data: no input gradient).
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        states: &[f32],
        n: usize,
        dout: &[f32],
        tape: &mut AttentionTape,
        th: Threads,
    ) {
        let (d, rows) = (self.dim, n * TOKENS);
        for buf in [
            &mut tape.da,
            &mut tape.dkk,
            &mut tape.dv,
            &mut tape.de,
            &mut tape.dh1,
        ] {
            ensure(buf, rows * d);
        }
        ensure(&mut tape.dn, d * d);
        ensure(&mut tape.du, d);
        self.pool.backward(
            p,
            Some(g),
            &tape.a,
            n,
            dout,
            Some(&mut tape.da[..rows * d]),
            false,
            th,
        );
        // de = da (the residual) + the scores' share; then + dv Wv + dkk N^T.
        tape.du.fill(0.0);
        attention_mix_backward(
            &tape.alpha,
            &tape.da,
            &tape.e,
            &tape.kk,
            &tape.u,
            &tape.v,
            &mut tape.de,
            &mut tape.dkk,
            &mut tape.dv,
            &mut tape.du,
            n,
            d,
        );
        self.v.backward(
            p,
            Some(&mut *g),
            &tape.e,
            rows,
            &tape.dv,
            Some(&mut tape.de[..rows * d]),
            true,
            th,
        );
        mm(
            rows,
            d,
            d,
            &tape.dkk,
            false,
            &tape.n,
            true,
            &mut tape.de,
            true,
            th,
        );
        // dN = e^T dkk; with N = Wk^T Wq: dWq += Wk dN, dWk += Wq dN^T; with u = Wk^T bq:
        // dbq += Wk du, dWk += bq du^T.
        mm(
            d,
            d,
            rows,
            &tape.e,
            true,
            &tape.dkk,
            false,
            &mut tape.dn,
            false,
            th,
        );
        let (wq, wk) = (self.q.weight(p), self.k.weight(p));
        let (gq, gk) = (self.q.w, self.k.w);
        mm(
            d,
            d,
            d,
            wk,
            false,
            &tape.dn,
            false,
            &mut g[gq..gq + d * d],
            true,
            th,
        );
        mm(
            d,
            d,
            d,
            wq,
            false,
            &tape.dn,
            true,
            &mut g[gk..gk + d * d],
            true,
            th,
        );
        for o in 0..d {
            let bq = p[self.q.b + o];
            g[self.q.b + o] += dot(&wk[o * d..(o + 1) * d], &tape.du);
            axpy(&mut g[gk + o * d..gk + (o + 1) * d], bq, &tape.du);
        }
        relu_back(&mut tape.de[..rows * d], &tape.e[..rows * d]);
        self.embed_out.backward(
            p,
            Some(&mut *g),
            &tape.h1,
            rows,
            &tape.de,
            Some(&mut tape.dh1[..rows * d]),
            false,
            th,
        );
        relu_back(&mut tape.dh1[..rows * d], &tape.h1[..rows * d]);
        self.embed_in
            .backward(p, Some(&mut *g), states, rows, &tape.dh1, None, false, th);
        add_rows(
            &mut g[self.entity..self.entity + TOKENS * d],
            &tape.dh1[..rows * d],
            d,
            TOKENS,
        );
    }
}

/// `y += a x`.
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

multiversion! {
    /// Per state: `alpha = softmax((e kk^T + c) / sqrt d)` over its tokens, with
    /// `c_j = e_j . u`, and `a = alpha v + e`.
    fn attention_mix_forward(
        e: &[f32],
        kk: &[f32],
        u: &[f32],
        v: &[f32],
        alpha: &mut [f32],
        a: &mut [f32],
        n: usize,
        d: usize,
    ) {
        let all_alpha = alpha;
        let scale = 1.0 / (d as f32).sqrt();
        for s in 0..n {
            let base = s * TOKENS * d;
            let tok = |i: usize| base + i * d..base + (i + 1) * d;
            let alpha = &mut all_alpha[s * TOKENS * TOKENS..(s + 1) * TOKENS * TOKENS];
            let mut c = [0.0f32; TOKENS];
            for (j, c) in c.iter_mut().enumerate() {
                *c = dot(&e[tok(j)], u);
            }
            for i in 0..TOKENS {
                let ei = &e[tok(i)];
                let row = &mut alpha[i * TOKENS..(i + 1) * TOKENS];
                for (j, slot) in row.iter_mut().enumerate() {
                    *slot = (dot(ei, &kk[tok(j)]) + c[j]) * scale;
                }
                softmax(row);
            }
            for i in 0..TOKENS {
                let ai = &mut a[tok(i)];
                ai.copy_from_slice(&e[tok(i)]);
                for j in 0..TOKENS {
                    axpy(ai, alpha[i * TOKENS + j], &v[tok(j)]);
                }
            }
        }
    }
}

multiversion! {
    /// Per state, from the gradient `da` of `alpha v + e`: `de = da + (the scores' share)`,
    /// `dkk`, `dv`, and `du += ` the offsets' share.
    fn attention_mix_backward(
        alpha: &[f32],
        da: &[f32],
        e: &[f32],
        kk: &[f32],
        u: &[f32],
        v: &[f32],
        de: &mut [f32],
        dkk: &mut [f32],
        dv: &mut [f32],
        du: &mut [f32],
        n: usize,
        d: usize,
    ) {
        let all_alpha = alpha;
        let (all_de, all_dkk, all_dv) = (de, dkk, dv);
        let scale = 1.0 / (d as f32).sqrt();
        for s in 0..n {
            let base = s * TOKENS * d;
            let tok = |i: usize| base + i * d..base + (i + 1) * d;
            let alpha = &all_alpha[s * TOKENS * TOKENS..(s + 1) * TOKENS * TOKENS];
            let mut dscore = [[0.0f32; TOKENS]; TOKENS];
            for (i, ds) in dscore.iter_mut().enumerate() {
                let dai = &da[tok(i)];
                let mut dalpha = [0.0f32; TOKENS];
                for (j, g) in dalpha.iter_mut().enumerate() {
                    *g = dot(dai, &v[tok(j)]);
                }
                let row = &alpha[i * TOKENS..(i + 1) * TOKENS];
                let inner: f32 = row.iter().zip(&dalpha).map(|(a, g)| a * g).sum();
                for j in 0..TOKENS {
                    ds[j] = row[j] * (dalpha[j] - inner) * scale;
                }
            }
            for t in 0..TOKENS {
                let (de, dkk, dv) = (
                    &mut all_de[tok(t)],
                    &mut all_dkk[tok(t)],
                    &mut all_dv[tok(t)],
                );
                de.copy_from_slice(&da[tok(t)]);
                dkk.fill(0.0);
                dv.fill(0.0);
                let mut dc = 0.0f32;
                for i in 0..TOKENS {
                    let sit = dscore[i][t];
                    dc += sit;
                    axpy(dv, alpha[i * TOKENS + t], &da[tok(i)]);
                    axpy(dkk, sit, &e[tok(i)]);
                    axpy(de, dscore[t][i], &kk[tok(i)]);
                }
                axpy(de, dc, u);
                axpy(du, dc, &e[tok(t)]);
            }
        }
    }
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Sixteen partial sums: lets the compiler vectorise without reassociating by itself.
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..16 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn softmax(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in row.iter_mut() {
        *v /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_sigmoid_and_tanh_match_the_library_to_rounding() {
        let mut worst = (0.0f32, 0.0f32, 0.0f32);
        for i in -20_000..=20_000 {
            let x = i as f32 * 0.004; // -80 .. 80
            let e = (exp(x) - x.exp()).abs() / x.exp();
            worst.0 = worst.0.max(e);
            worst.1 = worst.1.max((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs());
            worst.2 = worst.2.max((tanh(x) - x.tanh()).abs());
        }
        assert!(worst.0 < 5e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 2e-7, "sigmoid error {}", worst.1);
        assert!(worst.2 < 3e-7, "tanh error {}", worst.2);
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(tanh(1000.0) == 1.0 && tanh(-1000.0) == -1.0);
    }

    #[test]
    fn mm_handles_every_transpose() {
        // a [2, 3], b [3, 2].
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.5, -1.0, 2.0, 0.0, 1.0];
        let want = [-1.0, 7.5, -1.0, 18.0];
        let at = [1.0, 4.0, 2.0, 5.0, 3.0, 6.0];
        let bt = [1.0, -1.0, 0.0, 0.5, 2.0, 1.0];
        for (a, ta) in [(&a, false), (&at, true)] {
            for (b, tb) in [(&b, false), (&bt, true)] {
                let mut c = [100.0f32; 4];
                mm(2, 2, 3, a, ta, b, tb, &mut c, false, Threads(1));
                assert_eq!(c, want, "ta {ta} tb {tb}");
                mm(2, 2, 3, a, ta, b, tb, &mut c, true, Threads(1));
                assert_eq!(c, want.map(|x| 2.0 * x), "accumulate, ta {ta} tb {tb}");
            }
        }
    }
}
