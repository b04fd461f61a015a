//! [`Attention`]: `common::nets::EntityAttention` with the query-key fold, its tape, and the
//! multiversioned per-state score and mixing passes.

use super::linear::Linear;
use super::math::{add_rows, ensure, relu_back};
use super::matmul::{mm, Threads};
use crate::fused::layout::{Layout, LayoutError};

/// `common::nets::EntityAttention` over states of 5 tokens of 6 floats.
#[derive(Debug, Clone, Copy)]
pub struct Attention {
    embed_in: Linear,
    entity: usize,
    embed_out: Linear,
    q: Linear,
    k: Linear,
    v: Linear,
    pool: Linear,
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
        let embed_in = Linear::new(layout, &format!("{prefix}.embed.0"))?;
        let (entity, _) = layout.find(&format!("{prefix}.entity"), 2)?;
        let dim = embed_in.out;
        let attention = Self {
            embed_in,
            entity,
            embed_out: Linear::new(layout, &format!("{prefix}.embed.1"))?,
            q: Linear::new(layout, &format!("{prefix}.q"))?,
            k: Linear::new(layout, &format!("{prefix}.k"))?,
            v: Linear::new(layout, &format!("{prefix}.v"))?,
            pool: Linear::new(layout, &format!("{prefix}.pool"))?,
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
        let dense = |l: &Linear| 2.0 * (l.inp * l.out) as f64;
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
