//! PPO: the KL stop, exact continuation from a saved state, learning the small task of the SAC
//! tests, and PPO-Lagrangian holding a cost constraint on it (the arithmetic against hand
//! values is in `ppo_math.rs`).

use alsac_common::config::{EncoderKind, LagrangianConfig, NetsConfig};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::checkpoint;
use alsac_learner::ppo::{ObsStats, Ppo, PpoConfig};
use alsac_learner::rollout_queue::Rollout;

mod common;
use common::{evaluate, window, PointToGoal};

fn close(a: f32, b: f64, what: &str) {
    assert!(
        (f64::from(a) - b).abs() < 1e-5 * (1.0 + b.abs()),
        "{what}: {a} vs {b}"
    );
}

fn nets(encoder: EncoderKind, k: u32) -> NetsConfig {
    NetsConfig {
        encoder,
        history_len: k,
        embed_dim: 32,
        lstm_hidden: 32,
        hidden: vec![64, 64],
        ..NetsConfig::default()
    }
}

fn windows(histories: &[Vec<[f32; OBS_DIM]>], k: usize) -> (Tensor, Tensor) {
    let n = histories.len();
    let (mut s, mut m) = (vec![0.0f32; n * k * OBS_DIM], vec![0.0f32; n * k]);
    for (i, h) in histories.iter().enumerate() {
        window(
            h,
            k,
            &mut s[i * k * OBS_DIM..(i + 1) * k * OBS_DIM],
            &mut m[i * k..(i + 1) * k],
        );
    }
    let dev = Device::Cpu;
    (
        Tensor::from_vec(s, (n, k, OBS_DIM), &dev).expect("s"),
        Tensor::from_vec(m, (n, k), &dev).expect("m"),
    )
}

/// No step costs anything.
fn free(_: &[f32; OBS_DIM]) -> f32 {
    0.0
}

/// Collects one rollout of `steps` steps from each env with the current policy.
fn collect(
    ppo: &mut Ppo,
    envs: &mut [PointToGoal],
    histories: &mut [Vec<[f32; OBS_DIM]>],
    steps: usize,
    k: usize,
) -> Rollout {
    collect_costed(ppo, envs, histories, steps, k, free)
}

/// `collect`, with each step's cost `cost(state after it)`.
fn collect_costed(
    ppo: &mut Ppo,
    envs: &mut [PointToGoal],
    histories: &mut [Vec<[f32; OBS_DIM]>],
    steps: usize,
    k: usize,
    cost: fn(&[f32; OBS_DIM]) -> f32,
) -> Rollout {
    let n = envs.len();
    let mut per_env: Vec<Rollout> = vec![Rollout::default(); n];
    for _ in 0..steps {
        let (s, m) = windows(histories, k);
        let acted = ppo.explore(&s, &m).expect("explore");
        let (sv, mv) = (
            s.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("s"),
            m.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("m"),
        );
        for i in 0..n {
            let r = &mut per_env[i];
            r.states
                .extend_from_slice(&sv[i * k * OBS_DIM..(i + 1) * k * OBS_DIM]);
            r.mask.extend_from_slice(&mv[i * k..(i + 1) * k]);
            let a = &acted.actions[i * 3..i * 3 + 3];
            r.actions.extend_from_slice(a);
            r.log_probs.push(acted.log_probs[i]);
            r.values.push(acted.values[i]);
            let (next, reward, done) = envs[i].step([a[0], a[1], a[2]]);
            histories[i].push(next);
            r.costs.push(cost(&next));
            r.rewards.push(reward);
            r.terminals.push(0.0);
            r.truncated.push(if done { 1.0 } else { 0.0 });
            let next_value = if done {
                let (fs, fm) = windows(std::slice::from_ref(&histories[i]), k);
                let v = ppo.value(&fs, &fm).and_then(|t| Ok(t.to_vec1::<f32>()?));
                histories[i] = vec![envs[i].reset()];
                v.expect("value")[0]
            } else {
                0.0
            };
            r.next_values.push(next_value);
        }
    }
    let (s, m) = windows(histories, k);
    let boot: Vec<f32> = ppo.value(&s, &m).expect("v").to_vec1().expect("v");
    let mut out = Rollout {
        segments: n,
        steps,
        history_len: k,
        bootstrap: boot,
        versions: vec![0; n],
        ..Rollout::default()
    };
    for r in per_env {
        out.states.extend(r.states);
        out.mask.extend(r.mask);
        out.actions.extend(r.actions);
        out.log_probs.extend(r.log_probs);
        out.values.extend(r.values);
        out.rewards.extend(r.rewards);
        out.terminals.extend(r.terminals);
        out.truncated.extend(r.truncated);
        out.next_values.extend(r.next_values);
        out.costs.extend(r.costs);
    }
    out
}

