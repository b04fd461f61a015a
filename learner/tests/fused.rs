//! The fused SAC engine against the plain candle reference: the same gradients, the same
//! parameters after several updates, the same statistics and priorities, for every encoder, on
//! batches with padded windows, terminals and importance weights; and checkpoints that move
//! between the two; and the bf16 products (AMX) against fp32 within a stated tolerance.

use std::collections::HashMap;

use alsac_common::config::{
    ActorAverage, ActorLrAnneal, EncoderKind, LearnerConfig, LearnerEngine, Precision,
};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::wire::OBS_DIM;
use alsac_learner::algorithm::Algorithm;
use alsac_learner::fused::FusedSac;
use alsac_learner::sac::Sac;

mod common;
use common::engines::{configs, flat, worst, Data};

fn diff(
    after: &HashMap<String, Vec<f32>>,
    before: &HashMap<String, Vec<f32>>,
) -> HashMap<String, Vec<f32>> {
    after
        .iter()
        .filter(|(n, _)| !n.starts_with("optimizer/"))
        .map(|(n, v)| {
            (
                n.clone(),
                v.iter().zip(&before[n]).map(|(a, b)| a - b).collect(),
            )
        })
        .collect()
}

const ENCODERS: [EncoderKind; 3] = [EncoderKind::Mlp, EncoderKind::Lstm, EncoderKind::AttnLstm];

/// With Adam's epsilon far above the gradients, a step is `lr * g / eps`: the parameter
/// change of one update is the gradient, so this compares every gradient of both losses.
#[test]
fn one_update_moves_every_parameter_as_the_reference_does() {
    for encoder in ENCODERS {
        let k = 3;
        let (mut learner, nets) = configs(encoder, k, 1.0);
        learner.engine = LearnerEngine::Candle;
        let data = Data::new(24, k, 7);
        let mut plain = Sac::new(&learner, &nets, 11).expect("plain");
        let mut fused = FusedSac::new(&learner, &nets, 11).expect("fused");
        plain.set_adam_eps(1e3);
        fused.set_adam_eps(1e3);
        let before = flat(&plain.state().expect("state"));
        assert_eq!(
            worst(&flat(&fused.state().expect("state")), &before, 1e-12).0,
            0.0,
            "{encoder:?}: both start from the same parameters"
        );
        let sp = plain.update(&data.batch()).expect("plain update");
        let sf = fused.update(&data.batch()).expect("fused update");
        let dp = diff(&flat(&plain.state().expect("state")), &before);
        let df = diff(&flat(&fused.state().expect("state")), &before);
        // The key bias shifts every score of a row by the same amount, which the softmax
        // ignores: its gradient is zero up to rounding in both engines, so it is checked to be
        // tiny and left out of the relative comparison.
        let key_bias = |n: &str| n.ends_with("attention.k.bias");
        for (name, d) in dp.iter().chain(df.iter()).filter(|(n, _)| key_bias(n)) {
            assert!(
                d.iter().all(|x| x.abs() < 1e-7),
                "{encoder:?}: {name} moved: {d:?}"
            );
        }
        let dp: HashMap<_, _> = dp.into_iter().filter(|(n, _)| !key_bias(n)).collect();
        let df: HashMap<_, _> = df.into_iter().filter(|(n, _)| !key_bias(n)).collect();
        // Every other actor and critic parameter moved (each received a gradient).
        for (name, d) in &dp {
            if name.starts_with("actor/") || name.starts_with("critics/") {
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
        for (what, a, b) in [
            ("critic loss", sf.critic_loss, sp.critic_loss),
            ("actor loss", sf.actor_loss, sp.actor_loss),
            ("entropy", sf.entropy, sp.entropy),
            ("mean q", sf.mean_q, sp.mean_q),
            ("alpha", sf.alpha, sp.alpha),
        ] {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "{encoder:?}: {what} {a} vs {b}"
            );
        }
        for (a, b) in fused.priorities().iter().zip(plain.priorities()) {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "{encoder:?}: priority {a} vs {b}"
            );
        }
    }
}

