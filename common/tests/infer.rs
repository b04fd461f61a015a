//! `nets::infer::FastActor` against candle's `GaussianPolicy`, the reference: the same actions
//! on every encoder over sliding windows with episode restarts, a memo that changes no action beyond rounding,
//! new weights that clear it, and bad input refused with the name of what is wrong.

use alsac_common::config::{EncoderKind, NetsConfig};
use alsac_common::nets::infer::{FastActor, InferError};
use alsac_common::nets::{init_seeded, DeterministicPolicy, GaussianPolicy, WeightsError};
use alsac_common::rng::Rng;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

const OBS: usize = 30;

fn config(encoder: EncoderKind, k: u32, d: u32, hidden: Vec<u32>) -> NetsConfig {
    NetsConfig {
        encoder,
        history_len: k,
        embed_dim: d,
        lstm_hidden: d,
        hidden,
        ..NetsConfig::default()
    }
}

fn policy(cfg: &NetsConfig, seed: u64) -> (VarMap, GaussianPolicy) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let p = GaussianPolicy::new(cfg, vb).expect("policy");
    init_seeded(&varmap, seed).expect("init");
    (varmap, p)
}

/// The actor's windows (`actor::process::Windows`): oldest first, zero padding masked.
struct Windows {
    k: usize,
    window: Vec<f32>,
    mask: Vec<f32>,
}

impl Windows {
    fn restart(&mut self, i: usize, obs: &[f32]) {
        let k = self.k;
        self.window[i * k * OBS..(i + 1) * k * OBS].fill(0.0);
        self.window[(i * k + k - 1) * OBS..(i * k + k) * OBS].copy_from_slice(obs);
        self.mask[i * k..(i + 1) * k].fill(0.0);
        self.mask[i * k + k - 1] = 1.0;
    }

    fn push(&mut self, i: usize, obs: &[f32]) {
        let k = self.k;
        let w = &mut self.window[i * k * OBS..(i + 1) * k * OBS];
        w.copy_within(OBS.., 0);
        w[(k - 1) * OBS..].copy_from_slice(obs);
        let m = &mut self.mask[i * k..(i + 1) * k];
        m.copy_within(1.., 0);
        m[k - 1] = 1.0;
    }
}

fn obs(rng: &mut Rng) -> Vec<f32> {
    (0..OBS)
        .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32)
        .collect()
}

fn noise(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let u1 = rng.next_f64().max(1e-12);
            let u2 = rng.next_f64();
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect()
}