/// The deterministic action for an episode's history `h`, over windows of `k` states.
fn deterministic_action(ppo: &Ppo, h: &[[f32; OBS_DIM]], k: usize) -> [f32; 3] {
    let (s, m) = windows(&[h.to_vec()], k);
    let a: Vec<f32> = ppo
        .act(&s, &m)
        .expect("act")
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .expect("a");
    [a[0], a[1], a[2]]
}

fn deterministic_return(ppo: &Ppo, k: usize) -> f32 {
    evaluate(|h| deterministic_action(ppo, h, k), 20)
}

fn config() -> PpoConfig {
    PpoConfig {
        learning_rate: 1e-3,
        gamma: 0.95,
        ..PpoConfig::default()
    }
}

/// Trains PPO from `seed` for `iterations` rollouts of 8 envs x 64 steps; returns the learned
/// deterministic return.
fn train(encoder: EncoderKind, k: u32, seed: u64, iterations: usize) -> f32 {
    train_with(&config(), encoder, k, seed, iterations).0
}

/// `train` with a config; also returns the learner.
fn train_with(
    cfg: &PpoConfig,
    encoder: EncoderKind,
    k: u32,
    seed: u64,
    iterations: usize,
) -> (f32, Ppo) {
    let mut ppo = Ppo::new(cfg, &nets(encoder, k), seed).expect("ppo");
    let mut envs: Vec<PointToGoal> = (0..8).map(|i| PointToGoal::new(100 + i)).collect();
    let mut histories: Vec<Vec<[f32; OBS_DIM]>> =
        envs.iter_mut().map(|e| vec![e.reset()]).collect();
    for _ in 0..iterations {
        let rollout = collect(&mut ppo, &mut envs, &mut histories, 64, k as usize);
        let stats = ppo.update(&rollout.batch()).expect("update");
        assert!(
            stats.minibatch_steps > 0,
            "an iteration that never stepped: {stats:?}"
        );
    }
    (deterministic_return(&ppo, k as usize), ppo)
}

/// The random policy averages about -32 per episode; PPO's deterministic policy must at least
/// halve what it leaves, as the SAC and TD3 tests ask.
#[test]
fn ppo_learns_the_point_to_goal_task_and_the_same_seed_learns_the_same() {
    let mut random = Rng::new(4);
    let random_return = evaluate(
        |_| [0, 1, 2].map(|_| random.next_f64() as f32 * 2.0 - 1.0),
        20,
    );
    let learned = train(EncoderKind::Mlp, 1, 7, 40);
    eprintln!("PPO: random {random_return}, learned {learned}");
    assert!(
        learned > 0.5 * random_return,
        "PPO: learned {learned} vs random {random_return}"
    );
    let again = train(EncoderKind::Mlp, 1, 7, 40);
    assert_eq!(
        learned.to_bits(),
        again.to_bits(),
        "a fixed seed gives a fixed result"
    );
}

