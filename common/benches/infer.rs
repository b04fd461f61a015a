//! The actor's policy: one exploratory action batch of SAC's actor on candle (`ActingPolicy`)
//! and on the hand-written forward pass (`nets::infer::FastActor`), at the paper's sizes, for
//! an eval's batch (1) and an actor's (4 envs). Each iteration slides every window by one new
//! state, as an actor's step does, so the fast actor's memo is measured as it is used.
//!
//!   cargo bench -p alsac-common --features nets --bench infer

use alsac_common::config::{AlgorithmKind, EncoderKind, NetsConfig};
use alsac_common::nets::infer::FastActor;
use alsac_common::nets::{init_seeded, ActingPolicy};
use alsac_common::rng::Rng;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use criterion::{black_box, criterion_group, criterion_main, Criterion};

const OBS: usize = 30;

/// Windows of `batch` envs, all real states, and a generator of new states.
struct Stream {
    k: usize,
    window: Vec<f32>,
    mask: Vec<f32>,
    rng: Rng,
}

impl Stream {
    fn new(batch: usize, k: usize) -> Self {
        let mut rng = Rng::new(2);
        let window = (0..batch * k * OBS)
            .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            .collect();
        Self {
            k,
            window,
            mask: vec![1.0; batch * k],
            rng,
        }
    }

    fn slide(&mut self) {
        let k = self.k;
        for w in self.window.chunks_exact_mut(k * OBS) {
            w.copy_within(OBS.., 0);
            for v in &mut w[(k - 1) * OBS..] {
                *v = self.rng.next_f64() as f32 * 2.0 - 1.0;
            }
        }
    }
}

fn infer(c: &mut Criterion) {
    // Actors run candle on one thread (the launcher sets it).
    std::env::set_var("RAYON_NUM_THREADS", "1");
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    let dev = Device::Cpu;
    for (name, encoder) in [
        ("mlp", EncoderKind::Mlp),
        ("lstm", EncoderKind::Lstm),
        ("attn-lstm", EncoderKind::AttnLstm),
    ] {
        let cfg = NetsConfig {
            encoder,
            ..NetsConfig::default()
        };
        let k = cfg.history_len as usize;
        let varmap = VarMap::new();
        let policy = ActingPolicy::new(AlgorithmKind::Sac, 0.0, &cfg, &varmap).expect("policy");
        init_seeded(&varmap, 1).expect("init");
        let mut group = c.benchmark_group(format!("actor_policy/{name}"));
        for batch in [1usize, 4] {
            let noise = vec![0.3f32; batch * 3];
            let mut out = vec![0.0f32; batch * 3];
            let mut s = Stream::new(batch, k);
            group.bench_function(format!("candle/b{batch}"), |b| {
                b.iter(|| {
                    s.slide();
                    let states = Tensor::from_slice(&s.window, (batch, k, OBS), &dev).expect("s");
                    let mask = Tensor::from_slice(&s.mask, (batch, k), &dev).expect("m");
                    let z = Tensor::from_slice(&noise, (batch, 3), &dev).expect("z");
                    let a = policy.explore(&states, &mask, &z).expect("explore");
                    black_box(a.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("a"))
                })
            });
            let mut fast = FastActor::new(&cfg, batch, &varmap).expect("fast");
            group.bench_function(format!("fast/b{batch}"), |b| {
                b.iter(|| {
                    s.slide();
                    fast.explore(&s.window, &s.mask, &noise, &mut out)
                        .expect("explore");
                    black_box(out[0])
                })
            });
        }
        group.finish();
    }
}

criterion_group!(benches, infer);
criterion_main!(benches);
