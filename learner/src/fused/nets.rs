//! The encoder, the squashed-Gaussian actor and the Q network of `common::nets`, on the fused
//! layers, with tapes for their backward passes.
//!
//! Windows are time-major: the states of a batch of windows of K + 1 states are stored as
//! `[K + 1, B, 30]`, so the state window (times `0..K`) and the next-state window (`1..K+1`)
//! are contiguous ranges of rows, and an encoder's per-state features are computed once for
//! both.

use alsac_common::config::{EncoderKind, NetsConfig};
use alsac_common::wire::{ACTION_DIM, OBS_DIM};

use super::kernels::{
    ensure, relu_back, Attention, AttentionTape, Linear, Lstm, LstmInput, LstmTape, Mlp, MlpTape,
    Threads,
};
use super::layout::{Layout, LayoutError};

/// The state encoder.
#[derive(Debug, Clone)]
pub enum Encoder {
    /// The last state of the window.
    Mlp,
    /// Linear embedding with ReLU, then the LSTM.
    Lstm(Linear, Lstm),
    /// Entity attention, then the LSTM.
    AttnLstm(Attention, Lstm),
}

/// An encoder's forward state: per-state features of a range of times, and up to two windows.
#[derive(Debug, Default)]
pub struct EncoderTape {
    feat: Vec<f32>,
    attn: AttentionTape,
    input: LstmInput,
    windows: [LstmTape; 2],
    /// Encoded windows, `[B, out]` each.
    out: [Vec<f32>; 2],
    starts: [usize; 2],
    dfeat: Vec<f32>,
    t_lo: usize,
    b: usize,
}

impl EncoderTape {
    /// Window `w`'s encoding, `[B, out]`.
    pub fn out(&self, w: usize) -> &[f32] {
        &self.out[w]
    }
}

impl Encoder {
    /// The encoder under `prefix` (`encoder`, `q1.encoder`, ...).
    pub fn new(cfg: &NetsConfig, layout: &Layout, prefix: &str) -> Result<Self, LayoutError> {
        Ok(match cfg.encoder {
            EncoderKind::Mlp => Encoder::Mlp,
            EncoderKind::Lstm => Encoder::Lstm(
                Linear::new(layout, &format!("{prefix}.embed"))?,
                Lstm::new(layout, &format!("{prefix}.lstm"))?,
            ),
            EncoderKind::AttnLstm => Encoder::AttnLstm(
                Attention::new(layout, &format!("{prefix}.attention"))?,
                Lstm::new(layout, &format!("{prefix}.lstm"))?,
            ),
        })
    }

    /// Width of the encoding.
    pub fn out_dim(&self) -> usize {
        match self {
            Encoder::Mlp => OBS_DIM,
            Encoder::Lstm(_, l) | Encoder::AttnLstm(_, l) => l.hidden,
        }
    }

    /// FLOPs of the per-state features of `n` states and of one window of `k` over `b`.
    pub fn flops(&self, n: usize, b: usize, k: usize) -> (f64, f64) {
        match self {
            Encoder::Mlp => (0.0, 0.0),
            Encoder::Lstm(e, l) => (
                2.0 * (n * e.inp * e.out) as f64 + 2.0 * (n * 4 * l.hidden * l.inp) as f64,
                2.0 * (b * k * 4 * l.hidden * l.hidden) as f64,
            ),
            Encoder::AttnLstm(a, l) => (
                a.flops(n) + 2.0 * (n * 4 * l.hidden * l.inp) as f64,
                2.0 * (b * k * 4 * l.hidden * l.hidden) as f64,
            ),
        }
    }

    /// Per-state features of times `t_lo..t_hi` of the time-major `states` (`[T, B, 30]`).
    pub fn features(
        &self,
        p: &[f32],
        states: &[f32],
        t_lo: usize,
        t_hi: usize,
        b: usize,
        tape: &mut EncoderTape,
        th: Threads,
    ) {
        tape.t_lo = t_lo;
        tape.b = b;
        let rows = (t_hi - t_lo) * b;
        let x = &states[t_lo * b * OBS_DIM..t_hi * b * OBS_DIM];
        match self {
            Encoder::Mlp => {}
            Encoder::Lstm(embed, lstm) => {
                ensure(&mut tape.feat, rows * embed.out);
                embed.forward(p, x, rows, &mut tape.feat, true, None, th);
                lstm.project(p, &tape.feat, rows, &mut tape.input, th);
            }
            Encoder::AttnLstm(att, lstm) => {
                att.forward(p, x, rows, &mut tape.attn, th);
                lstm.project(p, &tape.attn.out, rows, &mut tape.input, th);
            }
        }
    }