/// With the observations normalised the task is still learned, the normaliser holds the
/// statistics of what was trained on, and it travels with the weights: a fresh policy that
/// imports them acts exactly alike.
#[test]
fn ppo_with_normalised_observations_learns_and_its_normaliser_travels_with_the_weights() {
    let cfg = PpoConfig {
        normalize_observations: true,
        ..config()
    };
    let (learned, ppo) = train_with(&cfg, EncoderKind::Mlp, 1, 7, 40);
    let mut random = Rng::new(4);
    let random_return = evaluate(
        |_| [0, 1, 2].map(|_| random.next_f64() as f32 * 2.0 - 1.0),
        20,
    );
    eprintln!("PPO, normalised observations: random {random_return}, learned {learned}");
    assert!(
        learned > 0.5 * random_return,
        "learned {learned} vs random {random_return}"
    );
    let norm = |p: &Ppo, name: &str| -> Vec<f32> {
        let data = p.vars().data().lock().expect("lock");
        data[name].as_tensor().to_vec1().expect("vec")
    };
    let inv_std = norm(&ppo, "policy.obs_norm.inv_std");
    assert_eq!(
        inv_std,
        norm(&ppo, "value.obs_norm.inv_std"),
        "both networks"
    );
    assert!(
        inv_std.iter().any(|v| (v - 1.0).abs() > 0.1),
        "not the identity: {inv_std:?}"
    );
    let bytes = alsac_common::nets::export_safetensors(ppo.vars()).expect("export");
    let fresh = Ppo::new(&cfg, &nets(EncoderKind::Mlp, 1), 99).expect("fresh");
    alsac_common::nets::import_safetensors(fresh.vars(), &bytes).expect("import");
    let mut env = PointToGoal::new(5);
    let (s, m) = windows(&[vec![env.reset()]], 1);
    let a = |p: &Ppo| -> Vec<u32> {
        p.act(&s, &m)
            .and_then(|t| Ok(t.flatten_all()?.to_vec1::<f32>()?))
            .expect("act")
            .iter()
            .map(|x| x.to_bits())
            .collect()
    };
    assert_eq!(
        a(&ppo),
        a(&fresh),
        "the same actions from the imported weights"
    );
}

/// Running statistics merged batch by batch equal those of all the data at once, and a feature
/// that never varied is not scaled by more than 1 / 0.01.
#[test]
fn observation_statistics_merge_exactly_and_floor_the_std() {
    let mut rows: Vec<[f32; OBS_DIM]> = Vec::new();
    let mut rng = Rng::new(3);
    for _ in 0..50 {
        let mut r = [0.0f32; OBS_DIM];
        for (i, v) in r.iter_mut().enumerate().skip(1) {
            *v = (rng.next_f64() as f32 - 0.5) * i as f32;
        }
        rows.push(r);
    }
    let mut whole = ObsStats::default();
    whole.add(rows.iter().map(|r| &r[..]));
    let mut parts = ObsStats::default();
    for chunk in rows.chunks(7) {
        parts.add(chunk.iter().map(|r| &r[..]));
    }
    assert_eq!(parts.count(), 50.0);
    let (m1, s1) = whole.affine();
    let (m2, s2) = parts.affine();
    for i in 0..OBS_DIM {
        assert!((m1[i] - m2[i]).abs() < 1e-6 && (s1[i] - s2[i]).abs() < 1e-4 * s1[i]);
        let mean: f64 = rows.iter().map(|r| f64::from(r[i])).sum::<f64>() / 50.0;
        let var: f64 = rows
            .iter()
            .map(|r| (f64::from(r[i]) - mean).powi(2))
            .sum::<f64>()
            / 50.0;
        close(m1[i], mean, "mean");
        close(s1[i], 1.0 / var.sqrt().max(0.01), "inverse std");
    }
    assert_eq!(s1[0], 100.0, "feature 0 is always 0: std floored at 0.01");
}

#[test]
fn ppo_with_the_lstm_encoder_runs_over_windows() {
    let mut ppo = Ppo::new(&config(), &nets(EncoderKind::Lstm, 3), 3).expect("ppo");
    let mut envs: Vec<PointToGoal> = (0..2).map(PointToGoal::new).collect();
    let mut histories: Vec<Vec<[f32; OBS_DIM]>> =
        envs.iter_mut().map(|e| vec![e.reset()]).collect();
    let rollout = collect(&mut ppo, &mut envs, &mut histories, 30, 3);
    let stats = ppo.update(&rollout.batch()).expect("update");
    assert!(
        stats.minibatch_steps > 0 && stats.entropy.is_finite(),
        "{stats:?}"
    );
}

fn all_values(ppo: &Ppo) -> Vec<(String, Vec<u32>)> {
    let data = ppo.vars().data().lock().expect("lock");
    let mut out: Vec<(String, Vec<u32>)> = data
        .iter()
        .map(|(k, v)| {
            let vals: Vec<f32> = v
                .as_tensor()
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .expect("v");
            (k.clone(), vals.iter().map(|x| x.to_bits()).collect())
        })
        .collect();
    out.sort();
    out
}