/// Ten updates with the paper's learning rates and Adam: the same parameters, optimiser
/// moments, temperature and update count; the broadcast weights act like the reference's.
#[test]
fn ten_updates_give_the_reference_parameters_and_actions() {
    for encoder in ENCODERS {
        let k = 4;
        let (learner, nets) = configs(encoder, k, 5e-4);
        let mut plain = Sac::new(&learner, &nets, 3).expect("plain");
        let mut fused = FusedSac::new(&learner, &nets, 3).expect("fused");
        // Two threads: the critics run side by side; the same numbers.
        let two = LearnerConfig {
            threads: 2,
            ..learner.clone()
        };
        let mut fused2 = FusedSac::new(&two, &nets, 3).expect("fused, 2 threads");
        for i in 0..10 {
            let data = Data::new(24, k, 100 + i);
            plain.update(&data.batch()).expect("plain update");
            fused.update(&data.batch()).expect("fused update");
            fused2
                .update(&data.batch())
                .expect("fused update, 2 threads");
        }
        let (sp, sf) = (plain.state().expect("state"), fused.state().expect("state"));
        let (e, name) = worst(&flat(&fused2.state().expect("state")), &flat(&sf), 1e-6);
        assert!(
            e < 1e-5,
            "{encoder:?}: with 2 threads {name} differs by {e}"
        );
        assert_eq!(sf.updates, 10);
        assert_eq!(sf.rng, sp.rng, "{encoder:?}: the same noise was drawn");
        let la = (sf.log_alpha.unwrap_or(0.0) - sp.log_alpha.unwrap_or(1.0)).abs();
        assert!(la < 1e-6, "{encoder:?}: log alpha differs by {la}");
        let (e, name) = worst(&flat(&sf), &flat(&sp), 1e-6);
        assert!(e < 1e-4, "{encoder:?}: {name} differs by {e} (relative)");
        // The weights the actors get act as the reference's do.
        let data = Data::new(24, k, 999);
        let states = Tensor::from_slice(&data.states, (24, k + 1, OBS_DIM), &Device::Cpu)
            .and_then(|t| t.narrow(1, 1, k))
            .expect("states");
        let mask = Tensor::from_slice(&data.mask, (24, k + 1), &Device::Cpu)
            .and_then(|t| t.narrow(1, 1, k))
            .expect("mask");
        let a = fused
            .act(&states, &mask)
            .expect("act")
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>());
        let b = plain
            .act(&states, &mask)
            .expect("act")
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>());
        for (x, y) in a.expect("a").iter().zip(b.expect("b").iter()) {
            assert!((x - y).abs() < 1e-4, "{encoder:?}: action {x} vs {y}");
        }
    }
}

/// A checkpoint state of either engine restores into the other and training continues the same.
#[test]
fn states_move_between_the_engines() {
    let k = 2;
    let (learner, nets) = configs(EncoderKind::AttnLstm, k, 5e-4);
    let mut fused = FusedSac::new(&learner, &nets, 5).expect("fused");
    for i in 0..3 {
        fused.update(&Data::new(24, k, i).batch()).expect("update");
    }
    let saved = fused.state().expect("state");
    let mut plain = Sac::new(&learner, &nets, 99).expect("plain");
    plain
        .restore(&saved)
        .expect("the reference reads the fused state");
    assert_eq!(
        worst(&flat(&plain.state().expect("state")), &flat(&saved), 1e-12).0,
        0.0
    );
    let mut again = FusedSac::new(&learner, &nets, 123).expect("fused");
    again
        .restore(&plain.state().expect("state"))
        .expect("and back");
    assert_eq!(again.updates(), 3);
    let data = Data::new(24, k, 50);
    plain.update(&data.batch()).expect("plain");
    again.update(&data.batch()).expect("fused");
    let (e, name) = worst(
        &flat(&again.state().expect("s")),
        &flat(&plain.state().expect("s")),
        1e-6,
    );
    assert!(e < 1e-4, "{name} differs by {e} after the resumed update");
    // A batch of the wrong shape is refused by name.
    let mut bad = Data::new(24, k, 1);
    bad.rewards.pop();
    let err = again.update(&bad.batch()).expect_err("short column");
    assert!(err.to_string().contains("rewards"), "{err}");
}

