//! The replay server as a real process: actor processes insert, a client samples, counts add up.

use std::process::Command;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::wire::{PolicyVersion, SampleStatus, SenderId};
use alsac_launch::probe::probe_transport;
use alsac_tests::{binary, probe, run_id, Proc};

const WAIT: Duration = Duration::from_secs(60);

fn spawn_replay(
    run: &alsac_common::RunId,
    config_path: &std::path::Path,
    dir: &std::path::Path,
) -> Proc {
    let mut cmd = Command::new(binary("alsac-replay", "alsac-replay").expect("binary"));
    cmd.args(["--run", run.as_str(), "--config"])
        .arg(config_path)
        .arg("--snapshot-dir")
        .arg(dir.join("replay"));
    Proc::spawn(cmd).expect("replay starts")
}

fn wait_for_inserted(
    stats: &mut alsac_common::transport::ReplayStatsSubscriber,
    n: u64,
) -> alsac_common::wire::ReplayStats {
    let start = Instant::now();
    loop {
        if let Some((_, s)) = stats.latest().expect("stats") {
            if s.inserted_total >= n {
                return s;
            }
        }
        assert!(start.elapsed() < WAIT, "fewer than {n} inserted");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_sigkilled_server_loses_nothing_with_the_append_log() {
    let run = run_id("replay-log");
    let dir = std::env::temp_dir().join(format!("alsac-{run}"));
    std::fs::create_dir_all(&dir).expect("dir");
    let mut config = RunConfig::default();
    config.run.actors = 4;
    config.replay.capacity = 50_000;
    config.replay.min_size = 100;
    config.replay.snapshot_interval_secs = 0;
    config.replay.samples_per_insert = 0.0; // inserts first, samples after: no limiter
    config.replay.append_log = true;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, config.to_toml_string().expect("toml")).expect("write config");

    let mut replay = spawn_replay(&run, &config_path, &dir);
    let transport = probe_transport(run.as_str(), "replay-log-client").expect("transport");
    let mut stats = transport.replay_stats_subscriber().expect("stats");
    let mut actor = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "5000",
            "--batch",
            "64",
        ])
        .expect("probe"),
    )
    .expect("actor");
    assert_eq!(actor.wait(WAIT).expect("actor exits"), Some(0));
    wait_for_inserted(&mut stats, 5_000);
    replay.kill().expect("SIGKILL");
    transport.cleanup_dead_nodes();

    // No snapshot was ever written: everything comes back from the log.
    let mut replay = spawn_replay(&run, &config_path, &dir);
    let mut client = transport.sample_client(SenderId::LEARNER).expect("client");
    let r = client
        .sample(64, 1.0, Duration::ZERO, PolicyVersion(0), WAIT)
        .expect("answered");
    assert_eq!(r.status(), SampleStatus::Ok);
    assert_eq!(
        r.header().table_size,
        5_000,
        "all 5000 restored from the log"
    );
    drop(r);
    let mut actor = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "1000",
            "--batch",
            "64",
            "--sender",
            "1",
        ])
        .expect("probe"),
    )
    .expect("actor");
    assert_eq!(actor.wait(WAIT).expect("actor exits"), Some(0));
    wait_for_inserted(&mut stats, 6_000);
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(replay.pid() as i32, libc::SIGTERM);
    }
    let report = replay.json(WAIT).expect("final report");
    assert_eq!(report["inserted"], 6_000);
    assert_eq!(report["size"], 6_000);
    assert_eq!(replay.wait(WAIT).expect("replay exits"), Some(0));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn two_actor_processes_insert_a_client_samples_and_the_counts_add_up() {
    let run = run_id("replay-e2e");
    let dir = std::env::temp_dir().join(format!("alsac-{run}"));
    std::fs::create_dir_all(&dir).expect("dir");
    // The probes' topology (4 actors) with a small table.
    let mut config = RunConfig::default();
    config.run.actors = 4;
    config.replay.capacity = 50_000;
    config.replay.min_size = 1_000;
    config.replay.snapshot_interval_secs = 0;
    config.replay.samples_per_insert = 0.0; // inserts first, samples after: no limiter
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, config.to_toml_string().expect("toml")).expect("write config");

    let mut replay = spawn_replay(&run, &config_path, &dir);

    let mut actors: Vec<Proc> = (0..2)
        .map(|id| {
            Proc::spawn(
                probe(&[
                    "publish",
                    "--run",
                    run.as_str(),
                    "--count",
                    "5000",
                    "--batch",
                    "64",
                    "--sender",
                    &id.to_string(),
                ])
                .expect("probe"),
            )
            .expect("actor starts")
        })
        .collect();

    let transport = probe_transport(run.as_str(), "replay-e2e-client").expect("transport");
    let mut stats = transport.replay_stats_subscriber().expect("stats");
    let mut client = transport.sample_client(SenderId::LEARNER).expect("client");
    let start = Instant::now();
    let mut inserted = 0;
    while inserted < 10_000 {
        assert!(start.elapsed() < WAIT, "only {inserted} of 10000 inserted");
        if let Some((_, s)) = stats.latest().expect("stats") {
            inserted = s.inserted_total;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    for actor in &mut actors {
        assert_eq!(actor.wait(WAIT).expect("actor exits"), Some(0));
    }
    let mut sampled = 0;
    let mut seen_senders = std::collections::BTreeSet::new();
    for _ in 0..20 {
        let r = client
            .sample(256, 1.0, Duration::ZERO, PolicyVersion(0), WAIT)
            .expect("answered");
        assert_eq!(r.status(), SampleStatus::Ok);
        assert_eq!(r.header().table_size, 10_000);
        let b = r.batch().expect("columns");
        assert!(b.keys.iter().all(|k| *k < 10_000));
        // The probe's obs[0] is its step index, 0..5000, for both senders.
        let k = b.layout.history_len;
        for i in 0..256 {
            let s = b.states[(i * (k + 1) + k - 1) * 30];
            assert!((0.0..5000.0).contains(&s));
            seen_senders.insert(b.keys[i] % 2);
        }
        sampled += 256;
    }
    // SIGTERM: the server snapshots and reports its counts.
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(replay.pid() as i32, libc::SIGTERM);
    }
    let report = replay.json(WAIT).expect("final report");
    assert_eq!(report["inserted"], 10_000);
    assert_eq!(report["size"], 10_000);
    assert_eq!(report["sampled"], sampled);
    assert_eq!(report["rejected_wire"], 0);
    assert_eq!(replay.wait(WAIT).expect("replay exits"), Some(0));
    assert_eq!(
        std::fs::read_dir(dir.join("replay"))
            .expect("snapshot dir")
            .count(),
        1,
        "the final snapshot was written"
    );
    std::fs::remove_dir_all(&dir).ok();
}
