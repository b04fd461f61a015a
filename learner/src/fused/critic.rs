//! One critic's passes of a fused update (its target and its online critic with gradients),
//! shared by the twin reward critics and the cost critic, and the two-thread split of the twins.

#![allow(clippy::too_many_arguments)]

use super::kernels::{self, Threads};
use super::nets::{EncoderTape, QNetwork, QNetworkTape};
use crate::algorithm::TrainBatch;

/// One critic's share of an update: its target and online passes, independent of the other
/// critic's, so that with two threads the two run side by side.
#[derive(Default)]
pub(super) struct CriticWork {
    pub(super) target_enc: EncoderTape,
    pub(super) target_q: QNetworkTape,
    pub(super) enc: EncoderTape,
    pub(super) q: QNetworkTape,
    pub(super) pi_q: QNetworkTape,
    pub(super) dq: Vec<f32>,
    pub(super) denc: Vec<f32>,
    /// A whole-layout gradient buffer of which this critic writes only its own range.
    pub(super) g: Vec<f32>,
}

/// The inputs every critic pass reads.
pub(super) struct CriticInputs<'a> {
    pub(super) states: &'a [f32],
    pub(super) mask: &'a [f32],
    pub(super) b: usize,
    pub(super) k: usize,
    pub(super) th: Threads,
}

impl CriticWork {
    /// Q'(s', a') of the target network.
    pub(super) fn target(
        &mut self,
        q: &QNetwork,
        pt: &[f32],
        next_action: &[f32],
        x: &CriticInputs,
    ) {
        let (st, mask, b, k, th) = (x.states, x.mask, x.b, x.k, x.th);
        q.encoder
            .features(pt, st, 1, k + 1, b, &mut self.target_enc, th);
        q.encoder
            .window(pt, st, mask, 1, k, 0, &mut self.target_enc, th);
        q.q(
            pt,
            self.target_enc.out(0),
            next_action,
            b,
            &mut self.target_q,
            th,
        );
    }

    /// The online critic's weighted squared TD error, its gradients into `self.g` (its range
    /// zeroed first); returns the sum of `w e^2`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn online(
        &mut self,
        q: &QNetwork,
        pc: &[f32],
        range: std::ops::Range<usize>,
        batch: &TrainBatch,
        y: &[f32],
        x: &CriticInputs,
    ) -> f64 {
        let (st, mask, b, k, th) = (x.states, x.mask, x.b, x.k, x.th);
        kernels::ensure(&mut self.g, pc.len());
        self.g[range].fill(0.0);
        q.encoder.features(pc, st, 0, k, b, &mut self.enc, th);
        q.encoder.window(pc, st, mask, 0, k, 0, &mut self.enc, th);
        q.q(pc, self.enc.out(0), batch.actions, b, &mut self.q, th);
        kernels::ensure(&mut self.dq, b);
        let mut loss = 0.0f64;
        for r in 0..b {
            let e = self.q.q()[r] - y[r];
            loss += (e * e * batch.weights[r]) as f64;
            self.dq[r] = 2.0 * e * batch.weights[r] / b as f32;
        }
        q.backward(pc, Some(&mut self.g), &self.dq, &mut self.q, th);
        q.denc(&self.q, &mut self.denc);
        q.encoder
            .backward(pc, &mut self.g, st, mask, 0, &self.denc, &mut self.enc, th);
        loss
    }
}

/// Runs `f` for both critics, side by side on two rayon threads when `par`.
pub(super) fn both<A: Send>(
    par: bool,
    work: &mut [CriticWork; 2],
    f: impl Fn(usize, &mut CriticWork) -> A + Sync,
) -> [A; 2] {
    let [w0, w1] = work;
    if par {
        let (a, b) = rayon::join(|| f(0, w0), || f(1, w1));
        [a, b]
    } else {
        [f(0, w0), f(1, w1)]
    }
}