/// With bf16 products (the AMX kernel; fp32 sums, weights and Adam), one update's parameter
/// steps (the gradients, as above: Adam's epsilon far above them) agree with the fp32 engine's
/// within 10% in relative L2 norm per tensor (measured here: at most 5.4% MLP, 6.5% LSTM and
/// 4.7% AL-SAC, in the first layers, whose gradients are sums with cancellation), and the
/// losses within 1%. Sizes big enough that the products run on the tile unit. Skipped, saying
/// so, on a CPU without AMX.
#[test]
fn bf16_products_give_the_fp32_gradients_within_bf16_rounding() {
    if !alsac_learner::fused::bf16_products(Precision::Bf16) {
        eprintln!("SKIPPED: no AMX bf16 on this CPU or kernel; bf16 runs as fp32 here");
        return;
    }
    for encoder in ENCODERS {
        let k = 3;
        let (mut learner, mut nets) = configs(encoder, k, 1.0);
        learner.batch_size = 64;
        nets.embed_dim = 64;
        nets.lstm_hidden = 64;
        nets.hidden = vec![128, 64];
        let data = Data::new(64, k, 17);
        let mut fp32 = FusedSac::new(&learner, &nets, 3).expect("fp32");
        learner.precision = Precision::Bf16;
        let mut bf16 = FusedSac::new(&learner, &nets, 3).expect("bf16");
        fp32.set_adam_eps(1e3);
        bf16.set_adam_eps(1e3);
        let before = flat(&fp32.state().expect("state"));
        let s32 = fp32.update(&data.batch()).expect("fp32 update");
        let s16 = bf16.update(&data.batch()).expect("bf16 update");
        let d32 = diff(&flat(&fp32.state().expect("state")), &before);
        let d16 = diff(&flat(&bf16.state().expect("state")), &before);
        let key_bias = |n: &str| n.ends_with("attention.k.bias");
        let d32: HashMap<_, _> = d32.into_iter().filter(|(n, _)| !key_bias(n)).collect();
        let d16: HashMap<_, _> = d16.into_iter().filter(|(n, _)| !key_bias(n)).collect();
        // The targets' steps are tau times the critics' (below the f32 resolution of the
        // parameters themselves), so the critics stand for them. Each tensor's error is
        // measured against its own step, floored at 1% of the largest tensor's: the attention's
        // query and key steps are a thousand times smaller than the rest at initialisation
        // (near-uniform scores), where any rounding is large relative to them.
        let norm = |v: &[f32]| v.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
        let live = |n: &&String| !n.starts_with("targets/");
        let floor = 1e-2
            * d32
                .iter()
                .filter(|(n, _)| live(n))
                .map(|(_, v)| norm(v))
                .fold(0.0, f64::max);
        let mut worst = (0f64, String::new());
        for (name, a) in d16.iter().filter(|(n, _)| live(n)) {
            let b = &d32[name];
            let diff: Vec<f32> = a.iter().zip(b).map(|(x, y)| x - y).collect();
            let e = norm(&diff) / norm(b).max(floor);
            if e > worst.0 || e.is_nan() {
                worst = (e, name.clone());
            }
        }
        let (e, name) = worst;
        eprintln!("{encoder:?}: largest relative L2 step difference {e} ({name})");
        assert!(
            e > 0.0,
            "{encoder:?}: bf16 gave the fp32 steps bit for bit: not used"
        );
        assert!(
            e < 0.1,
            "{encoder:?}: step of {name} differs by {e} (relative L2)"
        );
        for (what, a, b) in [
            ("critic loss", s16.critic_loss, s32.critic_loss),
            ("actor loss", s16.actor_loss, s32.actor_loss),
            ("mean q", s16.mean_q, s32.mean_q),
        ] {
            assert!(
                (a - b).abs() <= 1e-2 * (1.0 + b.abs()),
                "{encoder:?}: {what} {a} vs {b}"
            );
        }
    }
}