    /// Window `w` of `k` states from time `start` (within the featured range), mask `[T, B]`.
    #[allow(clippy::too_many_arguments)]
    pub fn window(
        &self,
        p: &[f32],
        states: &[f32],
        mask: &[f32],
        start: usize,
        k: usize,
        w: usize,
        tape: &mut EncoderTape,
        th: Threads,
    ) {
        let b = tape.b;
        tape.starts[w] = start;
        match self {
            Encoder::Mlp => {
                let last = start + k - 1;
                let out = &mut tape.out[w];
                ensure(out, b * OBS_DIM);
                out.copy_from_slice(&states[last * b * OBS_DIM..(last + 1) * b * OBS_DIM]);
            }
            Encoder::Lstm(_, lstm) | Encoder::AttnLstm(_, lstm) => {
                let rel = start - tape.t_lo;
                let m = &mask[tape.t_lo * b..];
                lstm.forward(p, &tape.input, rel, k, b, m, &mut tape.windows[w], th);
                let out = &mut tape.out[w];
                ensure(out, b * lstm.hidden);
                out.copy_from_slice(tape.windows[w].last());
            }
        }
    }

    /// Backward of window `w` from `dout[B, out]`, adding the parameter gradients to `g`. The
    /// window must start where the features start (the state window).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        states: &[f32],
        mask: &[f32],
        w: usize,
        dout: &[f32],
        tape: &mut EncoderTape,
        th: Threads,
    ) {
        let (b, t_lo) = (tape.b, tape.t_lo);
        debug_assert_eq!(tape.starts[w], t_lo);
        let m = &mask[t_lo * b..];
        let x = &states[t_lo * b * OBS_DIM..];
        match self {
            Encoder::Mlp => {}
            Encoder::Lstm(embed, lstm) => {
                let k = tape.windows[w].len_k();
                ensure(&mut tape.dfeat, k * b * lstm.inp);
                lstm.backward(
                    p,
                    g,
                    &tape.feat,
                    0,
                    m,
                    dout,
                    Some(&mut tape.dfeat),
                    &mut tape.windows[w],
                    th,
                );
                relu_back(&mut tape.dfeat, &tape.feat[..k * b * lstm.inp]);
                embed.backward(p, Some(g), x, k * b, &tape.dfeat, None, false, th);
            }
            Encoder::AttnLstm(att, lstm) => {
                let k = tape.windows[w].len_k();
                ensure(&mut tape.dfeat, k * b * lstm.inp);
                lstm.backward(
                    p,
                    g,
                    &tape.attn.out,
                    0,
                    m,
                    dout,
                    Some(&mut tape.dfeat),
                    &mut tape.windows[w],
                    th,
                );
                att.backward(p, g, x, k * b, &tape.dfeat, &mut tape.attn, th);
            }
        }
    }
}

/// SAC's actor: encoder, trunk, mean and log-std heads, tanh squash.
#[derive(Debug, Clone)]
pub struct GaussianPolicy {
    /// Its encoder.
    pub encoder: Encoder,
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    lo: f32,
    hi: f32,
}

/// One evaluation of the actor's heads on encoded states.
#[derive(Debug, Default)]
pub struct GaussianPolicyTape {
    trunk: MlpTape,
    mean: Vec<f32>,
    lsz: Vec<f32>,
    log_std: Vec<f32>,
    std: Vec<f32>,
    /// `[B, 3]` squashed actions.
    pub action: Vec<f32>,
    /// `[B]` log-probabilities.
    pub log_prob: Vec<f32>,
    dmean: Vec<f32>,
    dlsz: Vec<f32>,
    dz: Vec<f32>,
    /// `[B, out]` the gradient of the encoding after a backward pass.
    pub denc: Vec<f32>,
    b: usize,
}

