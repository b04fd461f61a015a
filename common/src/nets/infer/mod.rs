//! [`FastActor`]: SAC's squashed-Gaussian actor (any encoder) as a hand-written forward pass,
//! for the actors' exploration and `alsac eval`'s deterministic actions.
//!
//! Hand-written because candle builds a tensor per operation: at an actor's batch (its envs,
//! 4 by default) one AL-SAC window took 0.9 ms, mostly outside the products (issue 15). Here
//! the products of a few rows (an actor's envs) run on our AVX2 kernel (`infer::kernel`), larger
//! ones on the `gemm` crate, and the rest are plain loops over buffers sized once at
//! construction: `explore` and `act` allocate nothing. The learner is not involved: its fused
//! engine trains on whole batches with gradients, this only reads the weights the actors
//! receive.
//!
//! Windows slide by one state a step and the recurrent encoders read each state alone (an
//! embedding or the entity attention per state, then the LSTM over the window). So the LSTM's
//! input projection of each state, `W_ih enc(s) + b_ih + b_hh`, is memoised per env and reused
//! while the state stays in its window: found by the state's bits, so a hit returns what this
//! state's encoding was under these weights (a product may round a row's last bit differently
//! in a batch of another size, as any batching does; the memo adds no other difference). New
//! weights clear it. Only the recurrence and the heads run for every window.
//!
//! The math is `GaussianPolicy`'s (`tests/infer.rs` compares them on every encoder): Linear
//! is `x W^T + b`; the LSTM's gates are i, f, g, o and a masked step carries the state; the
//! log-std is clamped to its bounds; the action is `tanh(mean + exp(log_std) noise)`.

use std::collections::HashMap;

use candle_core::Var;
use candle_nn::VarMap;

mod kernel;

use super::WeightsError;
use crate::config::{EncoderKind, NetsConfig};
use crate::wire::{ACTION_DIM, ENTITIES, ENTITY_DIM, OBS_DIM};
use kernel::matmul_t;

/// Why a [`FastActor`] could not be built, loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// The policy's variables lack a parameter the config's network has
    /// ([`WeightsError::Missing`]) or hold it in another shape ([`WeightsError::Shape`]).
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// A call's buffers do not fit the envs and window the actor was built for.
    #[error("{what} has {found} floats, {expected} expected ({envs} envs, window {k})")]
    Input {
        /// Which argument.
        what: &'static str,
        /// Its length.
        found: usize,
        /// The length it must have.
        expected: usize,
        /// The actor's envs.
        envs: usize,
        /// The actor's window.
        k: usize,
    },
    /// The config cannot be run (a trunk without layers, a zero width).
    #[error("the network config cannot be run: {0}")]
    Config(String),
    /// candle failed reading a variable.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// A Linear layer: `w` `[out, inp]`, `b` `[out]`.
#[derive(Debug, Clone)]
struct Dense {
    w: Vec<f32>,
    b: Vec<f32>,
    inp: usize,
    out: usize,
}

impl Dense {
    fn load(
        vars: &HashMap<String, Var>,
        name: &str,
        inp: usize,
        out: usize,
    ) -> Result<Self, InferError> {
        Ok(Self {
            w: read(vars, &format!("{name}.weight"), &[out, inp])?,
            b: read(vars, &format!("{name}.bias"), &[out])?,
            inp,
            out,
        })
    }

    /// `y[rows, out] = x[rows, inp] w^T + b`, then ReLU if `relu`.
    fn forward(&self, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
        for r in 0..rows {
            y[r * self.out..(r + 1) * self.out].copy_from_slice(&self.b);
        }
        matmul_t(x, rows, self.inp, &self.w, self.out, y, true);
        if relu {
            y[..rows * self.out]
                .iter_mut()
                .for_each(|v| *v = v.max(0.0));
        }
    }
}

/// The variable `name` of shape `dims`, flattened.
fn read(vars: &HashMap<String, Var>, name: &str, dims: &[usize]) -> Result<Vec<f32>, InferError> {
    let var = vars.get(name).ok_or_else(|| WeightsError::Missing {
        tensor: name.to_string(),
    })?;
    let t = var.as_tensor();
    if t.dims() != dims {
        return Err(WeightsError::Shape {
            tensor: name.to_string(),
            expected: dims.to_vec(),
            found: t.dims().to_vec(),
        }
        .into());
    }
    Ok(t.flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?)
}

