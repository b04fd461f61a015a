//! The transport within one process: header checks, rejections and request/response.

use std::time::Duration;

use alsac_common::config::RunConfig;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{
    ActorId, BatchLayout, Header, MessageKind, PolicyVersion, SampleStatus, SenderId, Transition,
    WireError, ACTION_DIM, OBS_DIM, WIRE_MAGIC, WIRE_VERSION,
};
use alsac_common::RunId;

fn unique_run(stem: &str) -> RunId {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock after 1970")
        .subsec_nanos();
    RunId::new(&format!("{stem}-{}-{nanos:x}", std::process::id())).expect("valid id")
}

fn transport(run: &RunId, process: &str) -> Transport {
    Transport::connect(
        run,
        Topology::new(&RunConfig::default()),
        Duration::from_secs(5),
        process,
    )
    .expect("transport opens")
}

#[test]
fn wrong_magic_and_version_are_rejected_and_counted() {
    let run = unique_run("wire");
    let t = transport(&run, "wire-test");
    let mut subscriber = t.transitions_subscriber().expect("subscriber");
    let mut publisher = t
        .transitions_publisher(SenderId::actor(ActorId(1)))
        .expect("publisher");
    let batch = [Transition::default(); 3];

    let mut bad_magic = Header::new(MessageKind::Transitions, SenderId(1), 0, PolicyVersion(0));
    bad_magic.magic = !WIRE_MAGIC;
    publisher.send_raw(bad_magic, &batch).expect("sent");
    let mut old = Header::new(MessageKind::Transitions, SenderId(1), 1, PolicyVersion(0));
    old.wire_version = WIRE_VERSION + 1;
    publisher.send_raw(old, &batch).expect("sent");
    publisher.publish(&batch).expect("sent");

    let mut accepted = Vec::new();
    let taken = subscriber
        .drain(usize::MAX, |h, b| accepted.push((*h, b.len())))
        .expect("drained");
    assert_eq!(taken, 1, "only the well-formed message is handed on");
    assert_eq!(accepted[0].1, 3);
    assert_eq!(subscriber.rejected(), 2);
    assert!(matches!(
        subscriber.last_rejection(),
        Some(WireError::VersionMismatch { .. })
    ));
}

#[test]
fn sample_request_round_trip_carries_named_columns() {
    let run = unique_run("rr");
    let t = transport(&run, "rr-test");
    let mut server = t.sample_server().expect("server");
    let mut client = t.sample_client(SenderId::LEARNER).expect("client");
    let pending = client
        .request(4, 0.5, Duration::ZERO, PolicyVersion(3))
        .expect("request sent");
    let active = loop {
        if let Some(a) = server.receive().expect("receive") {
            break a;
        }
    };
    assert_eq!(active.request().batch_size, 4);
    assert_eq!(active.request().beta, 0.5);
    let layout = BatchLayout {
        batch_size: 4,
        history_len: 2,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    };
    server
        .respond_batch(active, layout, 100, 10, PolicyVersion(0), |cols| {
            cols.keys.copy_from_slice(&[7, 8, 9, u64::MAX]);
            cols.rewards.copy_from_slice(&[1.0, 2.0, 3.0, 4.0]);
            cols.states[cols.states.len() - 1] = 42.0;
        })
        .expect("responded");
    let response = loop {
        if let Some(r) = pending.try_receive().expect("receive") {
            break r;
        }
    };
    assert_eq!(response.status(), SampleStatus::Ok);
    assert_eq!(response.header().table_size, 100);
    let batch = response.batch().expect("parses");
    assert_eq!(batch.keys, &[7, 8, 9, u64::MAX]);
    assert_eq!(batch.rewards, &[1.0, 2.0, 3.0, 4.0]);
    assert_eq!(*batch.states.last().expect("non-empty"), 42.0);
}

#[test]
fn large_sample_batches_fit() {
    let run = unique_run("rrbig");
    let t = transport(&run, "rrbig-test");
    let mut server = t.sample_server().expect("server");
    let mut client = t.sample_client(SenderId::LEARNER).expect("client");
    let pending = client
        .request(256, 1.0, Duration::ZERO, PolicyVersion(0))
        .expect("request sent");
    let active = loop {
        if let Some(a) = server.receive().expect("receive") {
            break a;
        }
    };
    let layout = BatchLayout {
        batch_size: 256,
        history_len: 4,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
    };
    server
        .respond_batch(active, layout, 1000, 10, PolicyVersion(0), |cols| {
            cols.weights.fill(0.5)
        })
        .expect("responded");
    let response = loop {
        if let Some(r) = pending.try_receive().expect("receive") {
            break r;
        }
    };
    let batch = response.batch().expect("parses");
    assert_eq!(batch.states.len(), 256 * 5 * OBS_DIM);
    assert!(batch.weights.iter().all(|w| *w == 0.5));
}

#[test]
fn bad_requests_are_answered_with_a_status() {
    let run = unique_run("rrbad");
    let t = transport(&run, "rrbad-test");
    let mut server = t.sample_server().expect("server");
    let mut client = t.sample_client(SenderId::LEARNER).expect("client");
    let pending = client
        .request(0, 1.0, Duration::ZERO, PolicyVersion(0))
        .expect("request sent");
    let active = loop {
        if let Some(a) = server.receive().expect("receive") {
            break a;
        }
    };
    server
        .respond_status(active, SampleStatus::NotReady, 5, 10)
        .expect("responded");
    let response = loop {
        if let Some(r) = pending.try_receive().expect("receive") {
            break r;
        }
    };
    assert_eq!(response.status(), SampleStatus::NotReady);
    assert_eq!(response.header().min_size, 10);
}

#[test]
fn a_slow_reader_takes_from_every_publisher_in_turn() {
    // Two actors fill their queues (8 batches each, the default) before the reader takes
    // anything; the reader then takes one batch at a time, as the replay server does behind
    // its rate limiter. iceoryx2 alone would hand out the first publisher's 8 first.
    let run = unique_run("fair");
    let t = transport(&run, "fair-test");
    let mut subscriber = t.transitions_subscriber().expect("subscriber");
    let mut a = t
        .transitions_publisher(SenderId::actor(ActorId(0)))
        .expect("publisher a");
    let mut b = t
        .transitions_publisher(SenderId::actor(ActorId(1)))
        .expect("publisher b");
    let queue = RunConfig::default().transport.transitions_buffer as usize;
    for p in [&mut a, &mut b] {
        p.update_connections().expect("connections");
    }
    subscriber.drain_fair(0, |_, _| {}).expect("connects");
    for _ in 0..queue {
        for (p, actor) in [(&mut a, 0), (&mut b, 1)] {
            let batch = [Transition {
                actor: ActorId(actor),
                ..Transition::default()
            }; 2];
            p.publish(&batch).expect("sent");
        }
    }
    let mut order = Vec::new();
    for _ in 0..2 * queue {
        let n = subscriber
            .drain_fair(1, |_, batch| order.push(batch[0].actor.0))
            .expect("drained");
        assert_eq!(n, 1, "one batch per call while both queues hold some");
    }
    assert_eq!(order.len(), 2 * queue);
    // Within the first half, both publishers were served, and neither ran more than the
    // borrow limit (4) ahead.
    let first = &order[..queue];
    let zeros = first.iter().filter(|&&x| x == 0).count();
    assert!(
        zeros >= queue / 2 - 2 && zeros <= queue / 2 + 2,
        "unfair order {order:?}"
    );
    assert_eq!(order.iter().filter(|&&x| x == 0).count(), queue);
}
