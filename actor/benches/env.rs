//! Env step: one env, a VecEnv of 8, and the split of a step into physics, IK and distances;
//! and what the transitions ledger adds to each published batch (its two `pwrite`s).

use std::path::Path;

use alsac_actor::sim::{PandaEnv, RobotModel, VecEnv};
use alsac_common::config::TaskConfig;
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn panda() -> RobotModel {
    RobotModel::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf"))
        .expect("the shipped Panda loads")
}

fn env_step(c: &mut Criterion) {
    let cfg = TaskConfig::default();
    let model = panda();
    let mut group = c.benchmark_group("env_step");
    group.throughput(Throughput::Elements(1));
    let mut env = PandaEnv::new(&cfg, &model, 1, ActorId(0), EnvId(0)).expect("env");
    let mut obs = [0.0; OBS_DIM];
    env.reset(&mut obs);
    let mut rng = Rng::new(3);
    group.bench_function("single", |b| {
        b.iter(|| {
            let a = [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0);
            if env.step(a, &mut obs).expect("steps").done() {
                env.reset(&mut obs);
            }
        })
    });
    group.throughput(Throughput::Elements(8));
    let mut venv = VecEnv::new(&cfg, &model, 8, 1, ActorId(0)).expect("vec env");
    let mut actions = vec![0.0f32; 8 * 3];
    group.bench_function("vec_env_8", |b| {
        b.iter(|| {
            for a in actions.iter_mut() {
                *a = rng.next_f64() as f32 * 2.0 - 1.0;
            }
            venv.step(&actions).expect("steps");
        })
    });
    group.finish();

    // The parts of one step.
    let mut group = c.benchmark_group("env_step_parts");
    let mut env = PandaEnv::new(&cfg, &model, 1, ActorId(0), EnvId(0)).expect("env");
    env.reset(&mut obs);
    group.bench_function("physics_10_substeps", |b| {
        b.iter(|| {
            for _ in 0..cfg.substeps {
                env.arm_mut().step();
            }
        })
    });
    // A typical step's IK: the goal 5 cm along each axis from where the hand is.
    let mut target = env.arm().tcp_pose();
    target.translation += rapier3d::glamx::Vec3::new(0.05, 0.05, -0.05);
    let mut q = vec![0.0f32; 7];
    group.bench_function("inverse_kinematics", |b| {
        b.iter(|| env.arm_mut().inverse_kinematics(&target, &mut q))
    });
    group.bench_function("obstacle_distances", |b| {
        b.iter(|| {
            env.arm_mut().refresh_shapes();
            env.obstacle_distance()
        })
    });
    group.finish();
}

/// The ledger's cost per published batch: `sending` then `sent`, as the actor does.
fn ledger(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("alsac-ledger-bench-{}", std::process::id()));
    let mut l = alsac_actor::ledger::Ledger::open(&dir.join("actor-0.bin")).expect("ledger");
    c.bench_function("ledger_batch", |b| {
        b.iter(|| {
            l.sending(64).expect("sending");
            l.sent(64).expect("sent");
        })
    });
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, env_step, ledger);
criterion_main!(benches);
