//! The replay table's public behaviour: windows through the sampling path, sampler statistics,
//! importance weights and snapshots.

use alsac_common::config::{ReplayConfig, SamplerKind};
use alsac_common::wire::{
    ActorId, BatchLayout, EnvId, EpisodeId, OwnedBatch, PriorityUpdate, Transition, ACTION_DIM,
    OBS_DIM,
};
use alsac_replay::snapshot;
use alsac_replay::ReplayTable;

/// A transition that names itself: obs = (actor, env, episode, step, ...), next_obs step + 1.
fn tagged(actor: u32, env: u32, episode: u64, step: u32, last: bool) -> Transition {
    let mut t = Transition {
        actor: ActorId(actor),
        env: EnvId(env),
        episode: EpisodeId(episode),
        step,
        truncated: u8::from(last),
        // Every third step collides, so the cost column is checked like the others.
        cost: u8::from(step % 3 == 1),
        reward: step as f32,
        ..Transition::default()
    };
    t.obs[..4].copy_from_slice(&[actor as f32, env as f32, episode as f32, step as f32]);
    t.next_obs[..4].copy_from_slice(&[actor as f32, env as f32, episode as f32, step as f32 + 1.0]);
    t
}

fn config(capacity: u64, sampler: SamplerKind) -> ReplayConfig {
    ReplayConfig {
        capacity,
        min_size: 1,
        sampler,
        priority_exponent: 1.0,
        ..ReplayConfig::default()
    }
}

/// Owned columns of `batch_size` windows of K = `history_len`.
fn batch(batch_size: usize, history_len: usize) -> OwnedBatch {
    OwnedBatch::zeroed(BatchLayout {
        batch_size,
        history_len,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    })
}

#[test]
fn sampled_windows_never_mix_episodes_or_actors() {
    let mut replay = ReplayTable::new(&config(500, SamplerKind::Uniform), 256, 1).expect("table");
    // Three actors, two envs each, episodes of 7 steps, interleaved step by step; the table
    // wraps around, so some predecessors are evicted.
    for episode in 0..6u64 {
        for step in 0..7u32 {
            for actor in 0..3 {
                for env in 0..2 {
                    replay.insert(&tagged(actor, env, episode, step, step == 6));
                }
            }
        }
    }
    let k = 4;
    let mut batch = batch(256, k);
    for _ in 0..20 {
        let cols = batch.view_mut();
        replay.sample_into(cols, 1.0);
        let cols = batch.view_mut();
        for i in 0..256 {
            let states = &cols.states[i * (k + 1) * OBS_DIM..(i + 1) * (k + 1) * OBS_DIM];
            let mask = &cols.mask[i * (k + 1)..(i + 1) * (k + 1)];
            let last = &states[k * OBS_DIM..k * OBS_DIM + 4];
            let current = &states[(k - 1) * OBS_DIM..(k - 1) * OBS_DIM + 4];
            assert_eq!(mask[k], 1.0);
            assert_eq!(mask[k - 1], 1.0);
            // s_{t+1} follows s_t in the same stream and episode.
            assert_eq!(&last[..3], &current[..3]);
            assert_eq!(last[3], current[3] + 1.0);
            assert_eq!(cols.rewards[i], current[3], "reward belongs to step t");
            assert_eq!(cols.truncations[i] == 1.0, current[3] == 6.0);
            assert_eq!(
                cols.costs[i] == 1.0,
                current[3] as u32 % 3 == 1,
                "cost of step t"
            );
            for j in 0..k - 1 {
                let s = &states[j * OBS_DIM..j * OBS_DIM + 4];
                if mask[j] == 1.0 {
                    assert_eq!(&s[..3], &current[..3], "same actor, env and episode");
                    assert_eq!(s[3], current[3] - (k - 1 - j) as f32, "consecutive steps");
                    assert_eq!(mask[j + 1], 1.0, "padding only before the start");
                } else {
                    assert!(s.iter().all(|v| *v == 0.0), "padding is zero");
                }
            }
            // Padding only where the episode (or the kept history) begins.
            let real = mask[..k].iter().filter(|m| **m == 1.0).count();
            assert!(real as f32 <= current[3] + 1.0);
        }
    }
}

