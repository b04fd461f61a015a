//! The networks: every parameter learns, and the LSTM, the attention and the squashed-Gaussian
//! log-probability match independent computations.

use std::collections::HashMap;

use alsac_common::config::{EncoderKind, NetsConfig};
use alsac_common::nets::{
    init_seeded, log_one_minus_tanh_sq, DeterministicPolicy, EntityAttention, GaussianPolicy,
    MaskedLstm, TwinQ,
};
use alsac_common::rng::Rng;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

fn small(encoder: EncoderKind) -> NetsConfig {
    NetsConfig {
        encoder,
        history_len: 3,
        embed_dim: 8,
        lstm_hidden: 8,
        hidden: vec![16, 16],
        ..NetsConfig::default()
    }
}

fn batch(b: usize, k: usize, dev: &Device) -> (Tensor, Tensor) {
    let states: Vec<f32> = (0..b * k * 30)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    // The first item starts its episode at the last step: two padded steps.
    let mut mask = vec![1.0f32; b * k];
    mask[0] = 0.0;
    mask[1] = 0.0;
    (
        Tensor::from_vec(states, (b, k, 30), dev).expect("states"),
        Tensor::from_vec(mask, (b, k), dev).expect("mask"),
    )
}

/// Standard-normal noise `[b, 3]` from a seeded generator (candle's `randn` cannot be seeded,
/// and an unseeded input makes a test fail one run in N).
fn seeded_noise(b: usize, seed: u64, dev: &Device) -> Tensor {
    let mut rng = Rng::new(seed);
    let v: Vec<f32> = (0..b * 3)
        .map(|_| {
            let u1 = rng.next_f64().max(1e-12);
            let u2 = rng.next_f64();
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect();
    Tensor::from_vec(v, (b, 3), dev).expect("noise")
}

/// `ln(1 - tanh(u)^2) = -2 ln cosh u`, in f64 without underflow at any |u|.
fn exact_log_one_minus_tanh_sq(u: f64) -> f64 {
    let a = u.abs();
    -2.0 * (a + (-2.0 * a).exp().ln_1p() - std::f64::consts::LN_2)
}

fn assert_every_parameter_gets_a_gradient(varmap: &VarMap, loss: &Tensor, what: &str) {
    let grads = loss.backward().expect("backward");
    let vars = varmap.data().lock().expect("lock");
    assert!(!vars.is_empty());
    for (name, var) in vars.iter() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient for {name}"));
        let norm = g
            .abs()
            .expect("abs")
            .sum_all()
            .expect("sum")
            .to_scalar::<f32>()
            .expect("scalar");
        assert!(norm > 0.0, "{what}: zero gradient for {name}");
    }
}

#[test]
fn every_parameter_of_every_network_receives_a_gradient() {
    let dev = Device::Cpu;
    for encoder in [EncoderKind::Mlp, EncoderKind::Lstm, EncoderKind::AttnLstm] {
        let cfg = small(encoder);
        let (states, mask) = batch(4, 3, &dev);
        let noise = seeded_noise(4, 11, &dev);

        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let policy = GaussianPolicy::new(&cfg, vb.pp("actor")).expect("policy");
        init_seeded(&varmap, 12).expect("init");
        let s = policy.sample(&states, &mask, &noise).expect("sample");
        let loss =
            (s.action.sum_all().expect("sum") + s.log_prob.sum_all().expect("sum")).expect("add");
        assert_every_parameter_gets_a_gradient(&varmap, &loss, &format!("{encoder:?} actor"));

        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let critics = TwinQ::new(&cfg, vb.pp("critic")).expect("critics");
        init_seeded(&varmap, 13).expect("init");
        let action = noise.tanh().expect("tanh");
        let q = (critics.q1.q(&states, &mask, &action).expect("q1")
            + critics.q2.q(&states, &mask, &action).expect("q2"))
        .expect("add");
        let loss = q.sqr().expect("sqr").sum_all().expect("sum");
        assert_every_parameter_gets_a_gradient(&varmap, &loss, &format!("{encoder:?} critics"));

        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let td3 = DeterministicPolicy::new(&cfg, vb.pp("actor")).expect("td3 actor");
        init_seeded(&varmap, 14).expect("init");
        let loss = td3
            .act(&states, &mask)
            .expect("act")
            .sqr()
            .expect("sqr")
            .sum_all()
            .expect("sum");
        assert_every_parameter_gets_a_gradient(&varmap, &loss, &format!("{encoder:?} TD3 actor"));
    }
}

fn set(varmap: &mut VarMap, values: HashMap<&str, (Vec<f32>, Vec<usize>)>) {
    for (name, (v, shape)) in values {
        varmap
            .set_one(
                name,
                Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor"),
            )
            .unwrap_or_else(|e| panic!("set {name}: {e}"));
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[test]
fn lstm_matches_the_equations_and_skips_padding() {
    let dev = Device::Cpu;
    let mut varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let lstm = MaskedLstm::new(1, 1, vb.pp("lstm")).expect("lstm");
    // Gates in PyTorch order i, f, g, o.
    let (wi, wh, bi, bh) = (
        [0.5f32, -0.3, 0.8, 0.2],
        [0.1f32, 0.4, -0.6, 0.3],
        [0.05f32, 0.1, -0.1, 0.0],
        [0.0f32, 0.2, 0.05, -0.1],
    );
    set(
        &mut varmap,
        HashMap::from([
            ("lstm.weight_ih_l0", (wi.to_vec(), vec![4, 1])),
            ("lstm.weight_hh_l0", (wh.to_vec(), vec![4, 1])),
            ("lstm.bias_ih_l0", (bi.to_vec(), vec![4])),
            ("lstm.bias_hh_l0", (bh.to_vec(), vec![4])),
        ]),
    );
    let xs = [0.7f32, -1.2, 0.4];
    let (mut h, mut c) = (0.0f32, 0.0f32);
    for x in xs {
        let g = |k: usize| wi[k] * x + wh[k] * h + bi[k] + bh[k];
        let (i, f, gg, o) = (sigmoid(g(0)), sigmoid(g(1)), g(2).tanh(), sigmoid(g(3)));
        c = f * c + i * gg;
        h = o * c.tanh();
    }
    let x = Tensor::from_vec(xs.to_vec(), (1, 3, 1), &dev).expect("x");
    let all = Tensor::ones((1, 3), DType::F32, &dev).expect("mask");
    let out = lstm
        .forward(&x, &all)
        .expect("forward")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("vec");
    assert!((out[0] - h).abs() < 1e-6, "{} vs {h}", out[0]);
    // Padding the first step must equal running the last two steps alone.
    let masked = Tensor::from_vec(vec![0.0f32, 1.0, 1.0], (1, 3), &dev).expect("mask");
    let padded = lstm
        .forward(&x, &masked)
        .expect("forward")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("v");
    let tail = Tensor::from_vec(xs[1..].to_vec(), (1, 2, 1), &dev).expect("x");
    let ones = Tensor::ones((1, 2), DType::F32, &dev).expect("mask");
    let short = lstm
        .forward(&tail, &ones)
        .expect("forward")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("v");
    assert!((padded[0] - short[0]).abs() < 1e-6);
}

#[test]
fn attention_matches_a_hand_computation() {
    let dev = Device::Cpu;
    let mut varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let att = EntityAttention::new(2, vb.pp("att")).expect("attention");
    // Embedding picks (x, y) of each token's position through two identity-like layers
    // (inputs are positive, so the ReLUs pass them); Q = K = V = identity.
    let pick = vec![
        1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0,
    ];
    let eye = vec![1.0f32, 0.0, 0.0, 1.0];
    let zero2 = vec![0.0f32; 2];
    // Each slot's learned embedding is added to its token's.
    let entity: [[f32; 2]; 5] = [
        [0.05, 0.0],
        [0.0, 0.1],
        [-0.1, 0.2],
        [0.3, -0.2],
        [0.0, 0.0],
    ];
    // The pool as a mean over the 5 tokens: [I/5 I/5 I/5 I/5 I/5].
    let mean_pool: Vec<f32> = (0..2)
        .flat_map(|row| (0..10).map(move |col| if col % 2 == row { 0.2 } else { 0.0 }))
        .collect();
    set(
        &mut varmap,
        HashMap::from([
            ("att.embed.0.weight", (pick, vec![2, 6])),
            ("att.embed.0.bias", (zero2.clone(), vec![2])),
            ("att.embed.1.weight", (eye.clone(), vec![2, 2])),
            ("att.embed.1.bias", (zero2.clone(), vec![2])),
            ("att.q.weight", (eye.clone(), vec![2, 2])),
            ("att.q.bias", (zero2.clone(), vec![2])),
            ("att.k.weight", (eye.clone(), vec![2, 2])),
            ("att.k.bias", (zero2.clone(), vec![2])),
            ("att.v.weight", (eye, vec![2, 2])),
            ("att.v.bias", (zero2, vec![2])),
            (
                "att.entity",
                (entity.iter().flatten().copied().collect(), vec![5, 2]),
            ),
            ("att.pool.weight", (mean_pool, vec![2, 10])),
            ("att.pool.bias", (vec![0.0; 2], vec![2])),
        ]),
    );
    let raw: [[f32; 2]; 5] = [[0.1, 0.2], [0.5, 0.1], [0.3, 0.9], [0.7, 0.7], [0.2, 0.4]];
    let mut state = vec![0.0f32; 30];
    for (t, p) in raw.iter().enumerate() {
        state[6 * t] = p[0];
        state[6 * t + 1] = p[1];
    }
    let tokens: [[f32; 2]; 5] =
        std::array::from_fn(|t| [raw[t][0] + entity[t][0], raw[t][1] + entity[t][1]]);
    // By hand: alpha_ij = softmax_j(e_i . e_j / sqrt 2), H = mean_i (sum_j alpha_ij e_j + e_i).
    let mut expected = [0.0f32; 2];
    for ei in tokens {
        let scores: Vec<f32> = tokens
            .iter()
            .map(|ej| (ei[0] * ej[0] + ei[1] * ej[1]) / 2f32.sqrt())
            .collect();
        let z: f32 = scores.iter().map(|s| s.exp()).sum();
        expected[0] += ei[0] / 5.0;
        expected[1] += ei[1] / 5.0;
        for (ej, s) in tokens.iter().zip(&scores) {
            let a = s.exp() / z;
            expected[0] += a * ej[0] / 5.0;
            expected[1] += a * ej[1] / 5.0;
        }
    }
    let x = Tensor::from_vec(state, (1, 30), &dev).expect("x");
    let out = att
        .forward(&x)
        .expect("forward")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("vec");
    assert!(
        (out[0] - expected[0]).abs() < 1e-6 && (out[1] - expected[1]).abs() < 1e-6,
        "{out:?} vs {expected:?}"
    );
}

#[test]
fn squashed_gaussian_log_prob_matches_the_density_of_tanh_of_a_gaussian() {
    let dev = Device::Cpu;
    // log(1 - tanh(u)^2) is stable where a naive form overflows.
    let u = Tensor::from_vec(vec![-30.0f32, -3.0, 0.0, 0.5, 3.0, 30.0], 6, &dev).expect("u");
    let got = log_one_minus_tanh_sq(&u)
        .expect("log")
        .to_vec1::<f32>()
        .expect("vec");
    for (x, g) in [-30.0f64, -3.0, 0.0, 0.5, 3.0, 30.0].iter().zip(&got) {
        let exact = exact_log_one_minus_tanh_sq(*x);
        assert!((*g as f64 - exact).abs() < 1e-4, "u = {x}: {g} vs {exact}");
        assert!(g.is_finite());
    }

    // A policy's log-prob against the change-of-variables density, per action dimension.
    let cfg = small(EncoderKind::Mlp);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let policy = GaussianPolicy::new(&cfg, vb).expect("policy");
    init_seeded(&varmap, 3).expect("init");
    let (states, mask) = batch(4, 3, &dev);
    // Large noise too, so that some u lie where tanh saturates and a naive oracle underflows.
    let noise = (seeded_noise(4, 4, &dev) * 6.0).expect("scale");
    let s = policy.sample(&states, &mask, &noise).expect("sample");
    let (mean, log_std) = policy.distribution(&states, &mask).expect("dist");
    let (m, ls, n) = (
        mean.to_vec2::<f32>().expect("m"),
        log_std.to_vec2::<f32>().expect("ls"),
        noise.to_vec2::<f32>().expect("noise"),
    );
    let a = s.action.to_vec2::<f32>().expect("a");
    let lp = s.log_prob.to_vec1::<f32>().expect("lp");
    for i in 0..4 {
        // In f64, from the pre-squash sample: the Gaussian density of u minus the log of the
        // squash's derivative, d tanh(u) / du = 1 - tanh(u)^2.
        let mut expected = 0.0f64;
        for d in 0..3 {
            let (mu, sd) = (m[i][d] as f64, (ls[i][d] as f64).exp());
            let u = mu + sd * n[i][d] as f64;
            assert!(
                (u.tanh() - a[i][d] as f64).abs() < 1e-5,
                "the action is tanh(u)"
            );
            let gauss =
                -0.5 * ((u - mu) / sd).powi(2) - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
            expected += gauss - exact_log_one_minus_tanh_sq(u);
        }
        let tolerance = 1e-3 * expected.abs().max(1.0);
        assert!(
            (lp[i] as f64 - expected).abs() < tolerance,
            "{} vs {expected}",
            lp[i]
        );
    }
}

#[test]
fn the_initial_policy_explores_with_a_std_between_0_3_and_3() {
    // SPEC section 3: a tanh rescale of [-20, 2] started at std 1e-4, a deterministic policy
    // that could not explore. With the default clamp of [-5, 2], a fresh head's log-std is near 0.
    let dev = Device::Cpu;
    for encoder in [EncoderKind::Mlp, EncoderKind::Lstm, EncoderKind::AttnLstm] {
        let cfg = NetsConfig {
            encoder,
            ..NetsConfig::default()
        };
        for seed in 0..3 {
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
            let policy = GaussianPolicy::new(&cfg, vb).expect("policy");
            init_seeded(&varmap, seed).expect("init");
            // States like the task's: positions within a metre, velocities within 1 m/s.
            let mut rng = Rng::new(100 + seed);
            let (b, k) = (64, cfg.history_len as usize);
            let states: Vec<f32> = (0..b * k * 30)
                .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
                .collect();
            let states = Tensor::from_vec(states, (b, k, 30), &dev).expect("states");
            let mask = Tensor::ones((b, k), DType::F32, &dev).expect("mask");
            let (_, log_std) = policy.distribution(&states, &mask).expect("dist");
            for row in log_std.to_vec2::<f32>().expect("ls") {
                for ls in row {
                    let std = ls.exp();
                    assert!(
                        (0.3..=3.0).contains(&std),
                        "{encoder:?} seed {seed}: initial std {std}"
                    );
                }
            }
        }
    }
}

mod adam {
    use alsac_common::nets::adam::Adam;
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{Init, VarMap};

    fn quadratic(varmap: &VarMap) -> Tensor {
        let vars = varmap.all_vars();
        let x = vars[0].as_tensor();
        let target = Tensor::new(&[3.0f32, -2.0], &Device::Cpu).expect("target");
        (x - target)
            .expect("sub")
            .sqr()
            .expect("sqr")
            .sum_all()
            .expect("sum")
    }

    fn problem() -> VarMap {
        let varmap = VarMap::new();
        varmap
            .get(2, "x", Init::Const(0.0), DType::F32, &Device::Cpu)
            .expect("var");
        varmap
    }

    #[test]
    fn the_first_step_is_the_formula_and_it_converges() {
        let varmap = problem();
        let mut adam = Adam::new(&varmap, 0.1).expect("adam");
        adam.step(&quadratic(&varmap).backward().expect("grads"))
            .expect("step");
        // Step 1: m_hat = g, v_hat = g^2, so the update is lr * g / (|g| + eps) = 0.1 sign(g).
        let x = varmap.all_vars()[0]
            .as_tensor()
            .to_vec1::<f32>()
            .expect("x");
        assert!(
            (x[0] - 0.1).abs() < 1e-6 && (x[1] + 0.1).abs() < 1e-6,
            "{x:?}"
        );
        for _ in 0..500 {
            adam.step(&quadratic(&varmap).backward().expect("grads"))
                .expect("step");
        }
        let loss = quadratic(&varmap).to_scalar::<f32>().expect("loss");
        assert!(loss < 1e-3, "loss {loss}");
        assert_eq!(adam.steps(), 501);
    }

    #[test]
    fn a_restored_state_continues_bit_for_bit() {
        // Uninterrupted: 20 steps.
        let a = problem();
        let mut adam_a = Adam::new(&a, 0.05).expect("adam");
        for _ in 0..20 {
            adam_a
                .step(&quadratic(&a).backward().expect("g"))
                .expect("step");
        }
        // Interrupted after 7: weights and state through safetensors bytes, then 13 more.
        let b = problem();
        let mut adam_b = Adam::new(&b, 0.05).expect("adam");
        for _ in 0..7 {
            adam_b
                .step(&quadratic(&b).backward().expect("g"))
                .expect("step");
        }
        let mut saved = adam_b.state().expect("state");
        saved.insert("x".into(), b.all_vars()[0].as_tensor().clone());
        let bytes = safetensors::serialize(&saved, None).expect("serialize");
        let loaded = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).expect("load");
        let c = problem();
        c.all_vars()[0].set(&loaded["x"]).expect("restore x");
        let mut adam_c = Adam::new(&c, 0.05).expect("adam");
        adam_c.load_state(&loaded).expect("restore adam");
        assert_eq!(adam_c.steps(), 7);
        for _ in 0..13 {
            adam_c
                .step(&quadratic(&c).backward().expect("g"))
                .expect("step");
        }
        let xa = a.all_vars()[0].as_tensor().to_vec1::<f32>().expect("a");
        let xc = c.all_vars()[0].as_tensor().to_vec1::<f32>().expect("c");
        assert_eq!(
            xa.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            xc.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_state_of_another_shape_is_refused_naming_the_tensor_and_both_shapes() {
        let varmap = problem();
        let adam = Adam::new(&varmap, 0.1).expect("adam");
        let mut state = adam.state().expect("state");
        state.insert(
            "adam.m.x".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).expect("t"),
        );
        let mut other = Adam::new(&varmap, 0.1).expect("adam");
        let err = other.load_state(&state).expect_err("wrong shape");
        let msg = err.to_string();
        assert!(
            msg.contains("adam.m.x") && msg.contains("[3]") && msg.contains("[2]"),
            "{msg}"
        );
    }
}
