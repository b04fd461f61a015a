//! Checkpoints: bit-exact round trip, interrupted-and-resumed equals uninterrupted, shape
//! mismatch names the tensor and both shapes, truncated and incomplete checkpoints are skipped,
//! only the newest few are kept.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use alsac_common::config::{
    ActorAverage, AlgorithmKind, EncoderKind, LearnerConfig, LearnerEngine, NetsConfig, RunConfig,
};
use alsac_common::nets::candle::Tensor;
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::algorithm::{Algorithm, AlgorithmState, TrainBatch};
use alsac_learner::build;
use alsac_learner::checkpoint;
use alsac_learner::process::prepare;
use alsac_learner::LearnerError;

const B: usize = 16;
const K: usize = 2;

fn nets(hidden: Vec<u32>) -> NetsConfig {
    NetsConfig {
        encoder: EncoderKind::AttnLstm,
        history_len: K as u32,
        embed_dim: 8,
        lstm_hidden: 8,
        hidden,
        ..NetsConfig::default()
    }
}

fn learner(algorithm: AlgorithmKind) -> LearnerConfig {
    LearnerConfig {
        algorithm,
        batch_size: B as u32,
        ..LearnerConfig::default()
    }
}

/// The `n`-th batch of a fixed synthetic stream (the same for every learner).
struct Batches {
    states: Vec<f32>,
    mask: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<f32>,
    weights: Vec<f32>,
}

impl Batches {
    fn nth(n: u64) -> Self {
        let mut rng = Rng::new(1000 + n);
        let mut u = |lo: f32, hi: f32, len: usize| -> Vec<f32> {
            (0..len)
                .map(|_| lo + (hi - lo) * rng.next_f64() as f32)
                .collect()
        };
        let states = u(-1.0, 1.0, B * (K + 1) * OBS_DIM);
        let mut mask = vec![1.0; B * (K + 1)];
        mask[0] = 0.0; // one window starts at an episode start
        let actions = u(-1.0, 1.0, B * 3);
        let rewards = u(-2.0, 1.0, B);
        let mut terminals = vec![0.0; B];
        terminals[3] = 1.0;
        let weights = u(0.5, 1.0, B);
        Self {
            states,
            mask,
            actions,
            rewards,
            terminals,
            weights,
        }
    }

    fn batch(&self) -> TrainBatch<'_> {
        TrainBatch {
            batch_size: B,
            history_len: K,
            states: &self.states,
            mask: &self.mask,
            actions: &self.actions,
            rewards: &self.rewards,
            terminals: &self.terminals,
            weights: &self.weights,
            cost: None,
        }
    }
}

fn train(algo: &mut dyn Algorithm, from: u64, to: u64) {
    for n in from..to {
        algo.update(&Batches::nth(n).batch()).expect("update");
    }
}

/// Every tensor of every group as bits, plus the scalars.
fn fingerprint(state: &AlgorithmState) -> BTreeMap<String, Vec<u32>> {
    let mut out = BTreeMap::new();
    for (group, tensors) in &state.groups {
        for (name, t) in tensors {
            let bits: Vec<u32> = match t.dtype() {
                alsac_common::nets::candle::DType::U32 => t
                    .flatten_all()
                    .expect("flat")
                    .to_vec1::<u32>()
                    .expect("u32"),
                _ => t
                    .flatten_all()
                    .expect("flat")
                    .to_vec1::<f32>()
                    .expect("f32")
                    .iter()
                    .map(|v| v.to_bits())
                    .collect(),
            };
            out.insert(format!("{group}/{name}"), bits);
        }
    }
    out.insert(
        "updates".into(),
        vec![(state.updates >> 32) as u32, state.updates as u32],
    );
    out.insert(
        "rng".into(),
        state
            .rng
            .iter()
            .flat_map(|w| [(w >> 32) as u32, *w as u32])
            .collect(),
    );
    out.insert(
        "log_alpha".into(),
        state
            .log_alpha
            .map(|a| vec![a.to_bits()])
            .unwrap_or_default(),
    );
    out
}

/// A group's tensors, in name order, as one vector.
fn values(group: &HashMap<String, Tensor>) -> Vec<f32> {
    let mut names: Vec<&String> = group.keys().collect();
    names.sort();
    names
        .into_iter()
        .flat_map(|n| {
            group[n]
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("f32")
        })
        .collect()
}

fn save(dir: &Path, algo: &dyn Algorithm, keep: usize) -> std::path::PathBuf {
    let state = algo.state().expect("state");
    let counters = BTreeMap::from([("sampled_transitions".to_string(), 7u64)]);
    checkpoint::save(dir, &state, 42, &counters, keep).expect("save")
}