fn chi_square(counts: &[u64], expected: &[f64]) -> f64 {
    counts
        .iter()
        .zip(expected)
        .map(|(c, e)| (*c as f64 - e).powi(2) / e)
        .sum()
}

#[test]
fn uniform_sampling_is_uniform() {
    let n = 100;
    let mut replay = ReplayTable::new(&config(n, SamplerKind::Uniform), 256, 7).expect("table");
    for step in 0..n as u32 {
        replay.insert(&tagged(0, 0, 0, step, false));
    }
    let mut counts = vec![0u64; n as usize];
    let mut batch = batch(256, 1);
    for _ in 0..400 {
        replay.sample_into(batch.view_mut(), 1.0);
        let cols = batch.view_mut();
        for key in cols.keys.iter() {
            counts[*key as usize] += 1;
        }
        assert!(cols.weights.iter().all(|w| *w == 1.0));
    }
    let total: u64 = counts.iter().sum();
    let expected = vec![total as f64 / n as f64; n as usize];
    // 99 degrees of freedom: the 99.9% quantile is 148.2.
    let chi2 = chi_square(&counts, &expected);
    assert!(chi2 < 148.2, "chi-square {chi2}");
    // A sampler that only ever picked the newest half would be nowhere near.
    let mut skewed = vec![0u64; n as usize];
    for (i, c) in skewed.iter_mut().enumerate().skip(50) {
        *c = counts[i] * 2;
    }
    assert!(chi_square(&skewed, &expected) > 1000.0);
}

#[test]
fn prioritized_sampling_follows_priorities_and_weights_match_the_formula() {
    let n = 50usize;
    let mut cfg = config(64, SamplerKind::Prioritized);
    cfg.priority_exponent = 0.7;
    let alpha = 0.7f64;
    let mut replay = ReplayTable::new(&cfg, 256, 11).expect("table");
    let mut keys = Vec::new();
    for step in 0..n as u32 {
        keys.push(
            replay
                .insert(&tagged(0, 0, 0, step, false))
                .expect("finite"),
        );
    }
    let updates: Vec<PriorityUpdate> = keys
        .iter()
        .map(|k| PriorityUpdate {
            key: *k,
            priority: (*k + 1) as f32,
            reserved: 0,
        })
        .collect();
    assert_eq!(replay.update_priorities(&updates), n);

    let scaled: Vec<f64> = (0..n).map(|i| ((i + 1) as f64).powf(alpha)).collect();
    let total: f64 = scaled.iter().sum();
    let beta = 0.4;
    let min_p = scaled[0] / total;
    let max_w = (n as f64 * min_p).powf(-beta);

    let mut counts = vec![0u64; n];
    let mut batch = batch(256, 1);
    for _ in 0..400 {
        replay.sample_into(batch.view_mut(), beta);
        let cols = batch.view_mut();
        for (key, w) in cols.keys.iter().zip(cols.weights.iter()) {
            let i = *key as usize;
            counts[i] += 1;
            let p = scaled[i] / total;
            let expected_w = (n as f64 * p).powf(-beta) / max_w;
            assert!(
                (*w as f64 - expected_w).abs() < 1e-5,
                "weight {w} vs {expected_w}"
            );
        }
    }
    let drawn: u64 = counts.iter().sum();
    let expected: Vec<f64> = scaled.iter().map(|s| s / total * drawn as f64).collect();
    // 49 degrees of freedom: the 99.9% quantile is 85.4. Stratified sampling is tighter still.
    let chi2 = chi_square(&counts, &expected);
    assert!(chi2 < 85.4, "chi-square {chi2}");
    // Uniform counts would fail the same test.
    let flat = vec![drawn / n as u64; n];
    assert!(chi_square(&flat, &expected) > 1000.0);
}

#[test]
fn stale_priority_updates_are_ignored() {
    let mut replay = ReplayTable::new(&config(4, SamplerKind::Prioritized), 256, 3).expect("table");
    for step in 0..6 {
        replay.insert(&tagged(0, 0, 0, step, false));
    }
    // Keys 0 and 1 were evicted; their slots now hold keys 4 and 5.
    let applied = replay.update_priorities(&[
        PriorityUpdate {
            key: 0,
            priority: 1e6,
            reserved: 0,
        },
        PriorityUpdate {
            key: 5,
            priority: 2.0,
            reserved: 0,
        },
    ]);
    assert_eq!(applied, 1);
}