/// The entity attention of one state (`EntityAttention`): q, k and v in one `[3d, d]` layer.
#[derive(Debug, Clone)]
struct Attention {
    embed_in: Dense,
    entity: Vec<f32>,
    embed_out: Dense,
    qkv: Dense,
    pool: Dense,
}

/// The encoder's per-state part: what feeds the LSTM.
#[derive(Debug, Clone)]
enum PerState {
    Embed(Dense),
    Attention(Box<Attention>),
}

/// The LSTM: `w_ih` carries both biases.
#[derive(Debug, Clone)]
struct Lstm {
    w_ih: Dense,
    w_hh: Vec<f32>,
    hidden: usize,
}

/// One env's memo: the states of its last window (bits) and their LSTM input projections.
#[derive(Debug, Clone)]
struct Memo {
    bits: Vec<u32>,
    gx: Vec<f32>,
    valid: Vec<bool>,
}

impl Memo {
    fn new(envs: usize, k: usize, gates: usize) -> Self {
        Self {
            bits: vec![0; envs * k * OBS_DIM],
            gx: vec![0.0; envs * k * gates],
            valid: vec![false; envs * k],
        }
    }
}

/// Buffers of one call, sized for `envs * k` states (a window of every env to encode).
#[derive(Debug, Clone)]
struct Scratch {
    todo: Vec<(usize, usize)>,
    states: Vec<f32>,
    tokens_a: Vec<f32>,
    tokens_b: Vec<f32>,
    qkv: Vec<f32>,
    encoded: Vec<f32>,
    gx: Vec<f32>,
    h: Vec<f32>,
    c: Vec<f32>,
    hh: Vec<f32>,
    started: Vec<bool>,
    trunk_a: Vec<f32>,
    trunk_b: Vec<f32>,
    mean: Vec<f32>,
    log_std: Vec<f32>,
}

/// SAC's actor without candle (module doc): built for `envs` windows of `history_len` states.
#[derive(Debug, Clone)]
pub struct FastActor {
    envs: usize,
    k: usize,
    d: usize,
    per_state: Option<PerState>,
    lstm: Option<Lstm>,
    trunk: Vec<Dense>,
    mean: Dense,
    log_std: Dense,
    log_std_min: f32,
    log_std_max: f32,
    memo: Memo,
    next: Memo,
    encoded: u64,
    s: Scratch,
}

impl FastActor {
    /// The actor of `cfg` for `envs` windows, with the weights in `varmap` (the variables of
    /// a `GaussianPolicy` built at its root, as the actors and `alsac eval` build it).
    pub fn new(cfg: &NetsConfig, envs: usize, varmap: &VarMap) -> Result<Self, InferError> {
        let k = cfg.history_len as usize;
        let d = cfg.embed_dim as usize;
        let h = cfg.lstm_hidden as usize;
        let widths: Vec<usize> = cfg.hidden.iter().map(|w| *w as usize).collect();
        if envs == 0 || k == 0 || widths.is_empty() || widths.contains(&0) {
            return Err(InferError::Config(format!(
                "{envs} envs, window {k}, trunk widths {widths:?}"
            )));
        }
        let recurrent = !matches!(cfg.encoder, EncoderKind::Mlp);
        let enc_out = if recurrent { h } else { OBS_DIM };
        let gates = if recurrent { 4 * h } else { 0 };
        let rows = envs * k;
        let widest = widths.iter().copied().max().unwrap_or(1);
        let tok = if matches!(cfg.encoder, EncoderKind::AttnLstm) {
            rows * ENTITIES * d
        } else {
            0
        };
        let empty = || Dense {
            w: Vec::new(),
            b: Vec::new(),
            inp: 0,
            out: 0,
        };
        let mut actor = Self {
            envs,
            k,
            d,
            per_state: None,
            lstm: None,
            trunk: Vec::new(),
            mean: empty(),
            log_std: empty(),
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
            memo: Memo::new(envs, k, gates),
            next: Memo::new(envs, k, gates),
            encoded: 0,
            s: Scratch {
                todo: Vec::with_capacity(rows),
                states: vec![0.0; rows * OBS_DIM],
                tokens_a: vec![0.0; tok],
                tokens_b: vec![0.0; tok],
                qkv: vec![0.0; 3 * tok],
                encoded: vec![0.0; if recurrent { rows * d } else { 0 }],
                gx: vec![0.0; rows * gates],
                h: vec![0.0; envs * enc_out],
                c: vec![0.0; envs * h],
                hh: vec![0.0; envs * gates],
                started: vec![false; envs],
                trunk_a: vec![0.0; envs * widest],
                trunk_b: vec![0.0; envs * widest],
                mean: vec![0.0; envs * ACTION_DIM],
                log_std: vec![0.0; envs * ACTION_DIM],
            },
        };
        actor.load(cfg, varmap)?;
        Ok(actor)
    }