fn candle_actions(
    p: &GaussianPolicy,
    w: &Windows,
    e: usize,
    noise: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let dev = Device::Cpu;
    let states = Tensor::from_slice(&w.window, (e, w.k, OBS), &dev).expect("states");
    let mask = Tensor::from_slice(&w.mask, (e, w.k), &dev).expect("mask");
    let n = Tensor::from_slice(noise, (e, 3), &dev).expect("noise");
    let explore = p.sample(&states, &mask, &n).expect("sample").action;
    let act = p.act(&states, &mask).expect("act");
    (
        explore
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("explore"),
        act.flatten_all().and_then(|t| t.to_vec1()).expect("act"),
    )
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Steps `e` envs for `steps` windows (env 1 restarts its episode at step 5 and env 0 at 9),
/// comparing the fast actor with candle at each; returns the largest difference and the
/// largest action, so that a test can see the actions are not all near zero.
fn compare(cfg: &NetsConfig, e: usize, steps: usize, tol: f32) -> (f32, f32) {
    let (varmap, p) = policy(cfg, 7);
    let mut fast = FastActor::new(cfg, e, &varmap).expect("fast actor");
    let k = cfg.history_len as usize;
    let mut w = Windows {
        k,
        window: vec![0.0; e * k * OBS],
        mask: vec![0.0; e * k],
    };
    let mut rng = Rng::new(11);
    for i in 0..e {
        w.restart(i, &obs(&mut rng));
    }
    let (mut worst, mut biggest) = (0.0f32, 0.0f32);
    let mut out = vec![0.0f32; e * 3];
    for step in 0..steps {
        let z = noise(&mut rng, e * 3);
        let (explore, act) = candle_actions(&p, &w, e, &z);
        fast.explore(&w.window, &w.mask, &z, &mut out)
            .expect("explore");
        let d = max_diff(&out, &explore);
        fast.act(&w.window, &w.mask, &mut out).expect("act");
        let d = d.max(max_diff(&out, &act));
        assert!(
            d <= tol,
            "{:?}, step {step}: fast and candle differ by {d} (tolerance {tol})",
            cfg.encoder
        );
        worst = worst.max(d);
        biggest = explore.iter().fold(biggest, |m, a| m.max(a.abs()));
        for i in 0..e {
            let o = obs(&mut rng);
            if (i == 1 && step == 5) || (i == 0 && step == 9) {
                w.restart(i, &o);
            } else {
                w.push(i, &o);
            }
        }
    }
    (worst, biggest)
}

#[test]
fn the_fast_actor_acts_as_the_candle_policy_on_every_encoder() {
    for encoder in [EncoderKind::Mlp, EncoderKind::Lstm, EncoderKind::AttnLstm] {
        let cfg = config(encoder, 3, 8, vec![16, 12, 16]);
        let (_, biggest) = compare(&cfg, 3, 14, 2e-6);
        assert!(
            biggest > 0.05,
            "{encoder:?}: actions all near 0 ({biggest})"
        );
    }
}

#[test]
fn the_fast_actor_acts_as_the_candle_policy_at_the_papers_sizes() {
    // AL-SAC's actor: attention 256 over 5 tokens, LSTM 256, K = 4, trunk 512x256; 4 envs.
    let cfg = config(EncoderKind::AttnLstm, 4, 256, vec![512, 256]);
    let (_, biggest) = compare(&cfg, 4, 8, 2e-5);
    assert!(biggest > 0.01, "actions all near 0 ({biggest})");
}

#[test]
fn the_memo_changes_no_action_and_new_weights_clear_it() {
    let cfg = config(EncoderKind::AttnLstm, 3, 8, vec![16, 16]);
    let (varmap, p) = policy(&cfg, 3);
    let e = 2;
    let mut fast = FastActor::new(&cfg, e, &varmap).expect("fast actor");
    let mut w = Windows {
        k: 3,
        window: vec![0.0; e * 3 * OBS],
        mask: vec![0.0; e * 3],
    };
    let mut rng = Rng::new(5);
    for i in 0..e {
        w.restart(i, &obs(&mut rng));
    }
    let (mut warm, mut cold) = (vec![0.0f32; e * 3], vec![0.0f32; e * 3]);
    for step in 0..6 {
        fast.act(&w.window, &w.mask, &mut warm).expect("warm");
        // A fresh actor has no memo: every state is encoded anew.
        let mut fresh = FastActor::new(&cfg, e, &varmap).expect("fresh");
        fresh.act(&w.window, &w.mask, &mut cold).expect("cold");
        // gemm may round a row differently in a batch of another size: the last bit only.
        let d = max_diff(&warm, &cold);
        assert!(
            d <= 1e-6,
            "the memoised actions differ from a fresh actor's by {d}"
        );
        // After the first window, only each env's newest state is encoded.
        let want = 2 + 2 * step as u64;
        assert_eq!(
            fast.states_encoded(),
            want,
            "step {step}: the memo was not used"
        );
        for i in 0..e {
            w.push(i, &obs(&mut rng));
        }
    }
    // New weights, the same window: the old encodings must not be reused.
    init_seeded(&varmap, 99).expect("new weights");
    fast.load(&cfg, &varmap).expect("load");
    fast.act(&w.window, &w.mask, &mut warm).expect("after load");
    let (_, act) = candle_actions(&p, &w, e, &[0.0; 6]);
    assert!(
        max_diff(&warm, &act) <= 2e-6,
        "stale encodings after new weights: {warm:?} vs {act:?}"
    );
    let mut before = vec![0.0f32; e * 3];
    let (old, _) = policy(&cfg, 3);
    FastActor::new(&cfg, e, &old)
        .expect("old")
        .act(&w.window, &w.mask, &mut before)
        .expect("old act");
    assert!(
        max_diff(&warm, &before) > 1e-3,
        "new weights gave the old actions"
    );
}

#[test]
fn bad_input_is_refused_naming_what_is_wrong() {
    let cfg = config(EncoderKind::Lstm, 3, 8, vec![16]);
    let (varmap, _) = policy(&cfg, 1);
    let mut fast = FastActor::new(&cfg, 2, &varmap).expect("fast actor");
    let mut out = vec![0.0f32; 6];
    let err = fast
        .act(&[0.0; 2 * 3 * OBS - 1], &[1.0; 6], &mut out)
        .expect_err("short window");
    assert!(
        matches!(
            err,
            InferError::Input {
                what: "window",
                found: 179,
                expected: 180,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("2 envs, window 3"), "{err}");
    let err = fast
        .explore(&[0.0; 180], &[1.0; 6], &[0.0; 5], &mut out)
        .expect_err("short noise");
    assert!(
        matches!(err, InferError::Input { what: "noise", .. }),
        "{err}"
    );

    // Weights of another width.
    let wide = config(EncoderKind::Lstm, 3, 16, vec![16]);
    let err = FastActor::new(&cfg, 2, &policy(&wide, 1).0).expect_err("other width");
    assert!(
        matches!(&err, InferError::Weights(WeightsError::Shape { tensor, .. }) if tensor == "encoder.embed.weight"),
        "{err}"
    );
    // TD3's actor has no Gaussian heads.
    let td3 = VarMap::new();
    DeterministicPolicy::new(
        &cfg,
        VarBuilder::from_varmap(&td3, DType::F32, &Device::Cpu),
    )
    .expect("td3");
    let err = FastActor::new(&cfg, 2, &td3).expect_err("td3 weights");
    assert!(
        matches!(&err, InferError::Weights(WeightsError::Missing { tensor }) if tensor == "mean.weight"),
        "{err}"
    );
    // Zero envs.
    let err = FastActor::new(&cfg, 0, &varmap).expect_err("no envs");
    assert!(matches!(err, InferError::Config(_)), "{err}");
}
