//! The networks actor and learner share exactly (SPEC.md section 3): the only code that names
//! candle. Built only with the `nets` feature, so the replay server need not build candle.
//!
//! Every layer is a struct with `new(config, vb)` and a forward function; `VarBuilder`
//! prefixes are the stable parameter names (and so the safetensors keys of the weights
//! message): `encoder.*`, `trunk.{0,1,..}`, `mean`, `log_std` for the policy; `q1.*` and `q2.*`
//! for the critics.
//!
//! Inputs are windows: `states` `[B, K, 30]` (oldest first, the current state last) and `mask`
//! `[B, K]` (1 for real states, 0 for the zero padding before an episode's start).
//!
//! Just over 600 lines: the three encoders and the policy and critic heads share the masking
//! helpers here; moving each encoder to its own file is the seam when it grows.

mod acting;
pub mod adam;
pub mod infer;
pub mod onpolicy;
pub use acting::ActingPolicy;

/// candle itself, for the learner's algorithms (so that this module stays its only door).
pub use candle_core as candle;
pub use candle_nn;

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::rnn::{LSTMConfig, LSTMState, RNN};
use candle_nn::{linear, Linear, VarBuilder, VarMap};

use crate::config::{EncoderKind, NetsConfig};
use crate::wire::{ACTION_DIM, ENTITIES, ENTITY_DIM, OBS_DIM};

/// Layers of `Linear` with ReLU between them (not after the last).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    relu_last: bool,
}

impl Mlp {
    /// `in_dim -> widths[0] -> ... -> widths[n-1]`, layers named `0`, `1`, ...; `relu_last`
    /// puts a ReLU after the last layer too (for trunks whose output feeds further layers).
    pub fn new(in_dim: usize, widths: &[usize], relu_last: bool, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::with_capacity(widths.len());
        let mut d = in_dim;
        for (i, w) in widths.iter().enumerate() {
            layers.push(linear(d, *w, vb.pp(i.to_string()))?);
            d = *w;
        }
        Ok(Self { layers, relu_last })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if self.relu_last || i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// Single-head scaled dot-product attention over the 5 entity tokens of one state, pooled to
/// one vector (paper eq. 1-3): `e = MLP(token, slot)` (two layers, ReLU),
/// `alpha = softmax(e_Q e_K^T / sqrt(d))`, `A = alpha e_V + e` (`[5, d]`), pooled to one `d`
/// vector by a learned linear map of the 5 attended tokens (`pool`, `[d, 5 d]`).
///
/// Three additions to the paper's equations. The residual `+ e` (as in every transformer
/// block): without it the chain embedding -> V -> pool -> LSTM trains so slowly that a
/// supervised probe (regress `tanh(2 (target - tcp))`) sat at 1/3 of its initial loss after 900
/// Adam steps, where the LSTM encoder reached 0.1% in 300. And two because the tokens' slots
/// (end effector, target, obstacle 1, 2, 3) matter: the embedding MLP sees the slot (a learned `[5, d]`
/// parameter `entity` added to its first layer's output, the same as a one-hot slot id
/// concatenated to the token), and the pooling is slot-aware. With one MLP shared by all tokens
/// and a mean over them, attention is permutation invariant and cannot tell the end effector
/// from the target: the learning test's AL-SAC stayed at the random return with a mean pool
/// (a mean is the special case `pool = [I/5 ... I/5]`, which the hand-computed test uses).
#[derive(Debug, Clone)]
pub struct EntityAttention {
    embed_in: Linear,
    entity: Tensor,
    embed_out: Linear,
    pool: Linear,
    q: Linear,
    k: Linear,
    v: Linear,
    dim: usize,
}

impl EntityAttention {
    /// Tokens of 6 floats embedded to `dim`.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            embed_in: linear(ENTITY_DIM, dim, vb.pp("embed").pp("0"))?,
            entity: vb.get((ENTITIES, dim), "entity")?,
            embed_out: linear(dim, dim, vb.pp("embed").pp("1"))?,
            pool: linear(ENTITIES * dim, dim, vb.pp("pool"))?,
            q: linear(dim, dim, vb.pp("q"))?,
            k: linear(dim, dim, vb.pp("k"))?,
            v: linear(dim, dim, vb.pp("v"))?,
            dim,
        })
    }

    /// `[N, 30]` states -> `[N, dim]`.
    pub fn forward(&self, states: &Tensor) -> Result<Tensor> {
        let n = states.dim(0)?;
        let tokens = states.reshape((n, ENTITIES, ENTITY_DIM))?;
        let h = self
            .embed_in
            .forward(&tokens)?
            .broadcast_add(&self.entity)?
            .relu()?;
        let e = self.embed_out.forward(&h)?.relu()?; // [N, 5, d]
        let q = self.q.forward(&e)?;
        let k = self.k.forward(&e)?;
        let v = self.v.forward(&e)?;
        let scores = (q.matmul(&k.transpose(1, 2)?)? / (self.dim as f64).sqrt())?; // [N, 5, 5]
                                                                                   // The differentiable softmax: the fused `softmax_last_dim` has no backward pass.
        let alpha = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let h = (alpha.matmul(&v)? + &e)?; // [N, 5, d]
        self.pool.forward(&h.reshape((n, ENTITIES * self.dim))?)
    }
}