    /// Reads the weights in `varmap` (after each weights message) and clears the memo.
    pub fn load(&mut self, cfg: &NetsConfig, varmap: &VarMap) -> Result<(), InferError> {
        let vars = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        let (d, h) = (cfg.embed_dim as usize, cfg.lstm_hidden as usize);
        let e = "encoder";
        let (per_state, lstm_in) = match cfg.encoder {
            EncoderKind::Mlp => (None, 0),
            EncoderKind::Lstm => (
                Some(PerState::Embed(Dense::load(
                    &vars,
                    &format!("{e}.embed"),
                    OBS_DIM,
                    d,
                )?)),
                d,
            ),
            EncoderKind::AttnLstm => {
                let a = format!("{e}.attention");
                let (q, k, v) = (
                    Dense::load(&vars, &format!("{a}.q"), d, d)?,
                    Dense::load(&vars, &format!("{a}.k"), d, d)?,
                    Dense::load(&vars, &format!("{a}.v"), d, d)?,
                );
                let qkv = Dense {
                    w: [q.w, k.w, v.w].concat(),
                    b: [q.b, k.b, v.b].concat(),
                    inp: d,
                    out: 3 * d,
                };
                let att = Attention {
                    embed_in: Dense::load(&vars, &format!("{a}.embed.0"), ENTITY_DIM, d)?,
                    entity: read(&vars, &format!("{a}.entity"), &[ENTITIES, d])?,
                    embed_out: Dense::load(&vars, &format!("{a}.embed.1"), d, d)?,
                    qkv,
                    pool: Dense::load(&vars, &format!("{a}.pool"), ENTITIES * d, d)?,
                };
                (Some(PerState::Attention(Box::new(att))), d)
            }
        };
        let lstm = if per_state.is_some() {
            let l = format!("{e}.lstm");
            let b_ih = read(&vars, &format!("{l}.bias_ih_l0"), &[4 * h])?;
            let b_hh = read(&vars, &format!("{l}.bias_hh_l0"), &[4 * h])?;
            Some(Lstm {
                w_ih: Dense {
                    w: read(&vars, &format!("{l}.weight_ih_l0"), &[4 * h, lstm_in])?,
                    b: b_ih.iter().zip(&b_hh).map(|(a, b)| a + b).collect(),
                    inp: lstm_in,
                    out: 4 * h,
                },
                w_hh: read(&vars, &format!("{l}.weight_hh_l0"), &[4 * h, h])?,
                hidden: h,
            })
        } else {
            None
        };
        let mut inp = if lstm.is_some() { h } else { OBS_DIM };
        let mut trunk = Vec::with_capacity(cfg.hidden.len());
        for (i, w) in cfg.hidden.iter().enumerate() {
            trunk.push(Dense::load(&vars, &format!("trunk.{i}"), inp, *w as usize)?);
            inp = *w as usize;
        }
        self.mean = Dense::load(&vars, "mean", inp, ACTION_DIM)?;
        self.log_std = Dense::load(&vars, "log_std", inp, ACTION_DIM)?;
        self.per_state = per_state;
        self.lstm = lstm;
        self.trunk = trunk;
        self.memo.valid.fill(false);
        Ok(())
    }

    /// Exploratory actions `[envs, 3]` into `out` for windows `[envs, k, 30]` and masks
    /// `[envs, k]` (1 for real states, 0 for padding), with standard-normal `noise` `[envs, 3]`.
    pub fn explore(
        &mut self,
        window: &[f32],
        mask: &[f32],
        noise: &[f32],
        out: &mut [f32],
    ) -> Result<(), InferError> {
        self.check("noise", noise.len(), self.envs * ACTION_DIM)?;
        self.distribution(window, mask, out)?;
        let s = &self.s;
        for i in 0..out.len() {
            out[i] = (s.mean[i] + s.log_std[i].exp() * noise[i]).tanh();
        }
        Ok(())
    }