#[test]
fn a_checkpoint_round_trip_is_bit_exact() {
    for kind in [AlgorithmKind::Sac, AlgorithmKind::Td3] {
        let dir = tempfile::tempdir().expect("tmp");
        let mut a = build(&learner(kind), &nets(vec![16, 16]), 3).expect("build");
        train(a.as_mut(), 0, 5);
        let path = save(dir.path(), a.as_ref(), 3);
        let back = checkpoint::read(&path).expect("read");
        assert_eq!(back.manifest.updates, 5);
        assert_eq!(back.manifest.nets_hash, 42);
        assert_eq!(back.manifest.counters["sampled_transitions"], 7);
        let before = fingerprint(&a.state().expect("state"));
        assert_eq!(before, fingerprint(&back.state), "{kind:?}: read back");
        let mut b = build(&learner(kind), &nets(vec![16, 16]), 99).expect("build");
        assert_ne!(before, fingerprint(&b.state().expect("state")));
        b.restore(&back.state).expect("restore");
        assert_eq!(
            before,
            fingerprint(&b.state().expect("state")),
            "{kind:?}: restored"
        );
    }
}

/// With and without an averaged actor (`learner.actor_average`, begun at update 4: the
/// interruption at 7 falls inside it), on both SAC engines and TD3.
#[test]
fn an_interrupted_and_resumed_learner_matches_an_uninterrupted_one() {
    let cases = [
        (AlgorithmKind::Sac, LearnerEngine::Fused),
        (AlgorithmKind::Sac, LearnerEngine::Candle),
        (AlgorithmKind::Td3, LearnerEngine::Candle),
    ]
    .into_iter()
    .flat_map(|(k, e)| [(k, e, None), (k, e, Some((4, 0.0))), (k, e, Some((4, 0.3)))]);
    for (kind, engine, average) in cases {
        let learner_cfg = |kind| LearnerConfig {
            actor_average: average.map(|(from_update, tau)| ActorAverage { from_update, tau }),
            engine,
            ..learner(kind)
        };
        let dir = tempfile::tempdir().expect("tmp");
        let mut whole = build(&learner_cfg(kind), &nets(vec![16, 16]), 5).expect("build");
        train(whole.as_mut(), 0, 20);
        let groups = whole.state().expect("state").groups;
        assert_eq!(
            groups.contains_key("actor_average"),
            average.is_some(),
            "{kind:?} {average:?}: the state holds an average exactly when one is configured"
        );
        if average.is_some() {
            assert_ne!(
                values(&groups["actor_average"]),
                values(&groups["actor"]),
                "{kind:?} {average:?}: the average is the online actor"
            );
        }

        let mut first = build(&learner_cfg(kind), &nets(vec![16, 16]), 5).expect("build");
        train(first.as_mut(), 0, 7); // an odd count: TD3 is between actor updates
        save(dir.path(), first.as_ref(), 3);
        drop(first);
        let mut config = RunConfig {
            learner: learner_cfg(kind),
            nets: nets(vec![16, 16]),
            ..RunConfig::default()
        };
        config.run.seed = 1234; // a fresh learner would start elsewhere: the checkpoint decides
        let (mut resumed, from, warnings) = prepare(&config, dir.path()).expect("prepare");
        assert!(from.is_some() && warnings.is_empty());
        assert_eq!(resumed.updates(), 7, "{kind:?}: the counter continues");
        train(resumed.as_mut(), 7, 20);
        assert_eq!(
            fingerprint(&whole.state().expect("state")),
            fingerprint(&resumed.state().expect("state")),
            "{kind:?} {engine:?} {average:?}: resumed weights, targets, optimiser, RNG or \
             average differ from uninterrupted ones"
        );
    }
}

/// `[learner.actor_average]` added to a run on resume begins the average at the next update
/// (as a run that began it there), and removed on resume drops it with a warning.
#[test]
fn an_average_added_on_resume_begins_there_and_one_removed_is_dropped_with_a_warning() {
    let averaged = |from_update| LearnerConfig {
        actor_average: Some(ActorAverage {
            from_update,
            tau: 0.0,
        }),
        ..learner(AlgorithmKind::Sac)
    };
    let resume = |dir: &Path, learner: LearnerConfig| {
        let config = RunConfig {
            learner,
            nets: nets(vec![16, 16]),
            ..RunConfig::default()
        };
        prepare(&config, dir).expect("prepare")
    };
    let mut whole = build(&averaged(8), &nets(vec![16, 16]), 5).expect("build");
    train(whole.as_mut(), 0, 20);

    let dir = tempfile::tempdir().expect("tmp");
    let mut first = build(&learner(AlgorithmKind::Sac), &nets(vec![16, 16]), 5).expect("build");
    train(first.as_mut(), 0, 7);
    save(dir.path(), first.as_ref(), 3);
    let (mut resumed, _, warnings) = resume(dir.path(), averaged(4));
    assert!(warnings.is_empty(), "{warnings:?}");
    train(resumed.as_mut(), 7, 20);
    assert_eq!(
        fingerprint(&whole.state().expect("state")),
        fingerprint(&resumed.state().expect("state")),
        "an average added at update 7 is the mean of the actors from update 8 on"
    );

    let dir = tempfile::tempdir().expect("tmp");
    save(dir.path(), whole.as_ref(), 3);
    let (plain, _, warnings) = resume(dir.path(), learner(AlgorithmKind::Sac));
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("averaged actor is dropped")),
        "{warnings:?}"
    );
    assert!(!plain
        .state()
        .expect("state")
        .groups
        .contains_key("actor_average"));
}

