//! SAC-Lagrangian's cost critic (`learner.cost_critic`): the fused engine against the candle
//! reference (every gradient of one update, ten updates' parameters), its checkpoints (saved
//! beside the reward critics, refused by name where the config differs), its batches (a cost
//! term exactly when configured), and learning: a task where the reward pulls the action one
//! way and the charged cost the other, which a cost critic that is missing, untrained or of the
//! wrong sign cannot solve.

use std::collections::HashMap;

use alsac_common::config::{EncoderKind, LearnerConfig, LearnerEngine, NetsConfig};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::algorithm::{Algorithm, CostTerm, TrainBatch};
use alsac_learner::build;
use alsac_learner::fused::FusedSac;
use alsac_learner::sac::Sac;

mod common;
use common::engines::{configs, flat, worst, Data};

const ENCODERS: [EncoderKind; 3] = [EncoderKind::Mlp, EncoderKind::Lstm, EncoderKind::AttnLstm];

fn with_cost(encoder: EncoderKind, k: usize, lr: f64) -> (LearnerConfig, NetsConfig) {
    let (learner, nets) = configs(encoder, k, lr);
    (
        LearnerConfig {
            cost_critic: true,
            ..learner
        },
        nets,
    )
}

/// Adam's epsilon far above the gradients makes one update's parameter change its gradient:
/// every gradient of the cost critic's loss and of the actor's cost term as the reference has
/// them; and the term moves the actor (a multiplier of 0 moves it otherwise).
#[test]
fn one_update_moves_every_parameter_as_the_reference_does() {
    for encoder in ENCODERS {
        let k = 3;
        let (learner, nets) = with_cost(encoder, k, 1.0);
        let data = Data::new(24, k, 7);
        let mut plain = Sac::new(&learner, &nets, 11).expect("plain");
        let mut fused = FusedSac::new(&learner, &nets, 11).expect("fused");
        let mut free = FusedSac::new(&learner, &nets, 11).expect("fused, multiplier 0");
        plain.set_adam_eps(1e3);
        fused.set_adam_eps(1e3);
        free.set_adam_eps(1e3);
        let before = flat(&plain.state().expect("state"));
        assert!(
            before.keys().any(|n| n.starts_with("critics/qc."))
                && before.keys().any(|n| n.starts_with("targets/qc."))
                && before
                    .keys()
                    .any(|n| n.starts_with("optimizer/cost.adam.m.qc.")),
            "{encoder:?}: the cost critic, its target and its Adam are saved"
        );
        assert_eq!(
            worst(&flat(&fused.state().expect("state")), &before, 1e-12).0,
            0.0,
            "{encoder:?}: both start from the same parameters"
        );
        plain
            .update(&data.batch_with_cost(1.5))
            .expect("plain update");
        fused
            .update(&data.batch_with_cost(1.5))
            .expect("fused update");
        free.update(&data.batch_with_cost(0.0)).expect("update");
        let after = flat(&plain.state().expect("state"));
        let fa = flat(&fused.state().expect("state"));
        let step = |m: &HashMap<String, Vec<f32>>| -> HashMap<String, Vec<f32>> {
            m.iter()
                .filter(|(n, _)| !n.starts_with("optimizer/") && !n.ends_with("k.bias"))
                .map(|(n, v)| {
                    let d = v.iter().zip(&before[n]).map(|(a, b)| a - b).collect();
                    (n.clone(), d)
                })
                .collect()
        };
        let (dp, df) = (step(&after), step(&fa));
        for (name, d) in &dp {
            if name.starts_with("critics/qc.") {
                assert!(
                    d.iter().any(|x| *x != 0.0),
                    "{encoder:?}: {name} got no gradient"
                );
            }
        }
        let (e, name) = worst(&df, &dp, 1e-12);
        assert!(
            e < 2e-3,
            "{encoder:?}: step of {name} differs by {e} (relative)"
        );
        let (e, name) = worst(&step(&flat(&free.state().expect("s"))), &df, 1e-12);
        assert!(
            e > 1e-3 && name.starts_with("actor/"),
            "{encoder:?}: the charged multiplier changes the actor's step ({name}: {e})"
        );
    }
}

/// Ten updates with Adam at the paper's rate: the same parameters in both engines, with one
/// thread and with two.
#[test]
fn ten_updates_give_the_reference_parameters() {
    for encoder in ENCODERS {
        let k = 4;
        let (learner, nets) = with_cost(encoder, k, 5e-4);
        let mut plain = Sac::new(&learner, &nets, 3).expect("plain");
        let mut fused = FusedSac::new(&learner, &nets, 3).expect("fused");
        let two = LearnerConfig {
            threads: 2,
            ..learner.clone()
        };
        let mut fused2 = FusedSac::new(&two, &nets, 3).expect("fused, 2 threads");
        for i in 0..10 {
            let data = Data::new(24, k, 100 + i);
            let m = 0.5 * i as f32;
            plain.update(&data.batch_with_cost(m)).expect("plain");
            fused.update(&data.batch_with_cost(m)).expect("fused");
            fused2.update(&data.batch_with_cost(m)).expect("fused 2");
        }
        let sf = flat(&fused.state().expect("state"));
        let (e, name) = worst(&flat(&fused2.state().expect("state")), &sf, 1e-6);
        assert!(
            e < 1e-5,
            "{encoder:?}: with 2 threads {name} differs by {e}"
        );
        let (e, name) = worst(&sf, &flat(&plain.state().expect("state")), 1e-6);
        assert!(e < 1e-4, "{encoder:?}: {name} differs by {e} (relative)");
    }
}