    /// The deterministic actions, `tanh(mean)`, into `out` `[envs, 3]`.
    pub fn act(&mut self, window: &[f32], mask: &[f32], out: &mut [f32]) -> Result<(), InferError> {
        self.distribution(window, mask, out)?;
        for (o, m) in out.iter_mut().zip(&self.s.mean) {
            *o = m.tanh();
        }
        Ok(())
    }

    /// How many states the recurrent encoder has encoded (the rest came from the memo).
    pub fn states_encoded(&self) -> u64 {
        self.encoded
    }

    fn check(&self, what: &'static str, found: usize, expected: usize) -> Result<(), InferError> {
        if found == expected {
            Ok(())
        } else {
            Err(InferError::Input {
                what,
                found,
                expected,
                envs: self.envs,
                k: self.k,
            })
        }
    }

    /// Mean and clamped log-std into the scratch buffers.
    fn distribution(
        &mut self,
        window: &[f32],
        mask: &[f32],
        out: &[f32],
    ) -> Result<(), InferError> {
        let (e, k) = (self.envs, self.k);
        self.check("window", window.len(), e * k * OBS_DIM)?;
        self.check("mask", mask.len(), e * k)?;
        self.check("actions", out.len(), e * ACTION_DIM)?;
        if self.lstm.is_some() {
            self.encode(window, mask);
            self.recur(mask);
        } else {
            for i in 0..e {
                let last = (i * k + k - 1) * OBS_DIM;
                self.s.h[i * OBS_DIM..(i + 1) * OBS_DIM]
                    .copy_from_slice(&window[last..last + OBS_DIM]);
            }
        }
        let s = &mut self.s;
        for (i, layer) in self.trunk.iter().enumerate() {
            let (src, dst): (&[f32], &mut [f32]) = match (i, i % 2) {
                (0, _) => (&s.h, &mut s.trunk_a),
                (_, 1) => (&s.trunk_a, &mut s.trunk_b),
                _ => (&s.trunk_b, &mut s.trunk_a),
            };
            layer.forward(src, e, dst, true);
        }
        let x: &[f32] = if self.trunk.len() % 2 == 1 {
            &s.trunk_a
        } else {
            &s.trunk_b
        };
        self.mean.forward(x, e, &mut s.mean, false);
        self.log_std.forward(x, e, &mut s.log_std, false);
        let (lo, hi) = (self.log_std_min, self.log_std_max);
        s.log_std.iter_mut().for_each(|v| *v = v.clamp(lo, hi));
        Ok(())
    }

    /// The LSTM input projection of every real state of the windows into `self.next`, from
    /// the memo where the state was seen (by its bits), computed where not; then the memo
    /// becomes `self.next`.
    fn encode(&mut self, window: &[f32], mask: &[f32]) {
        let (e, k) = (self.envs, self.k);
        let Some(lstm) = &self.lstm else { return };
        let g = lstm.w_ih.out;
        let s = &mut self.s;
        s.todo.clear();
        for i in 0..e {
            for t in 0..k {
                let slot = i * k + t;
                self.next.valid[slot] = false;
                if mask[slot] == 0.0 {
                    continue;
                }
                let state = &window[slot * OBS_DIM..(slot + 1) * OBS_DIM];
                let bits = &mut self.next.bits[slot * OBS_DIM..(slot + 1) * OBS_DIM];
                for (b, v) in bits.iter_mut().zip(state) {
                    *b = v.to_bits();
                }
                let hit = (0..k).map(|u| i * k + u).find(|&old| {
                    self.memo.valid[old]
                        && self.memo.bits[old * OBS_DIM..(old + 1) * OBS_DIM] == *bits
                });
                match hit {
                    Some(old) => {
                        self.next.gx[slot * g..(slot + 1) * g]
                            .copy_from_slice(&self.memo.gx[old * g..(old + 1) * g]);
                    }
                    None => {
                        let n = s.todo.len();
                        s.states[n * OBS_DIM..(n + 1) * OBS_DIM].copy_from_slice(state);
                        s.todo.push((i, t));
                    }
                }
                self.next.valid[slot] = true;
            }
        }
        let n = s.todo.len();
        self.encoded += n as u64;
        if n > 0 {
            match &self.per_state {
                Some(PerState::Embed(embed)) => embed.forward(&s.states, n, &mut s.encoded, true),
                Some(PerState::Attention(att)) => attend(att, self.d, n, s),
                None => {}
            }
            lstm.w_ih.forward(&s.encoded, n, &mut s.gx, false);
            for (j, &(i, t)) in s.todo.iter().enumerate() {
                let slot = i * k + t;
                self.next.gx[slot * g..(slot + 1) * g].copy_from_slice(&s.gx[j * g..(j + 1) * g]);
            }
        }
        std::mem::swap(&mut self.memo, &mut self.next);
    }