#[test]
fn a_checkpoint_of_another_shape_names_the_tensor_and_both_shapes() {
    let dir = tempfile::tempdir().expect("tmp");
    let a = build(&learner(AlgorithmKind::Sac), &nets(vec![16, 16]), 3).expect("build");
    save(dir.path(), a.as_ref(), 3);
    let mut config = RunConfig {
        learner: learner(AlgorithmKind::Sac),
        nets: nets(vec![24, 16]),
        ..RunConfig::default()
    };
    let err = match prepare(&config, dir.path()) {
        Err(e) => e,
        Ok(_) => panic!("a checkpoint of another shape was accepted"),
    };
    assert!(matches!(err, LearnerError::Restore { .. }), "{err}");
    let text = err.to_string();
    // Names sort "trunk.0.bias" first: the first parameter whose shape differs.
    assert!(text.contains("\"trunk.0.bias\""), "{text}");
    assert!(text.contains("[16]") && text.contains("[24]"), "{text}");
    assert!(text.contains("ckpt-000000000000"), "{text}");

    // And another algorithm's checkpoint is refused too.
    config.nets = nets(vec![16, 16]);
    config.learner = learner(AlgorithmKind::Td3);
    let err = prepare(&config, dir.path()).err().expect("refused");
    assert!(err.to_string().contains("sac"), "{err}");
}

#[test]
fn a_truncated_newest_checkpoint_is_skipped_with_a_warning() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut a = build(&learner(AlgorithmKind::Sac), &nets(vec![16, 16]), 3).expect("build");
    train(a.as_mut(), 0, 2);
    save(dir.path(), a.as_ref(), 3);
    let good = fingerprint(&a.state().expect("state"));
    train(a.as_mut(), 2, 4);
    let newest = save(dir.path(), a.as_ref(), 3);
    let file = newest.join("critics.safetensors");
    let len = std::fs::metadata(&file).expect("meta").len();
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&file)
        .expect("open");
    f.set_len(len / 2).expect("truncate");

    let (found, warnings) = checkpoint::newest(dir.path()).expect("newest");
    let found = found.expect("the previous checkpoint");
    assert_eq!(found.manifest.updates, 2);
    assert_eq!(fingerprint(&found.state), good);
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(warnings[0].contains("truncated"), "{warnings:?}");
    assert!(warnings[0].contains("critics.safetensors"), "{warnings:?}");
}

#[test]
fn an_incomplete_checkpoint_is_ignored_and_only_the_newest_are_kept() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut a = build(&learner(AlgorithmKind::Td3), &nets(vec![16, 16]), 3).expect("build");
    for n in 0..5 {
        train(a.as_mut(), n, n + 1);
        save(dir.path(), a.as_ref(), 3);
    }
    let kept: Vec<u64> = checkpoint::list(dir.path())
        .expect("list")
        .iter()
        .map(|(u, _)| *u)
        .collect();
    assert_eq!(kept, vec![5, 4, 3]);
    // A crash between rename and marker: the folder is there, the marker is not.
    let incomplete = dir.path().join(checkpoint::folder_name(9));
    std::fs::create_dir(&incomplete).expect("mkdir");
    std::fs::write(incomplete.join("manifest.json"), b"{").expect("write");
    let (found, warnings) = checkpoint::newest(dir.path()).expect("newest");
    assert_eq!(found.expect("one").manifest.updates, 5);
    assert!(warnings.is_empty(), "{warnings:?}");
    // Damaged manifest with a marker: skipped with a warning naming it.
    std::fs::write(incomplete.join("COMPLETE"), b"0\n").expect("marker");
    let (found, warnings) = checkpoint::newest(dir.path()).expect("newest");
    assert_eq!(found.expect("one").manifest.updates, 5);
    assert!(warnings[0].contains("manifest"), "{warnings:?}");
}