/// An LSTM over a window that skips the padded steps: where `mask` is 0 the state is carried
/// unchanged, so padding before an episode's start has no effect.
#[derive(Debug, Clone)]
pub struct MaskedLstm {
    lstm: candle_nn::rnn::LSTM,
    hidden: usize,
}

impl MaskedLstm {
    /// `in_dim -> hidden`, PyTorch parameter names (`weight_ih_l0`, ...).
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            lstm: candle_nn::rnn::lstm(in_dim, hidden, LSTMConfig::default(), vb)?,
            hidden,
        })
    }

    /// `[B, K, in]` and `[B, K]` -> the last hidden state `[B, hidden]`.
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, k, _) = x.dims3()?;
        let mut state = self.lstm.zero_state(b)?;
        for t in 0..k {
            let xt = x.narrow(1, t, 1)?.squeeze(1)?;
            let next = self.lstm.step(&xt, &state)?;
            let m = mask.narrow(1, t, 1)?.broadcast_as((b, self.hidden))?;
            let keep = (1.0 - &m)?;
            state = LSTMState::new(
                ((next.h * &m)? + (state.h * &keep)?)?,
                ((next.c * &m)? + (state.c * &keep)?)?,
            );
        }
        Ok(state.h)
    }
}

/// The state encoder in front of every head.
#[derive(Debug, Clone)]
pub enum Encoder {
    /// The current state, as it is.
    Mlp,
    /// Linear embedding of each state, LSTM over the window.
    Lstm {
        /// `embed`: 30 -> d.
        embed: Linear,
        /// `lstm`: d -> hidden.
        lstm: MaskedLstm,
    },
    /// Entity attention per state, LSTM over the window of pooled vectors.
    AttnLstm {
        /// `attention`.
        attention: EntityAttention,
        /// `lstm`: d -> hidden.
        lstm: MaskedLstm,
    },
}

impl Encoder {
    /// The encoder the config names, under `vb`.
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim as usize;
        let h = cfg.lstm_hidden as usize;
        Ok(match cfg.encoder {
            EncoderKind::Mlp => Encoder::Mlp,
            EncoderKind::Lstm => Encoder::Lstm {
                embed: linear(OBS_DIM, d, vb.pp("embed"))?,
                lstm: MaskedLstm::new(d, h, vb.pp("lstm"))?,
            },
            EncoderKind::AttnLstm => Encoder::AttnLstm {
                attention: EntityAttention::new(d, vb.pp("attention"))?,
                lstm: MaskedLstm::new(d, h, vb.pp("lstm"))?,
            },
        })
    }

    /// Width of the encoded state.
    pub fn out_dim(cfg: &NetsConfig) -> usize {
        match cfg.encoder {
            EncoderKind::Mlp => OBS_DIM,
            EncoderKind::Lstm | EncoderKind::AttnLstm => cfg.lstm_hidden as usize,
        }
    }

    /// `[B, K, 30]`, `[B, K]` -> `[B, out_dim]`.
    pub fn forward(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, k, _) = states.dims3()?;
        match self {
            Encoder::Mlp => states.narrow(1, k - 1, 1)?.squeeze(1),
            Encoder::Lstm { embed, lstm } => {
                let e = embed.forward(states)?.relu()?;
                lstm.forward(&e, mask)
            }
            Encoder::AttnLstm { attention, lstm } => {
                let flat = states.reshape((b * k, OBS_DIM))?;
                let h = attention.forward(&flat)?;
                let d = h.dim(1)?;
                lstm.forward(&h.reshape((b, k, d))?, mask)
            }
        }
    }
}