/// `learner.actor_lr_anneal`: both engines follow the same schedule (the same parameters after
/// ten updates that cross the whole line), and from a final factor of 0 on the actor stays
/// where it is while the critics go on learning.
#[test]
fn the_actor_rate_anneals_alike_in_both_engines_and_stops_at_zero() {
    let k = 4;
    let (mut learner, nets) = configs(EncoderKind::Mlp, k, 5e-4);
    let constant = learner.clone();
    learner.actor_lr_anneal = Some(ActorLrAnneal {
        from_update: 2,
        to_update: 6,
        final_factor: 0.0,
    });
    let mut plain = Sac::new(&learner, &nets, 3).expect("plain");
    let mut fused = FusedSac::new(&learner, &nets, 3).expect("fused");
    let mut steady = FusedSac::new(&constant, &nets, 3).expect("fused, constant rate");
    let mut after_six = HashMap::new();
    for i in 0..10 {
        let data = Data::new(24, k, 100 + i);
        plain.update(&data.batch()).expect("plain update");
        fused.update(&data.batch()).expect("fused update");
        steady.update(&data.batch()).expect("constant-rate update");
        if i == 5 {
            after_six = flat(&fused.state().expect("state"));
        }
    }
    let (sf, sp) = (
        flat(&fused.state().expect("state")),
        flat(&plain.state().expect("state")),
    );
    let (e, name) = worst(&sf, &sp, 1e-6);
    assert!(
        e < 1e-4,
        "{name} differs between the engines by {e} (relative)"
    );
    let moved = |a: &HashMap<String, Vec<f32>>, b: &HashMap<String, Vec<f32>>, group: &str| {
        a.iter()
            .filter(|(n, _)| n.starts_with(group))
            .flat_map(|(n, v)| v.iter().zip(&b[n]).map(|(x, y)| (x - y).abs()))
            .fold(0.0f32, f32::max)
    };
    assert_eq!(
        moved(&sf, &after_six, "actor/"),
        0.0,
        "the actor moved after its rate reached 0"
    );
    assert!(
        moved(&sf, &after_six, "critics/") > 0.0,
        "the critics stopped with the actor"
    );
    let sc = flat(&steady.state().expect("state"));
    assert!(
        moved(&sf, &sc, "actor/") > 1e-5,
        "the anneal changed nothing against the constant rate"
    );
}

/// `learner.actor_average`: with `tau = 0` both engines keep the plain mean of the actors
/// after each update from `from_update` on (checked against the mean of the fused engine's own
/// actors, also from update 0, whose first averaged update is the first update), with `tau > 0`
/// the moving average `a <- tau x actor + (1 - tau) a` from a copy; the same in both engines,
/// and no average before it begins.
#[test]
fn the_averaged_actor_is_the_mean_of_the_actors_since_it_began_in_both_engines() {
    let k = 4;
    for (from_update, tau) in [(3, 0.0), (0, 0.0), (3, 0.25)] {
        let (mut learner, nets) = configs(EncoderKind::Mlp, k, 5e-4);
        learner.actor_average = Some(ActorAverage { from_update, tau });
        let mut plain = Sac::new(&learner, &nets, 3).expect("plain");
        let mut fused = FusedSac::new(&learner, &nets, 3).expect("fused");
        // The online actors since averaging began, by name.
        let mut actors: Vec<HashMap<String, Vec<f32>>> = Vec::new();
        for i in 1..=9u64 {
            let data = Data::new(24, k, 200 + i);
            plain.update(&data.batch()).expect("plain update");
            fused.update(&data.batch()).expect("fused update");
            let state = fused.state().expect("state");
            assert_eq!(
                state.groups.contains_key("actor_average"),
                i >= from_update,
                "{from_update} {tau}: an average exactly from from_update on (update {i})"
            );
            if i >= from_update {
                actors.push(
                    flat(&state)
                        .into_iter()
                        .filter(|(n, _)| n.starts_with("actor/"))
                        .map(|(n, v)| (n.replacen("actor/", "actor_average/", 1), v))
                        .collect(),
                );
            }
        }
        let expected: HashMap<String, Vec<f32>> = actors[0]
            .keys()
            .map(|name| {
                let first = actors[0][name].clone();
                let avg = if tau > 0.0 {
                    actors[1..].iter().fold(first, |a, x| {
                        a.iter()
                            .zip(&x[name])
                            .map(|(a, x)| (1.0 - tau as f32) * a + tau as f32 * x)
                            .collect()
                    })
                } else {
                    let n = actors.len() as f32;
                    (0..first.len())
                        .map(|j| actors.iter().map(|x| x[name][j]).sum::<f32>() / n)
                        .collect()
                };
                (name.clone(), avg)
            })
            .collect();
        let (sf, sp) = (
            flat(&fused.state().expect("state")),
            flat(&plain.state().expect("state")),
        );
        let averaged: HashMap<String, Vec<f32>> = sf
            .iter()
            .filter(|(n, _)| n.starts_with("actor_average/"))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        let (e, name) = worst(&averaged, &expected, 1e-6);
        assert!(
            e < 1e-5,
            "{from_update} {tau}: {name} is off the average by {e}"
        );
        let (e, name) = worst(&sf, &sp, 1e-6);
        assert!(
            e < 1e-4,
            "{from_update} {tau}: {name} differs between the engines by {e} (relative)"
        );
        let last = actors.last().expect("averaged actors");
        let (e, _) = worst(&averaged, last, 1e-6);
        assert!(
            e > 1e-6,
            "{from_update} {tau}: the average is the online actor"
        );
    }
}