/// The constrained task's cost: the point is above z = 0, where half the goals lie.
fn upper_half(obs: &[f32; OBS_DIM]) -> f32 {
    f32::from(u8::from(obs[2] > 0.0))
}

/// The deterministic policy's mean return and share of steps above z = 0, over the evaluation
/// episodes of `evaluate`.
fn return_and_cost_rate(ppo: &Ppo) -> (f32, f32) {
    let mut upper = 0u32;
    let mut steps = 0u32;
    let ret = evaluate(
        |h| {
            let last = h[h.len() - 1];
            if h.len() > 1 {
                upper += u32::from(last[2] > 0.0);
                steps += 1;
            }
            deterministic_action(ppo, h, 1)
        },
        20,
    );
    (ret, upper as f32 / steps.max(1) as f32)
}

/// PPO-Lagrangian on point-to-goal with the upper half forbidden (a cost on every step above
/// z = 0, at most 5% of the steps allowed): starting from a multiplier of 0, PPO alone heads
/// for every goal and spends more than half its steps above z = 0 (measured: 63%); the
/// Lagrangian must raise the multiplier until the policy keeps below, and still track in x and
/// y (a return well above the random policy's). Half the episodes start above z = 0, about 5
/// steps of 25 from the boundary at full speed, so about 10% of the steps are above it whatever
/// the policy (measured: 16% after 40 iterations). A multiplier that never moved, or moved the wrong way, or a cost
/// that was not charged, leaves the policy in the upper half.
#[test]
fn ppo_lagrangian_keeps_the_policy_out_of_the_costly_half() {
    let train = |lagrangian: Option<LagrangianConfig>| {
        let cfg = PpoConfig {
            lagrangian,
            ..config()
        };
        let mut ppo = Ppo::new(&cfg, &nets(EncoderKind::Mlp, 1), 5).expect("ppo");
        let mut envs: Vec<PointToGoal> = (0..8).map(|i| PointToGoal::new(300 + i)).collect();
        let mut histories: Vec<Vec<[f32; OBS_DIM]>> =
            envs.iter_mut().map(|e| vec![e.reset()]).collect();
        let mut last = None;
        for _ in 0..40 {
            let r = collect_costed(&mut ppo, &mut envs, &mut histories, 64, 1, upper_half);
            last = Some(ppo.update(&r.batch()).expect("update"));
        }
        let (ret, rate) = return_and_cost_rate(&ppo);
        (ret, rate, last.expect("40 iterations"))
    };
    let (free_return, free_rate, free_stats) = train(None);
    let (ret, rate, stats) = train(Some(LagrangianConfig {
        cost_limit: 0.05,
        multiplier_init: 0.0,
        ki: 0.5,
        kp: 1.0,
        kp_below: None,
    }));
    let mut random = Rng::new(4);
    let random_return = evaluate(
        |_| [0, 1, 2].map(|_| random.next_f64() as f32 * 2.0 - 1.0),
        20,
    );
    eprintln!(
        "unconstrained: return {free_return}, above z=0 {free_rate}; \
         Lagrangian: return {ret}, above z=0 {rate}, multiplier {}; random {random_return}",
        stats.multiplier
    );
    assert_eq!(
        free_stats.multiplier, 0.0,
        "no multiplier without the table"
    );
    assert!(
        free_rate > 0.3,
        "the unconstrained policy should follow goals into the upper half: {free_rate}"
    );
    assert!(
        rate < 0.5 * free_rate && rate < 0.2,
        "the Lagrangian's policy above z = 0 on {rate} of the steps (unconstrained {free_rate})"
    );
    assert!(stats.multiplier > 0.1, "the multiplier rose: {stats:?}");
    assert!(
        ret > 0.5 * random_return,
        "it still tracks: return {ret} vs random {random_return}"
    );
}