/// `log(1 - tanh(u)^2)`, computed stably from the pre-squash `u`: `2 (ln 2 - u - softplus(-2u))`.
pub fn log_one_minus_tanh_sq(u: &Tensor) -> Result<Tensor> {
    let minus_2u = (u * -2.0)?;
    // softplus(x) = max(x, 0) + ln(1 + exp(-|x|))
    let softplus = (minus_2u.relu()? + ((minus_2u.abs()? * -1.0)?.exp()? + 1.0)?.log()?)?;
    ((u * -1.0)? - softplus)?.affine(2.0, 2.0 * std::f64::consts::LN_2)
}

/// The encoder and MLP trunk every actor starts with, and the trunk's output width.
fn encoder_and_trunk(cfg: &NetsConfig, vb: &VarBuilder) -> Result<(Encoder, Mlp, usize)> {
    let widths: Vec<usize> = cfg.hidden.iter().map(|w| *w as usize).collect();
    let last = *widths.last().unwrap_or(&256);
    Ok((
        Encoder::new(cfg, vb.pp("encoder"))?,
        Mlp::new(Encoder::out_dim(cfg), &widths, true, vb.pp("trunk"))?,
        last,
    ))
}

/// An action drawn from the squashed Gaussian.
#[derive(Debug, Clone)]
pub struct PolicySample {
    /// `[B, 3]` actions in (-1, 1).
    pub action: Tensor,
    /// `[B]` log-probabilities of the actions (with the tanh correction).
    pub log_prob: Tensor,
    /// `[B, 3]` the squashed mean (the deterministic action).
    pub mean_action: Tensor,
}

/// SAC's actor: encoder, MLP trunk, mean and log-std heads, tanh squash.
#[derive(Debug, Clone)]
pub struct GaussianPolicy {
    encoder: Encoder,
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    log_std_min: f64,
    log_std_max: f64,
}

impl GaussianPolicy {
    /// The actor of `cfg` under `vb`.
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        let (encoder, trunk, last) = encoder_and_trunk(cfg, &vb)?;
        Ok(Self {
            encoder,
            trunk,
            mean: linear(last, ACTION_DIM, vb.pp("mean"))?,
            log_std: linear(last, ACTION_DIM, vb.pp("log_std"))?,
            log_std_min: cfg.log_std_min as f64,
            log_std_max: cfg.log_std_max as f64,
        })
    }

    /// Mean and clamped log-std of the pre-squash Gaussian, `[B, 3]` each.
    pub fn distribution(&self, states: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let z = self.trunk.forward(&self.encoder.forward(states, mask)?)?;
        let mean = self.mean.forward(&z)?;
        // A hard clamp, as Stable-Baselines3 does: a fresh head's output is near 0, so the
        // initial std is near 1 and the policy explores. (A tanh rescale of the bounds starts
        // at their midpoint instead: log-std -9, std 1e-4, for [-20, 2].)
        let log_std = self
            .log_std
            .forward(&z)?
            .clamp(self.log_std_min, self.log_std_max)?;
        Ok((mean, log_std))
    }

    /// Reparameterised sample with standard-normal `noise` `[B, 3]`, and its log-probability
    /// computed from the pre-squash sample (never through atanh).
    pub fn sample(&self, states: &Tensor, mask: &Tensor, noise: &Tensor) -> Result<PolicySample> {
        let (mean, log_std) = self.distribution(states, mask)?;
        let u = (&mean + (log_std.exp()? * noise)?)?;
        let action = u.tanh()?;
        // log N(u; mean, std) = -0.5 noise^2 - log_std - 0.5 ln(2 pi), per dimension.
        let gauss = ((noise.sqr()? * -0.5)? - &log_std)?
            .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let log_prob = (gauss - log_one_minus_tanh_sq(&u)?)?.sum(D::Minus1)?;
        Ok(PolicySample {
            action,
            log_prob,
            mean_action: mean.tanh()?,
        })
    }

    /// The deterministic action, `tanh(mean)`.
    pub fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.distribution(states, mask)?.0.tanh()
    }
}