    /// The masked LSTM over each window from the memoised input projections: the last hidden
    /// state of every env into `s.h`.
    fn recur(&mut self, mask: &[f32]) {
        let (e, k) = (self.envs, self.k);
        let Some(lstm) = &self.lstm else { return };
        let (hd, g) = (lstm.hidden, lstm.w_ih.out);
        let s = &mut self.s;
        s.h[..e * hd].fill(0.0);
        s.c[..e * hd].fill(0.0);
        s.started.fill(false);
        for t in 0..k {
            let live = (0..e).any(|i| mask[i * k + t] != 0.0);
            if !live {
                continue;
            }
            let any_started = s.started.iter().any(|&b| b);
            if any_started {
                matmul_t(&s.h, e, hd, &lstm.w_hh, g, &mut s.hh, false);
            }
            for i in 0..e {
                if mask[i * k + t] == 0.0 {
                    continue;
                }
                let gx = &self.memo.gx[(i * k + t) * g..(i * k + t + 1) * g];
                let hh = &s.hh[i * g..(i + 1) * g];
                let with_h = s.started[i];
                let h = &mut s.h[i * hd..(i + 1) * hd];
                let c = &mut s.c[i * hd..(i + 1) * hd];
                for j in 0..hd {
                    let pre = |q: usize| gx[q * hd + j] + if with_h { hh[q * hd + j] } else { 0.0 };
                    let ig = sigmoid(pre(0));
                    let fg = sigmoid(pre(1));
                    let cg = pre(2).tanh();
                    let og = sigmoid(pre(3));
                    c[j] = fg * c[j] + ig * cg;
                    h[j] = og * c[j].tanh();
                }
                s.started[i] = true;
            }
        }
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The entity attention of the `n` states in `s.states` into `s.encoded` `[n, d]`.
fn attend(att: &Attention, d: usize, n: usize, s: &mut Scratch) {
    let rows = n * ENTITIES;
    // The states' tokens are their 6-float slices: `[n, 30]` is `[n * 5, 6]`.
    att.embed_in
        .forward(&s.states, rows, &mut s.tokens_a, false);
    for r in 0..rows {
        let slot = r % ENTITIES;
        let h = &mut s.tokens_a[r * d..(r + 1) * d];
        for (v, ent) in h.iter_mut().zip(&att.entity[slot * d..(slot + 1) * d]) {
            *v = (*v + ent).max(0.0);
        }
    }
    att.embed_out
        .forward(&s.tokens_a, rows, &mut s.tokens_b, true);
    att.qkv.forward(&s.tokens_b, rows, &mut s.qkv, false);
    // A = softmax(q k^T / sqrt(d)) v + e, per state, into tokens_a.
    let scale = 1.0 / (d as f32).sqrt();
    let stride = 3 * d;
    for st in 0..n {
        let base = st * ENTITIES;
        for a in 0..ENTITIES {
            let q = &s.qkv[(base + a) * stride..(base + a) * stride + d];
            let mut scores = [0.0f32; ENTITIES];
            for (b, sc) in scores.iter_mut().enumerate() {
                let kk = &s.qkv[(base + b) * stride + d..(base + b) * stride + 2 * d];
                *sc = q.iter().zip(kk).map(|(x, y)| x * y).sum::<f32>() * scale;
            }
            let top = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut total = 0.0;
            for sc in scores.iter_mut() {
                *sc = (*sc - top).exp();
                total += *sc;
            }
            let out = &mut s.tokens_a[(base + a) * d..(base + a + 1) * d];
            out.copy_from_slice(&s.tokens_b[(base + a) * d..(base + a + 1) * d]);
            for (b, sc) in scores.iter().enumerate() {
                let w = sc / total;
                let v = &s.qkv[(base + b) * stride + 2 * d..(base + b + 1) * stride];
                for (o, x) in out.iter_mut().zip(v) {
                    *o += w * x;
                }
            }
        }
    }
    // The pool reads each state's 5 attended tokens as one `[5 d]` row.
    att.pool.forward(&s.tokens_a, n, &mut s.encoded, false);
}