/// `log(1 - tanh(u)^2)` as `common::nets::log_one_minus_tanh_sq` computes it.
fn log_one_minus_tanh_sq(u: f32) -> f32 {
    let m2u = u * -2.0;
    let softplus = m2u.max(0.0) + ((-m2u.abs()).exp() + 1.0).ln();
    ((-u) - softplus) * 2.0 + 2.0 * std::f32::consts::LN_2
}

impl GaussianPolicy {
    /// The actor of `cfg` in `layout`.
    pub fn new(cfg: &NetsConfig, layout: &Layout) -> Result<Self, LayoutError> {
        Ok(Self {
            encoder: Encoder::new(cfg, layout, "encoder")?,
            trunk: Mlp::new(layout, "trunk", true)?,
            mean: Linear::new(layout, "mean")?,
            log_std: Linear::new(layout, "log_std")?,
            lo: cfg.log_std_min,
            hi: cfg.log_std_max,
        })
    }

    /// FLOPs of the heads over `b` rows.
    pub fn head_flops(&self, b: usize) -> f64 {
        self.trunk.flops(b) + 4.0 * (b * self.mean.inp * ACTION_DIM) as f64
    }

    /// Reparameterised sample from encodings `enc[B, out]` and noise `[B, 3]`.
    pub fn sample(
        &self,
        p: &[f32],
        enc: &[f32],
        noise: &[f32],
        b: usize,
        tape: &mut GaussianPolicyTape,
        th: Threads,
    ) {
        tape.b = b;
        self.trunk.forward(p, enc, b, &mut tape.trunk, th);
        let n = b * ACTION_DIM;
        for buf in [
            &mut tape.mean,
            &mut tape.lsz,
            &mut tape.log_std,
            &mut tape.std,
            &mut tape.action,
        ] {
            ensure(buf, n);
        }
        ensure(&mut tape.log_prob, b);
        let z = tape.trunk.output();
        self.mean.forward(p, z, b, &mut tape.mean, false, None, th);
        self.log_std
            .forward(p, z, b, &mut tape.lsz, false, None, th);
        let half_ln_2pi = (0.5 * (2.0 * std::f64::consts::PI).ln()) as f32;
        for r in 0..b {
            let mut lp = 0.0;
            for j in 0..ACTION_DIM {
                let i = r * ACTION_DIM + j;
                let ls = tape.lsz[i].clamp(self.lo, self.hi);
                let std = ls.exp();
                let u = tape.mean[i] + std * noise[i];
                tape.log_std[i] = ls;
                tape.std[i] = std;
                tape.action[i] = u.tanh();
                let gauss = ((noise[i] * noise[i]) * -0.5 - ls) - half_ln_2pi;
                lp += gauss - log_one_minus_tanh_sq(u);
            }
            tape.log_prob[r] = lp;
        }
    }

    /// Backward from `daction[B, 3]` and `dlog_prob` (the same for every row): adds the heads'
    /// gradients to `g` and leaves the encoding's gradient in `tape.denc`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        enc: &[f32],
        noise: &[f32],
        daction: &[f32],
        dlog_prob: f32,
        tape: &mut GaussianPolicyTape,
        th: Threads,
    ) {
        let b = tape.b;
        let n = b * ACTION_DIM;
        ensure(&mut tape.dmean, n);
        ensure(&mut tape.dlsz, n);
        for i in 0..n {
            let a = tape.action[i];
            // d/du of -log(1 - tanh(u)^2) is 2 tanh(u).
            let du = daction[i] * (1.0 - a * a) + dlog_prob * 2.0 * a;
            tape.dmean[i] = du;
            let dls = -dlog_prob + du * tape.std[i] * noise[i];
            // The clamp passes the gradient strictly inside its bounds only.
            let inside = tape.lsz[i] > self.lo && tape.lsz[i] < self.hi;
            tape.dlsz[i] = if inside { dls } else { 0.0 };
        }
        let z = tape.trunk.output();
        let zw = self.mean.inp;
        ensure(&mut tape.dz, b * zw);
        self.mean.backward(
            p,
            Some(&mut *g),
            z,
            b,
            &tape.dmean,
            Some(&mut tape.dz),
            false,
            th,
        );
        self.log_std.backward(
            p,
            Some(&mut *g),
            z,
            b,
            &tape.dlsz,
            Some(&mut tape.dz),
            true,
            th,
        );
        ensure(&mut tape.denc, b * self.trunk.inp());
        let (trunk, dz, denc) = (&mut tape.trunk, &tape.dz, &mut tape.denc);
        self.trunk
            .backward(p, Some(g), enc, dz, Some(denc), trunk, th);
    }
}