#[test]
fn a_restored_state_continues_bit_for_bit() {
    let k = 1;
    // With the observation normaliser and the Lagrangian on, so that their statistics and the
    // multiplier are part of what must match.
    let config = || PpoConfig {
        normalize_observations: true,
        lagrangian: Some(LagrangianConfig {
            cost_limit: 0.1,
            multiplier_init: 0.5,
            ki: 0.3,
            kp: 1.0,
            kp_below: None,
        }),
        ..config()
    };
    let mut ppo = Ppo::new(&config(), &nets(EncoderKind::Mlp, 1), 11).expect("ppo");
    let mut envs: Vec<PointToGoal> = (0..4).map(|i| PointToGoal::new(40 + i)).collect();
    let mut histories: Vec<Vec<[f32; OBS_DIM]>> =
        envs.iter_mut().map(|e| vec![e.reset()]).collect();
    for _ in 0..2 {
        let r = collect_costed(&mut ppo, &mut envs, &mut histories, 32, k, upper_half);
        ppo.update(&r.batch()).expect("update");
    }
    let r = collect_costed(&mut ppo, &mut envs, &mut histories, 32, k, upper_half);
    // Through a checkpoint on disk, as the learner process saves and reads it: its fixed set
    // of groups must carry everything (the observation statistics once did not).
    let dir = std::env::temp_dir().join(format!("alsac-ppo-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = checkpoint::save(
        &dir,
        &ppo.state().expect("state"),
        0,
        &std::collections::BTreeMap::new(),
        2,
    )
    .expect("save");
    let saved = checkpoint::read(&path).expect("read").state;
    let _ = std::fs::remove_dir_all(&dir);
    let mut resumed = Ppo::new(&config(), &nets(EncoderKind::Mlp, 1), 999).expect("other");
    assert_ne!(
        all_values(&ppo),
        all_values(&resumed),
        "another seed differs"
    );
    resumed.restore(&saved).expect("restore");
    assert_eq!(resumed.iterations(), 2);
    assert_eq!(all_values(&ppo), all_values(&resumed), "restored weights");
    let a = ppo.update(&r.batch()).expect("original");
    let b = resumed.update(&r.batch()).expect("resumed");
    assert_eq!(a, b, "the same iteration's statistics");
    assert!(a.minibatch_steps > 0);
    assert!(
        a.multiplier > 0.0 && a.multiplier != 0.5,
        "the multiplier moved: {a:?}"
    );
    assert_eq!(
        all_values(&ppo),
        all_values(&resumed),
        "the same weights after it"
    );
    let (s, m) = windows(&histories, k);
    assert_eq!(
        ppo.explore(&s, &m).expect("a"),
        resumed.explore(&s, &m).expect("b"),
        "the same generator"
    );
}

#[test]
fn a_kl_bound_stops_the_epochs_and_a_state_of_another_algorithm_is_refused() {
    let mut ppo = Ppo::new(
        &PpoConfig {
            target_kl: Some(1e-6),
            ..config()
        },
        &nets(EncoderKind::Mlp, 1),
        2,
    )
    .expect("ppo");
    let mut envs: Vec<PointToGoal> = (0..2).map(PointToGoal::new).collect();
    let mut histories: Vec<Vec<[f32; OBS_DIM]>> =
        envs.iter_mut().map(|e| vec![e.reset()]).collect();
    let mut r = collect(&mut ppo, &mut envs, &mut histories, 64, 1);
    // As if collected by an older policy, each action e times less likely under it than under
    // this one: the lag is reported (KL (e - 1) - 1) and does not count against the bound,
    // which measures only this iteration's own movement.
    for lp in &mut r.log_probs {
        *lp -= 1.0;
    }
    let before = all_values(&ppo);
    let stats = ppo.update(&r.batch()).expect("update");
    close(stats.lag_kl, std::f64::consts::E - 2.0, "the lag's KL");
    assert!(
        stats.kl_stopped && stats.minibatch_steps == 1 && stats.epochs == 1,
        "one step, then the bound of 1e-6 stops the epochs: {stats:?}"
    );
    assert_ne!(before, all_values(&ppo), "the first minibatch stepped");

    let mut state = ppo.state().expect("state");
    state.algorithm = "sac".into();
    let err = ppo.restore(&state).expect_err("another algorithm's state");
    assert!(err.to_string().contains("sac"), "{err}");

    let mut short = r.clone();
    short.rewards.pop();
    let err = ppo.update(&short.batch()).expect_err("a short column");
    assert!(err.to_string().contains("rewards"), "{err}");
}