/// TD3's actor: encoder, MLP trunk, tanh output.
#[derive(Debug, Clone)]
pub struct DeterministicPolicy {
    encoder: Encoder,
    trunk: Mlp,
    out: Linear,
}

impl DeterministicPolicy {
    /// The actor of `cfg` under `vb`.
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        let (encoder, trunk, last) = encoder_and_trunk(cfg, &vb)?;
        Ok(Self {
            encoder,
            trunk,
            out: linear(last, ACTION_DIM, vb.pp("out"))?,
        })
    }

    /// `[B, 3]` actions in (-1, 1).
    pub fn act(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.out
            .forward(&self.trunk.forward(&self.encoder.forward(states, mask)?)?)?
            .tanh()
    }
}

/// One Q network: its own encoder, the action concatenated to the encoded state, an MLP.
#[derive(Debug, Clone)]
pub struct QNetwork {
    encoder: Encoder,
    head: Mlp,
}

impl QNetwork {
    /// The critic of `cfg` under `vb`.
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        let mut widths: Vec<usize> = cfg.hidden.iter().map(|w| *w as usize).collect();
        widths.push(1);
        Ok(Self {
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            head: Mlp::new(
                Encoder::out_dim(cfg) + ACTION_DIM,
                &widths,
                false,
                vb.pp("head"),
            )?,
        })
    }

    /// The encoded state, `[B, out_dim]` (reusable across actions).
    pub fn encode(&self, states: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.encoder.forward(states, mask)
    }

    /// Q of an encoded state and an action, `[B]`.
    pub fn q_encoded(&self, encoded: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.head
            .forward(&Tensor::cat(&[encoded, action], D::Minus1)?)?
            .squeeze(D::Minus1)
    }

    /// Q of a window and an action, `[B]`.
    pub fn q(&self, states: &Tensor, mask: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.q_encoded(&self.encode(states, mask)?, action)
    }
}

/// Twin critics `q1`, `q2`.
#[derive(Debug, Clone)]
pub struct TwinQ {
    /// The first critic.
    pub q1: QNetwork,
    /// The second critic.
    pub q2: QNetwork,
}

impl TwinQ {
    /// Both critics of `cfg` under `vb` (`q1.*`, `q2.*`).
    pub fn new(cfg: &NetsConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q1: QNetwork::new(cfg, vb.pp("q1"))?,
            q2: QNetwork::new(cfg, vb.pp("q2"))?,
        })
    }
}

/// The window tensors of a batch on `device`: states `[B, K, 30]` and mask `[B, K]`.
pub fn window_tensors(
    states: &[f32],
    mask: &[f32],
    batch: usize,
    k: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    Ok((
        Tensor::from_slice(states, (batch, k, OBS_DIM), device)?,
        Tensor::from_slice(mask, (batch, k), device)?.to_dtype(DType::F32)?,
    ))
}

/// A stable 32-bit hash of the network config, carried with weights and checkpoints so that
/// weights of another shape are refused before any tensor is read.
pub fn config_hash(cfg: &NetsConfig) -> u32 {
    let text = format!(
        "{:?}|{}|{}|{}|{:?}",
        cfg.encoder, cfg.history_len, cfg.embed_dim, cfg.lstm_hidden, cfg.hidden
    );
    crc32fast::hash(text.as_bytes())
}