/// One Q network: encoder, then an MLP of the encoding and the action.
#[derive(Debug, Clone)]
pub struct QNetwork {
    /// Its encoder.
    pub encoder: Encoder,
    head: Mlp,
}

/// One evaluation of a Q head.
#[derive(Debug, Default)]
pub struct QNetworkTape {
    input: Vec<f32>,
    mlp: MlpTape,
    /// `[B, out + 3]` the gradient of the head's input after a backward pass.
    pub dinput: Vec<f32>,
    b: usize,
}

impl QNetworkTape {
    /// `[B]` Q values.
    pub fn q(&self) -> &[f32] {
        self.mlp.output()
    }
}

impl QNetwork {
    /// The critic under `prefix` (`q1`, `q2`).
    pub fn new(cfg: &NetsConfig, layout: &Layout, prefix: &str) -> Result<Self, LayoutError> {
        Ok(Self {
            encoder: Encoder::new(cfg, layout, &format!("{prefix}.encoder"))?,
            head: Mlp::new(layout, &format!("{prefix}.head"), false)?,
        })
    }

    /// FLOPs of the head over `b` rows.
    pub fn head_flops(&self, b: usize) -> f64 {
        self.head.flops(b)
    }

    /// Q of encodings `enc[B, out]` and actions `[B, 3]`.
    pub fn q(
        &self,
        p: &[f32],
        enc: &[f32],
        actions: &[f32],
        b: usize,
        tape: &mut QNetworkTape,
        th: Threads,
    ) {
        let e = self.encoder.out_dim();
        let w = e + ACTION_DIM;
        tape.b = b;
        ensure(&mut tape.input, b * w);
        for r in 0..b {
            tape.input[r * w..r * w + e].copy_from_slice(&enc[r * e..(r + 1) * e]);
            tape.input[r * w + e..(r + 1) * w]
                .copy_from_slice(&actions[r * ACTION_DIM..(r + 1) * ACTION_DIM]);
        }
        self.head.forward(p, &tape.input, b, &mut tape.mlp, th);
    }

    /// Backward from `dq[B]`: adds the head's gradients to `g` when given; the input gradient is
    /// left in `tape.dinput`.
    pub fn backward(
        &self,
        p: &[f32],
        g: Option<&mut [f32]>,
        dq: &[f32],
        tape: &mut QNetworkTape,
        th: Threads,
    ) {
        ensure(&mut tape.dinput, tape.b * self.head.inp());
        let (input, mlp, dinput) = (&tape.input, &mut tape.mlp, &mut tape.dinput);
        self.head.backward(p, g, input, dq, Some(dinput), mlp, th);
    }

    /// The encoding part of the input gradient, `[B, out]`, into `out`.
    pub fn denc(&self, tape: &QNetworkTape, out: &mut Vec<f32>) {
        let e = self.encoder.out_dim();
        let w = e + ACTION_DIM;
        ensure(out, tape.b * e);
        for r in 0..tape.b {
            out[r * e..(r + 1) * e].copy_from_slice(&tape.dinput[r * w..r * w + e]);
        }
    }

    /// Adds the action part of the input gradient to `da[B, 3]`.
    pub fn add_daction(&self, tape: &QNetworkTape, da: &mut [f32]) {
        let e = self.encoder.out_dim();
        let w = e + ACTION_DIM;
        for r in 0..tape.b {
            for j in 0..ACTION_DIM {
                da[r * ACTION_DIM + j] += tape.dinput[r * w + e + j];
            }
        }
    }
}
