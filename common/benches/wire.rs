//! Wire encode/decode: header checks and the zero-copy views a receiver builds per message.

use alsac_common::wire::{
    BatchLayout, Header, MessageKind, PolicyVersion, SampledBatch, SenderId, Transition,
    ACTION_DIM, OBS_DIM,
};
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

fn wire(c: &mut Criterion) {
    let header = Header::new(MessageKind::Transitions, SenderId(1), 9, PolicyVersion(3));
    c.bench_function("header_validate", |b| {
        b.iter(|| black_box(&header).validate(MessageKind::Transitions))
    });

    let batch = vec![Transition::default(); 64];
    let mut group = c.benchmark_group("transition_batch_64");
    group.throughput(Throughput::Elements(64));
    group.bench_function("is_finite", |b| {
        b.iter(|| black_box(&batch).iter().all(Transition::is_finite))
    });
    group.finish();

    let layout = BatchLayout {
        batch_size: 256,
        history_len: 4,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    };
    let storage = vec![0u64; layout.byte_len().div_ceil(8)];
    let bytes = &bytemuck::cast_slice::<u64, u8>(&storage)[..layout.byte_len()];
    c.bench_function("sampled_batch_parse_256x5", |b| {
        b.iter(|| SampledBatch::parse(black_box(layout), black_box(bytes)).map(|s| s.weights.len()))
    });
}

criterion_group!(benches, wire);
criterion_main!(benches);
