//! The fused engine's hot kernels at the paper's sizes (batch 256, K = 4, width 256), and the
//! whole update: `cargo bench -p alsac-learner --bench kernels`.

use alsac_common::config::{EncoderKind, LearnerConfig, NetsConfig, RunConfig};
use alsac_common::nets::candle::{DType, Device};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::GaussianPolicy;
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::algorithm::{Algorithm, TrainBatch};
use alsac_learner::fused::kernels::bf16::{self, Backend};
use alsac_learner::fused::kernels::{
    mm, Attention, AttentionTape, Lstm, LstmInput, LstmTape, Threads, TOKENS,
};
use alsac_learner::fused::layout::Layout;
use alsac_learner::fused::FusedSac;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.next_f64() as f32 - 0.5).collect()
}

fn products(c: &mut Criterion) {
    let mut g = c.benchmark_group("mm");
    // The attention's token layers: 1024 states x 5 tokens, 256 -> 256.
    let (m, n, k) = (1024 * TOKENS, 256, 256);
    let (x, w) = (random(m * k, 1), random(n * k, 2));
    let dy = random(m * n, 3);
    let mut y = vec![0.0f32; m * n];
    let mut dw = vec![0.0f32; n * k];
    // Each product in fp32 (`gemm`) and in bf16 with fp32 sums on each bf16 kernel this CPU
    // runs (AMX tiles, AVX512-BF16).
    let mut precisions = vec![("", Threads::ONE)];
    for (name, backend) in [("amx_", Backend::Amx), ("avx512bf16_", Backend::Avx512)] {
        if bf16::runs(backend) {
            let th = Threads {
                count: 1,
                bf16: Some(backend),
            };
            precisions.push((name, th));
        }
    }
    // One LSTM step: 256 rows, 256 -> 1024.
    let (h_prev, w_hh) = (random(256 * 256, 4), random(1024 * 256, 5));
    let mut gates = vec![0.0f32; 256 * 1024];
    for (p, th) in precisions {
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        g.bench_function(format!("{p}forward_x_wt_5120x256x256"), |b| {
            b.iter(|| mm(m, n, k, &x, false, &w, true, &mut y, false, th))
        });
        g.bench_function(format!("{p}weight_grad_dyt_x_256x256x5120"), |b| {
            b.iter(|| mm(n, k, m, &dy, true, &x, false, &mut dw, true, th))
        });
        g.bench_function(format!("{p}input_grad_dy_w_5120x256x256"), |b| {
            b.iter(|| mm(m, k, n, &dy, false, &w, false, &mut y, false, th))
        });
        g.throughput(Throughput::Elements((2 * 256 * 1024 * 256) as u64));
        g.bench_function(format!("{p}lstm_step_256x1024x256"), |b| {
            b.iter(|| {
                mm(
                    256, 1024, 256, &h_prev, false, &w_hh, true, &mut gates, true, th,
                )
            })
        });
    }
    g.finish();
}

fn paper_nets(encoder: EncoderKind) -> NetsConfig {
    NetsConfig {
        encoder,
        ..RunConfig::default().nets
    }
}

fn layers(c: &mut Criterion) {
    let nets = paper_nets(EncoderKind::AttnLstm);
    let varmap = VarMap::new();
    let _policy = GaussianPolicy::new(
        &nets,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )
    .expect("policy");
    alsac_common::nets::init_seeded(&varmap, 1).expect("init");
    let layout = Layout::of(&varmap).expect("layout");
    let p = layout.pull(&varmap).expect("params");
    let mut grads = vec![0.0f32; p.len()];
    let att = Attention::new(&layout, "encoder.attention").expect("attention");
    let lstm = Lstm::new(&layout, "encoder.lstm").expect("lstm");
    let (b, k) = (256usize, 4usize);
    let n = b * k;
    let states = random(n * OBS_DIM, 7);
    let mask = vec![1.0f32; n];
    let mut g = c.benchmark_group("layers");
    g.sample_size(20);
    let mut tape = AttentionTape::default();
    g.throughput(Throughput::Elements(att.flops(n) as u64));
    g.bench_function("attention_forward_1024_states", |bch| {
        bch.iter(|| att.forward(&p, &states, n, &mut tape, Threads::ONE))
    });
    let dout = random(n * att.dim, 8);
    // The backward pass reads the forward's tape (a filtered run skips the bench above).
    att.forward(&p, &states, n, &mut tape, Threads::ONE);
    g.bench_function("attention_backward_1024_states", |bch| {
        bch.iter(|| att.backward(&p, &mut grads, &states, n, &dout, &mut tape, Threads::ONE))
    });
    let mut input = LstmInput::default();
    lstm.project(&p, &tape.out, n, &mut input, Threads::ONE);
    let mut lt = LstmTape::default();
    g.throughput(Throughput::Elements(lstm.flops(b, k) as u64));
    g.bench_function("lstm_window_forward_256x4", |bch| {
        bch.iter(|| lstm.forward(&p, &input, 0, k, b, &mask, &mut lt, Threads::ONE))
    });
    let dh = random(b * lstm.hidden, 9);
    lstm.forward(&p, &input, 0, k, b, &mask, &mut lt, Threads::ONE);
    let mut dx = vec![0.0f32; n * lstm.inp];
    g.bench_function("lstm_window_backward_256x4", |bch| {
        bch.iter(|| {
            lstm.backward(
                &p,
                &mut grads,
                &tape.out,
                0,
                &mask,
                &dh,
                Some(&mut dx),
                &mut lt,
                Threads::ONE,
            )
        })
    });
    g.finish();
}

fn updates(c: &mut Criterion) {
    let mut g = c.benchmark_group("sac_update");
    g.sample_size(10);
    for (name, encoder) in [
        ("mlp", EncoderKind::Mlp),
        ("lstm", EncoderKind::Lstm),
        ("attn-lstm", EncoderKind::AttnLstm),
    ] {
        let nets = paper_nets(encoder);
        let learner = LearnerConfig::default();
        let mut sac = FusedSac::new(&learner, &nets, 1).expect("sac");
        let (b, k) = (256usize, 4usize);
        let states = random(b * (k + 1) * OBS_DIM, 1);
        let mask = vec![1.0f32; b * (k + 1)];
        let actions = random(b * 3, 2);
        let rewards = random(b, 3);
        let zeros = vec![0.0f32; b];
        let ones = vec![1.0f32; b];
        let batch = TrainBatch {
            batch_size: b,
            history_len: k,
            states: &states,
            mask: &mask,
            actions: &actions,
            rewards: &rewards,
            terminals: &zeros,
            weights: &ones,
            cost: None,
        };
        g.throughput(Throughput::Elements(sac.flops().total() as u64));
        g.bench_function(name, |bch| bch.iter(|| sac.update(&batch).expect("update")));
    }
    g.finish();
}

criterion_group!(benches, products, layers, updates);
criterion_main!(benches);
