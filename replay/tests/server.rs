//! The replay server's loop, run on a thread of the test: inserts, bad input, sample answers,
//! the rate limiter, statistics and restore from the final snapshot.

use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{
    ActorId, EnvId, EpisodeId, Header, MessageKind, PolicyVersion, SampleStatus, SenderId,
    Transition, WIRE_VERSION,
};
use alsac_common::{RunId, Shutdown};
use alsac_replay::server::{run, ReplayReport, ReplaySettings};

fn unique(stem: &str) -> RunId {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .subsec_nanos();
    RunId::new(&format!("{stem}-{}-{nanos:x}", std::process::id())).expect("id")
}

fn small_config() -> RunConfig {
    let mut c = RunConfig::default();
    c.replay.capacity = 5_000;
    c.replay.min_size = 500;
    c.replay.snapshot_interval_secs = 0;
    // Inserts without a learner: the limiter (its own tests) would hold them at min_size.
    c.replay.samples_per_insert = 0.0;
    c.nets.history_len = 3;
    c.transport.send_timeout_secs = 10;
    c
}

fn transition(step: u32) -> Transition {
    let mut t = Transition {
        actor: ActorId(0),
        env: EnvId(0),
        episode: EpisodeId(step as u64 / 50),
        step: step % 50,
        truncated: u8::from(step % 50 == 49),
        ..Transition::default()
    };
    t.obs[0] = step as f32;
    t
}

struct Server {
    shutdown: Shutdown,
    thread: std::thread::JoinHandle<ReplayReport>,
}

fn start(run_id: &RunId, config: &RunConfig, dir: &std::path::Path) -> Server {
    let shutdown = Shutdown::new();
    let settings = ReplaySettings {
        run: run_id.clone(),
        config: config.clone(),
        snapshot_dir: dir.to_path_buf(),
    };
    let s = shutdown.clone();
    let thread = std::thread::spawn(move || run(settings, s).expect("server runs"));
    Server { shutdown, thread }
}

impl Server {
    fn stop(self) -> ReplayReport {
        self.shutdown.trigger();
        self.thread.join().expect("server thread")
    }
}

fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn serves_counts_rejects_and_restores() {
    let run_id = unique("rsrv");
    let dir = std::env::temp_dir().join(format!("alsac-rsrv-{}", run_id));
    let config = small_config();
    let server = start(&run_id, &config, &dir);

    let transport = Transport::connect(
        &run_id,
        Topology::new(&config),
        Duration::from_secs(10),
        "rsrv-test",
    )
    .expect("transport");
    let mut publisher = transport
        .transitions_publisher(SenderId::actor(ActorId(0)))
        .expect("publisher");
    let mut client = transport.sample_client(SenderId::LEARNER).expect("client");
    let mut stats = transport.replay_stats_subscriber().expect("stats");
    let ask = |client: &mut alsac_common::transport::SampleClient, b: u32| {
        client
            .sample(
                b,
                1.0,
                Duration::ZERO,
                PolicyVersion(0),
                Duration::from_secs(30),
            )
            .expect("answered")
    };

    // Before the minimum size: "not ready", with the sizes.
    publisher
        .publish(&(0..100).map(transition).collect::<Vec<_>>())
        .expect("sent");
    let r = ask(&mut client, 32);
    assert_eq!(r.status(), SampleStatus::NotReady);
    assert_eq!(r.header().min_size, 500);
    drop(r);

    // NaN and wrong-version messages are dropped and counted.
    let mut bad = transition(100);
    bad.next_obs[3] = f32::NAN;
    publisher.publish(&[bad, bad, bad]).expect("sent");
    let mut old = Header::new(MessageKind::Transitions, SenderId(0), 99, PolicyVersion(0));
    old.wire_version = WIRE_VERSION + 1;
    publisher.send_raw(old, &[transition(100)]).expect("sent");
    for chunk in (100..1000).collect::<Vec<u32>>().chunks(64) {
        let batch: Vec<Transition> = chunk.iter().map(|s| transition(*s)).collect();
        publisher.publish(&batch).expect("sent");
    }

    let mut latest = None;
    wait_until("stats showing 1000 inserts", || {
        if let Some((_, s)) = stats.latest().expect("stats") {
            latest = Some(s);
        }
        latest.is_some_and(|s| s.inserted_total == 1000)
    });
    let s = latest.expect("stats");
    assert_eq!(s.size, 1000);
    assert_eq!(s.rejected_non_finite, 3);
    assert_eq!(s.rejected_wire, 1);

    let r = ask(&mut client, 256);
    assert_eq!(r.status(), SampleStatus::Ok);
    let batch = r.batch().expect("columns");
    assert_eq!(batch.layout.history_len, 3);
    assert!(batch.keys.iter().all(|k| *k < 1000));
    drop(r);
    let r = ask(&mut client, 6_000);
    assert_eq!(
        r.status(),
        SampleStatus::BadRequest,
        "larger than the capacity"
    );
    drop(r);
    let r = ask(&mut client, 2_000);
    assert_eq!(
        r.status(),
        SampleStatus::NotReady,
        "larger than what the table holds"
    );
    assert_eq!(r.header().table_size, 1000);
    drop(r);

    let report = server.stop();
    assert_eq!(report.inserted, 1000);
    assert_eq!(report.sampled, 256);
    assert_eq!(report.rejected_non_finite, 3);
    assert!(report.final_snapshot.is_some());

    // A new server on the same directory restores what the old one held.
    let server = start(&run_id, &config, &dir);
    let r = ask(&mut client, 64);
    assert_eq!(
        r.status(),
        SampleStatus::Ok,
        "restored table serves at once"
    );
    assert_eq!(r.header().table_size, 1000);
    drop(r);
    let report = server.stop();
    assert!(report.restored_from.is_some());
    assert_eq!(report.inserted, 1000);
    assert_eq!(report.sampled, 256 + 64);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_rate_limiter_holds_the_learner_to_the_ratio() {
    let run_id = unique("rrate");
    let dir = std::env::temp_dir().join(format!("alsac-rrate-{}", run_id));
    let mut config = small_config();
    config.replay.min_size = 100;
    config.replay.samples_per_insert = 2.0;
    config.replay.samples_per_insert_error_buffer = 256.0;
    let server = start(&run_id, &config, &dir);
    let transport = Transport::connect(
        &run_id,
        Topology::new(&config),
        Duration::from_secs(10),
        "rrate-test",
    )
    .expect("transport");
    let mut publisher = transport
        .transitions_publisher(SenderId::actor(ActorId(0)))
        .expect("publisher");
    let mut client = transport.sample_client(SenderId::LEARNER).expect("client");

    let mut inserted = 0u32;
    let mut sampled = 0u64;
    let mut limited = 0;
    for _round in 0..40 {
        let batch: Vec<Transition> = (inserted..inserted + 50).map(transition).collect();
        publisher.publish(&batch).expect("sent");
        inserted += 50;
        // A greedy learner: asks until told to wait.
        loop {
            let r = client
                .sample(
                    32,
                    1.0,
                    Duration::from_millis(20),
                    PolicyVersion(0),
                    Duration::from_secs(30),
                )
                .expect("answered");
            match r.status() {
                SampleStatus::Ok => sampled += 32,
                SampleStatus::RateLimited => {
                    limited += 1;
                    break;
                }
                SampleStatus::NotReady => break,
                SampleStatus::BadRequest => panic!("bad request"),
            }
        }
    }
    let report = server.stop();
    assert!(limited > 0, "the greedy learner was held back");
    let allowed = 2.0 * report.inserted as f64 - 2.0 * 100.0 + 256.0;
    assert!(
        sampled as f64 <= allowed + 32.0,
        "sampled {sampled} > allowed {allowed}"
    );
    assert!(
        sampled as f64 >= allowed - 256.0 - 64.0,
        "sampled {sampled} far below {allowed}"
    );
    assert_eq!(report.sampled, sampled);
    std::fs::remove_dir_all(&dir).ok();
}