#[test]
fn non_finite_transitions_are_dropped_and_counted() {
    let mut replay = ReplayTable::new(&config(10, SamplerKind::Uniform), 256, 3).expect("table");
    let mut bad = tagged(0, 0, 0, 0, false);
    bad.obs[5] = f32::NAN;
    assert_eq!(replay.insert(&bad), None);
    let mut inf = tagged(0, 0, 0, 0, false);
    inf.reward = f32::INFINITY;
    assert_eq!(replay.insert(&inf), None);
    assert_eq!(replay.rejected_non_finite, 2);
    assert!(replay.is_empty());
}

fn filled(sampler: SamplerKind, items: u32) -> ReplayTable {
    filled_with(sampler, items, |t| t)
}

/// `filled`, each transition passed through `edit` first.
fn filled_with(
    sampler: SamplerKind,
    items: u32,
    edit: impl Fn(Transition) -> Transition,
) -> ReplayTable {
    let mut replay = ReplayTable::new(&config(1000, sampler), 256, 5).expect("table");
    for step in 0..items {
        replay.insert(&edit(tagged(
            step % 3,
            0,
            (step / 20) as u64,
            step % 20,
            step % 20 == 19,
        )));
    }
    let mut batch = batch(64, 2);
    replay.sample_into(batch.view_mut(), 0.5);
    if sampler == SamplerKind::Prioritized {
        replay.update_priorities(&[PriorityUpdate {
            key: 3,
            priority: 9.0,
            reserved: 0,
        }]);
    }
    replay
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("alsac-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn snapshot_round_trip_is_identical() {
    for (sampler, items) in [
        (SamplerKind::Uniform, 700),
        (SamplerKind::Prioritized, 700),
        (SamplerKind::Uniform, 2_345), // wrapped around
        (SamplerKind::Prioritized, 2_345),
    ] {
        let dir = temp_dir("snap");
        let replay = filled(sampler, items);
        snapshot::write(&dir, &replay).expect("written");
        let template = ReplayTable::new(&config(1000, sampler), 256, 99).expect("table");
        let restored = snapshot::restore(&dir, template).expect("restored");
        assert!(restored.from.is_some());
        assert_eq!(restored.replay, replay, "{sampler:?} {items}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// A format-1 snapshot (written before transitions carried a cost) made from a format-2 one:
/// version 1, and the costs column (after the truncations) cut out.
fn as_format_1(v2: &[u8], held: usize) -> Vec<u8> {
    let u64_at = |at: usize| u64::from_le_bytes(v2[at..at + 8].try_into().expect("8 bytes"));
    // Magic, version, capacity, inserted, 4 counters, 4 words of RNG, then the stream count.
    let streams = u64_at(8 + 4 + 8 + 8 + 32 + 32) as usize;
    let columns = 8 + 4 + 8 + 8 + 32 + 32 + 8 + streams * (4 + 4 + 8 + 4 + 8 + 1);
    let costs = columns + held * (4 * (2 * OBS_DIM + ACTION_DIM + 1) + 2);
    let mut v1 = v2[..v2.len() - 4].to_vec();
    assert_eq!(&v1[8..12], &2u32.to_le_bytes(), "a format-2 snapshot");
    v1[8..12].copy_from_slice(&1u32.to_le_bytes());
    v1.drain(costs..costs + held);
    let crc = crc32fast::hash(&v1);
    v1.extend_from_slice(&crc.to_le_bytes());
    v1
}

#[test]
fn a_format_1_snapshot_is_read_with_every_cost_zero() {
    for (sampler, items) in [
        (SamplerKind::Uniform, 700),
        (SamplerKind::Prioritized, 2_345),
    ] {
        let dir = temp_dir("snap-v1");
        let replay = filled(sampler, items);
        let path = snapshot::write(&dir, &replay).expect("written");
        let v2 = std::fs::read(&path).expect("read");
        std::fs::write(&path, as_format_1(&v2, items.min(1000) as usize)).expect("rewritten");
        let template = ReplayTable::new(&config(1000, sampler), 256, 99).expect("table");
        let restored = snapshot::restore(&dir, template).expect("restored");
        assert_eq!(restored.from.as_deref(), Some(path.as_path()));
        assert!(restored.skipped.is_empty(), "{:?}", restored.skipped);
        // Every column the same but the costs, which are all 0.
        let costless = filled_with(sampler, items, |t| Transition { cost: 0, ..t });
        assert_ne!(replay, costless, "the original has costs");
        assert_eq!(restored.replay, costless, "{sampler:?} {items}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn a_corrupt_newest_snapshot_is_skipped_and_only_two_are_kept() {
    let dir = temp_dir("corrupt");
    let mut replay = filled(SamplerKind::Uniform, 100);
    let first = snapshot::write(&dir, &replay).expect("first");
    replay.insert(&tagged(0, 0, 99, 0, false));
    let second = snapshot::write(&dir, &replay).expect("second");
    replay.insert(&tagged(0, 0, 99, 1, false));
    let third = snapshot::write(&dir, &replay).expect("third");
    assert!(!first.exists(), "only the last two are kept");
    assert_eq!(snapshot::list(&dir), vec![third.clone(), second.clone()]);

    // Truncate the newest: it is reported and the previous one is used.
    let bytes = std::fs::read(&third).expect("read");
    std::fs::write(&third, &bytes[..bytes.len() / 2]).expect("truncate");
    let template = ReplayTable::new(&config(1000, SamplerKind::Uniform), 256, 1).expect("table");
    let restored = snapshot::restore(&dir, template).expect("restored");
    assert_eq!(restored.from.as_deref(), Some(second.as_path()));
    assert_eq!(restored.skipped.len(), 1);
    assert!(
        restored.skipped[0].to_string().contains("checksum"),
        "{}",
        restored.skipped[0]
    );
    assert_eq!(restored.replay.table.inserted(), 101);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_snapshot_of_another_capacity_is_an_error_naming_the_field() {
    let dir = temp_dir("mismatch");
    snapshot::write(&dir, &filled(SamplerKind::Uniform, 10)).expect("written");
    let template = ReplayTable::new(&config(2000, SamplerKind::Uniform), 256, 1).expect("table");
    let err = snapshot::restore(&dir, template).expect_err("must not load");
    assert!(err.to_string().contains("replay.capacity"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The child half of the SIGKILL test: writes big snapshots in a loop until killed.
#[test]
fn snapshot_writer_child() {
    let Ok(dir) = std::env::var("ALSAC_SNAPSHOT_CHILD_DIR") else {
        return; // only runs as the child of the test below
    };
    let dir = std::path::PathBuf::from(dir);
    let mut replay =
        ReplayTable::new(&config(400_000, SamplerKind::Prioritized), 256, 5).expect("table");
    for step in 0..400_000u32 {
        replay.insert(&tagged(0, 0, (step / 100) as u64, step % 100, false));
    }
    loop {
        replay.insert(&tagged(1, 0, 0, 0, false));
        println!("writing");
        snapshot::write(&dir, &replay).expect("written");
    }
}

#[test]
fn sigkill_while_writing_leaves_a_valid_snapshot() {
    use std::io::{BufRead, BufReader};
    let dir = temp_dir("sigkill-snap");
    for delay_ms in [5u64, 60, 150] {
        let mut child = std::process::Command::new(std::env::current_exe().expect("exe"))
            .args([
                "--exact",
                "snapshot_writer_child",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("ALSAC_SNAPSHOT_CHILD_DIR", &dir)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("child starts");
        let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
        // Let it finish at least one snapshot, then kill it in the middle of another.
        let mut writes = 0;
        while writes < 2 {
            let line = lines.next().expect("child alive").expect("line");
            if line.contains("writing") {
                writes += 1;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().expect("SIGKILL");
        child.wait().expect("reaped");

        let template =
            ReplayTable::new(&config(400_000, SamplerKind::Prioritized), 256, 1).expect("table");
        let restored = snapshot::restore(&dir, template).expect("a snapshot loads");
        assert!(restored.from.is_some(), "a complete snapshot survives");
        assert!(restored.skipped.is_empty(), "{:?}", restored.skipped);
        assert!(restored.replay.table.inserted() > 400_000);
    }
    std::fs::remove_dir_all(&dir).ok();
}