/// A cost critic's state restores into either engine and goes on the same; into a SAC without
/// one (or the other way) it is refused, naming the cost critic's tensors; and a batch must
/// carry a cost term exactly when the learner has a cost critic.
#[test]
fn checkpoints_and_batches_match_the_config() {
    let k = 2;
    let (learner, nets) = with_cost(EncoderKind::Mlp, k, 5e-4);
    let mut fused = FusedSac::new(&learner, &nets, 5).expect("fused");
    for i in 0..3 {
        let data = Data::new(24, k, i);
        fused.update(&data.batch_with_cost(2.0)).expect("update");
    }
    let saved = fused.state().expect("state");
    let mut plain = Sac::new(&learner, &nets, 99).expect("plain");
    plain.restore(&saved).expect("the reference reads it");
    let mut again = FusedSac::new(&learner, &nets, 123).expect("fused");
    again.restore(&saved).expect("and the fused engine");
    let data = Data::new(24, k, 50);
    plain.update(&data.batch_with_cost(2.0)).expect("plain");
    again.update(&data.batch_with_cost(2.0)).expect("fused");
    let (e, name) = worst(
        &flat(&again.state().expect("s")),
        &flat(&plain.state().expect("s")),
        1e-6,
    );
    assert!(e < 1e-4, "{name} differs by {e} after the resumed update");

    let (no_cost, _) = configs(EncoderKind::Mlp, k, 5e-4);
    for engine in [LearnerEngine::Fused, LearnerEngine::Candle] {
        let cfg = LearnerConfig {
            engine,
            ..no_cost.clone()
        };
        let mut other = build(&cfg, &nets, 1).expect("build");
        let err = other.restore(&saved).expect_err("a cost critic's state");
        assert!(err.to_string().contains("qc."), "{engine:?}: {err}");
        let plain_state = other.state().expect("state");
        let mut with = build(
            &LearnerConfig {
                engine,
                ..learner.clone()
            },
            &nets,
            1,
        )
        .expect("build");
        let err = with.restore(&plain_state).expect_err("a state without one");
        assert!(err.to_string().contains("qc."), "{engine:?}: {err}");
        let err = with.update(&data.batch()).expect_err("no cost term");
        assert!(err.to_string().contains("cost_critic"), "{engine:?}: {err}");
        let err = other
            .update(&data.batch_with_cost(1.0))
            .expect_err("an unexpected cost term");
        assert!(err.to_string().contains("cost_critic"), "{engine:?}: {err}");
        let err = with
            .update(&data.batch_with_cost(f32::NAN))
            .expect_err("a NaN multiplier");
        assert!(err.to_string().contains("multiplier"), "{engine:?}: {err}");
    }
}

/// One-step episodes (every transition terminal): the reward is the action's first component,
/// the cost 1 where that component is positive. Charged 2 a colliding step, the best action
/// sits just below 0 (reward about 0 against 1 - 2 = -1 above it); charged nothing, at 1.
/// Trained from uniformly random actions, the deterministic policy's first component must end
/// below 0 under the charge and above 0.5 without it, in both engines.
#[test]
fn the_charged_cost_critic_turns_the_policy_away_from_the_cost() {
    for engine in [LearnerEngine::Fused, LearnerEngine::Candle] {
        let mut ends = Vec::new();
        for multiplier in [2.0f32, 0.0] {
            let (b, k) = (64usize, 1usize);
            let (learner, mut nets) = with_cost(EncoderKind::Mlp, k, 1e-3);
            nets.hidden = vec![64, 64];
            let learner = LearnerConfig {
                engine,
                batch_size: b as u32,
                initial_alpha: 0.1,
                ..learner
            };
            let mut algo = build(&learner, &nets, 8).expect("build");
            let mut rng = Rng::new(21);
            let mut u = move || rng.next_f64() as f32 * 2.0 - 1.0;
            let width = (k + 1) * OBS_DIM;
            let (mut states, mask) = (vec![0.0f32; b * width], vec![1.0f32; b * (k + 1)]);
            let (mut actions, mut rewards, mut costs) =
                (vec![0.0f32; b * 3], vec![0.0f32; b], vec![0.0f32; b]);
            let (terminals, weights) = (vec![1.0f32; b], vec![1.0f32; b]);
            for _ in 0..1500 {
                states.iter_mut().for_each(|x| *x = u());
                actions.iter_mut().for_each(|x| *x = u());
                for r in 0..b {
                    rewards[r] = actions[r * 3];
                    costs[r] = if actions[r * 3] > 0.0 { 1.0 } else { 0.0 };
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
                    cost: Some(CostTerm {
                        costs: &costs,
                        multiplier,
                    }),
                })
                .expect("update");
            }
            let probe: Vec<f32> = (0..b * k * OBS_DIM).map(|_| u()).collect();
            let s = Tensor::from_vec(probe, (b, k, OBS_DIM), &Device::Cpu).expect("s");
            let m = Tensor::ones((b, k), alsac_common::nets::candle::DType::F32, &Device::Cpu)
                .expect("m");
            let a = algo
                .act(&s, &m)
                .expect("act")
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("actions");
            let mean = a.iter().step_by(3).sum::<f32>() / b as f32;
            ends.push(mean);
        }
        eprintln!(
            "{engine:?}: first action component charged 2: {}, charged 0: {}",
            ends[0], ends[1]
        );
        assert!(
            ends[0] < 0.0,
            "{engine:?}: charged 2 the policy stays at {}",
            ends[0]
        );
        assert!(
            ends[1] > 0.5,
            "{engine:?}: charged nothing it ends at {}",
            ends[1]
        );
    }
}