/// Re-initialises every variable of `varmap` (but PPO's `*.obs_norm.*`) from a seeded
/// generator, with PyTorch's default bounds: Linear weights and biases U(+-1/sqrt(fan_in)), LSTM parameters U(+-1/sqrt(hidden)).
///
/// candle's CPU backend cannot be seeded (`Device::Cpu.set_seed` fails with "cannot seed the
/// CPU rng"), so networks built through a `VarBuilder` start from different weights in every
/// run; this makes the same seed give the same networks. Variables are visited by name.
pub fn init_seeded(varmap: &VarMap, seed: u64) -> Result<()> {
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut rng = crate::rng::Rng::new(seed);
    for name in names {
        // PPO's observation normaliser is no weight: it stays the identity, and draws nothing,
        // so the other variables get the numbers they got before it existed.
        if onpolicy::OBS_NORM_TENSORS
            .iter()
            .any(|t| name.ends_with(&format!(".{t}")))
        {
            continue;
        }
        let var = &vars[name];
        let dims = var.as_tensor().dims().to_vec();
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let bound = if leaf.starts_with("weight_") || leaf.starts_with("bias_") {
            // LSTM: [4 hidden, in], [4 hidden, hidden], [4 hidden].
            1.0 / ((dims[0] / 4).max(1) as f64).sqrt()
        } else if dims.len() == 2 {
            1.0 / (dims[1].max(1) as f64).sqrt()
        } else {
            // A Linear bias: the fan-in of its weight.
            let weight = format!("{}weight", &name[..name.len() - leaf.len()]);
            let fan_in = vars
                .get(&weight)
                .map_or(dims[0], |w| w.as_tensor().dims()[1]);
            1.0 / (fan_in.max(1) as f64).sqrt()
        };
        let n: usize = dims.iter().product();
        let values: Vec<f32> = (0..n)
            .map(|_| ((rng.next_f64() * 2.0 - 1.0) * bound) as f32)
            .collect();
        var.set(&Tensor::from_vec(values, dims.as_slice(), var.device())?)?;
    }
    Ok(())
}

/// Why weights could not be loaded into a network.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The bytes are not a safetensors file.
    #[error("not a safetensors file: {0}")]
    Malformed(String),
    /// A parameter of the network is not in the file.
    #[error("the weights have no tensor {tensor:?}")]
    Missing {
        /// The parameter.
        tensor: String,
    },
    /// A tensor's shape differs from the network's parameter.
    #[error("tensor {tensor:?} has shape {found:?} but the configured network has {expected:?}")]
    Shape {
        /// The parameter.
        tensor: String,
        /// The network's shape.
        expected: Vec<usize>,
        /// The file's shape.
        found: Vec<usize>,
    },
    /// A tensor that is no parameter of the network.
    #[error("tensor {tensor:?} belongs to no parameter of the configured network")]
    Unexpected {
        /// Its name.
        tensor: String,
    },
    /// A value is NaN or infinite.
    #[error("tensor {tensor:?} holds NaN or infinite values")]
    NonFinite {
        /// Its name.
        tensor: String,
    },
    /// candle failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The variables of `varmap` as a safetensors file (the weights message; PyTorch's
/// `safetensors.torch.load` reads it).
pub fn export_safetensors(varmap: &VarMap) -> std::result::Result<Vec<u8>, WeightsError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let tensors: std::collections::HashMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    safetensors::serialize(&tensors, None).map_err(|e| WeightsError::Malformed(e.to_string()))
}

/// Loads a safetensors file into the variables of `varmap`. Every variable must be there with
/// its shape and finite values (PPO's `*.obs_norm.*` may be absent: they stay as they are),
/// and nothing else; nothing changes unless all of it fits.
pub fn import_safetensors(varmap: &VarMap, bytes: &[u8]) -> std::result::Result<(), WeightsError> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| WeightsError::Malformed(e.to_string()))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    // PPO's observation normaliser came after the first shipped PPO weights: without its
    // tensors, it stays as it is (the identity in fresh networks).
    let optional = |name: &str| {
        onpolicy::OBS_NORM_TENSORS
            .iter()
            .any(|t| name.ends_with(&format!(".{t}")))
    };
    names.retain(|n| tensors.contains_key(*n) || !optional(n));
    for name in &names {
        let t = tensors.get(*name).ok_or_else(|| WeightsError::Missing {
            tensor: (*name).clone(),
        })?;
        let want = data[*name].as_tensor().dims();
        if t.dims() != want {
            return Err(WeightsError::Shape {
                tensor: (*name).clone(),
                expected: want.to_vec(),
                found: t.dims().to_vec(),
            });
        }
        let finite = t
            .flatten_all()?
            .to_dtype(DType::F32)?
            .to_vec1::<f32>()?
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            return Err(WeightsError::NonFinite {
                tensor: (*name).clone(),
            });
        }
    }
    if let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        return Err(WeightsError::Unexpected {
            tensor: extra.clone(),
        });
    }
    for name in names {
        data[name].set(&tensors[name].to_dtype(DType::F32)?)?;
    }
    Ok(())
}
