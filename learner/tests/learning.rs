//! Learning is tested by learning: SAC with each encoder (mlp, lstm, attn-lstm) and TD3 on a
//! small continuous-control task that a random or broken learner cannot solve, in a fixed
//! number of updates from a fixed seed.

use alsac_common::config::{AlgorithmKind, EncoderKind, LearnerConfig, NetsConfig};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::algorithm::{Algorithm, TrainBatch};
use alsac_learner::build;

mod common;
use common::{evaluate, window, PointToGoal};

fn action_of(
    algo: &mut dyn Algorithm,
    history: &[[f32; OBS_DIM]],
    k: usize,
    explore: bool,
) -> [f32; 3] {
    let (mut s, mut m) = (vec![0.0; k * OBS_DIM], vec![0.0; k]);
    window(history, k, &mut s, &mut m);
    let dev = Device::Cpu;
    let s = Tensor::from_vec(s, (1, k, OBS_DIM), &dev).expect("s");
    let m = Tensor::from_vec(m, (1, k), &dev).expect("m");
    let a = if explore {
        algo.explore(&s, &m)
    } else {
        algo.act(&s, &m)
    }
    .expect("action")
    .flatten_all()
    .expect("flat")
    .to_vec1::<f32>()
    .expect("vec");
    [a[0], a[1], a[2]]
}

/// Trains from `seed` for `steps` env steps (one update per step after 500 random ones) and
/// returns (random policy's return, learned deterministic policy's return).
fn train_and_evaluate(
    learner: LearnerConfig,
    nets: NetsConfig,
    seed: u64,
    steps: usize,
) -> (f32, f32) {
    let k = nets.history_len as usize;
    let b = learner.batch_size as usize;
    let mut algo = build(&learner, &nets, seed).expect("build");
    let mut random = Rng::new(4);
    let random_return = evaluate(
        |_| [0, 1, 2].map(|_| random.next_f64() as f32 * 2.0 - 1.0),
        20,
    );

    // A plain replay buffer of windows of K + 1 states with their masks.
    let width = (k + 1) * OBS_DIM;
    let (mut w_states, mut w_mask, mut w_actions, mut w_rewards) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut env = PointToGoal::new(5);
    let mut rng = Rng::new(3);
    let mut history = vec![env.reset()];
    let (mut states, mut mask) = (vec![0.0f32; b * width], vec![0.0f32; b * (k + 1)]);
    let (mut actions, mut rewards) = (vec![0.0f32; b * 3], vec![0.0f32; b]);
    let (terminals, weights) = (vec![0.0f32; b], vec![1.0f32; b]);
    let (mut ws, mut wm) = (vec![0.0; width], vec![0.0; k + 1]);
    for t in 0..steps {
        let a = if t < 500 {
            [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        } else {
            action_of(algo.as_mut(), &history, k, true)
        };
        let (next, r, done) = env.step(a);
        history.push(next);
        window(&history, k + 1, &mut ws, &mut wm);
        w_states.extend_from_slice(&ws);
        w_mask.extend_from_slice(&wm);
        w_actions.extend_from_slice(&a);
        w_rewards.push(r);
        if done {
            history = vec![env.reset()];
        }
        if t >= 500 {
            for i in 0..b {
                let j = rng.below(w_rewards.len() as u64) as usize;
                states[i * width..(i + 1) * width]
                    .copy_from_slice(&w_states[j * width..(j + 1) * width]);
                mask[i * (k + 1)..(i + 1) * (k + 1)]
                    .copy_from_slice(&w_mask[j * (k + 1)..(j + 1) * (k + 1)]);
                actions[i * 3..i * 3 + 3].copy_from_slice(&w_actions[j * 3..j * 3 + 3]);
                rewards[i] = w_rewards[j];
            }
            algo.update(&TrainBatch {
                batch_size: b,
                history_len: k,
                states: &states,
                mask: &mask,
                actions: &actions,
                rewards: &rewards,
                terminals: &terminals,
                weights: &weights,
                cost: None,
            })
            .expect("update");
        }
    }
    let learned_return = evaluate(|h| action_of(algo.as_mut(), h, k, false), 20);
    eprintln!(
        "{:?}/{:?}: random {random_return}, learned {learned_return}",
        learner.algorithm, nets.encoder
    );
    (random_return, learned_return)
}

fn config(algorithm: AlgorithmKind, encoder: EncoderKind, k: u32) -> (LearnerConfig, NetsConfig) {
    (
        LearnerConfig {
            algorithm,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            initial_alpha: 0.2,
            gamma: 0.95,
            batch_size: 64,
            // On a CPU with AMX or AVX512-BF16 the fused engine's products of these sizes
            // (64 x 64 x 64 and up) run in bf16: these tests learn with it on.
            precision: alsac_common::config::Precision::Auto,
            ..LearnerConfig::default()
        },
        NetsConfig {
            encoder,
            history_len: k,
            embed_dim: 32,
            lstm_hidden: 32,
            hidden: vec![64, 64],
            ..NetsConfig::default()
        },
    )
}

/// The random policy averages about -32 per episode here; the deterministic learned policy
/// must at least halve the distance it leaves (a learner with a broken gradient, target or
/// sign stays near the random return or below it).
fn assert_learns(algorithm: AlgorithmKind, encoder: EncoderKind, k: u32, steps: usize) -> f32 {
    let (learner, nets) = config(algorithm, encoder, k);
    let (random_return, learned_return) = train_and_evaluate(learner, nets, 7, steps);
    assert!(
        learned_return > 0.5 * random_return,
        "{algorithm:?} with {encoder:?}: learned {learned_return} vs random {random_return}"
    );
    learned_return
}

#[test]
fn sac_with_the_mlp_encoder_learns_and_the_same_seed_learns_the_same() {
    let first = assert_learns(AlgorithmKind::Sac, EncoderKind::Mlp, 1, 4000);
    let (learner, nets) = config(AlgorithmKind::Sac, EncoderKind::Mlp, 1);
    let (_, again) = train_and_evaluate(learner, nets, 7, 4000);
    assert_eq!(
        first.to_bits(),
        again.to_bits(),
        "a fixed seed gives a fixed result"
    );
}

#[test]
fn lstm_sac_learns() {
    assert_learns(AlgorithmKind::Sac, EncoderKind::Lstm, 2, 4000);
}

/// AL-SAC learns this task more slowly than the MLP: at 6,000 steps four seeds gave -14.5 to
/// -21.6 (bar about -16.3), at 8,000 steps -12.4 to -15.9.
#[test]
fn al_sac_learns() {
    assert_learns(AlgorithmKind::Sac, EncoderKind::AttnLstm, 2, 8000);
}

#[test]
fn td3_learns() {
    assert_learns(AlgorithmKind::Td3, EncoderKind::Mlp, 1, 4000);
}
