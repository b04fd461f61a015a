//! Replay hot paths: inserting transitions and sampling batches of 256 with K = 4.

use alsac_common::config::{ReplayConfig, SamplerKind};
use alsac_common::wire::{
    ActorId, BatchLayout, EnvId, EpisodeId, SampledBatchMut, Transition, ACTION_DIM, OBS_DIM,
};
use alsac_replay::ReplayTable;
use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};

const CAPACITY: u64 = 100_000;

fn transition(i: u64) -> Transition {
    let mut t = Transition {
        actor: ActorId((i % 2) as u32),
        env: EnvId(0),
        episode: EpisodeId(i / 200),
        step: ((i / 2) % 100) as u32,
        ..Transition::default()
    };
    t.obs[0] = i as f32;
    t
}

fn table(sampler: SamplerKind) -> ReplayTable {
    let config = ReplayConfig {
        capacity: CAPACITY,
        min_size: 1,
        sampler,
        ..ReplayConfig::default()
    };
    let mut replay = ReplayTable::new(&config, 256, 1).expect("valid config");
    for i in 0..CAPACITY {
        replay.insert(&transition(i));
    }
    replay
}

fn insert(c: &mut Criterion) {
    let mut group = c.benchmark_group("insert");
    let batch: Vec<Transition> = (0..1024).map(transition).collect();
    group.throughput(Throughput::Elements(batch.len() as u64));
    for sampler in [SamplerKind::Uniform, SamplerKind::Prioritized] {
        let mut replay = table(sampler);
        group.bench_function(format!("{sampler:?}").to_lowercase(), |b| {
            b.iter(|| {
                for t in &batch {
                    replay.insert(t);
                }
            })
        });
    }
    group.finish();
}

fn sample(c: &mut Criterion) {
    let layout = BatchLayout {
        batch_size: 256,
        history_len: 4,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    };
    let mut storage = vec![0u64; layout.byte_len().div_ceil(8)];
    let mut group = c.benchmark_group("sample_256_k4");
    group.throughput(Throughput::Elements(256));
    for sampler in [SamplerKind::Uniform, SamplerKind::Prioritized] {
        let mut replay = table(sampler);
        group.bench_function(format!("{sampler:?}").to_lowercase(), |b| {
            b.iter_batched_ref(
                || (),
                |_| {
                    let bytes = &mut bytemuck::cast_slice_mut(&mut storage)[..layout.byte_len()];
                    let cols = SampledBatchMut::parse(layout, bytes).expect("layout fits");
                    replay.sample_into(cols, 0.4);
                },
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, insert, sample);
criterion_main!(benches);
