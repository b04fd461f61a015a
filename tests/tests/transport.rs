//! The transport between real processes: no loss, no leaks across runs, recovery after SIGKILL.

use std::time::{Duration, Instant};

use alsac_common::transport::Transport;
use alsac_common::wire::ActorId;
use alsac_launch::probe::{probe_transport, SubscribeReport};
use alsac_tests::{probe, run_id, Proc};

const WAIT: Duration = Duration::from_secs(60);

/// Drains `t`'s transitions until `n` arrived from `sender` (or the wait runs out).
fn receive_from(
    subscriber: &mut alsac_common::transport::TransitionsSubscriber,
    sender: ActorId,
    n: u64,
) -> u64 {
    let start = Instant::now();
    let mut got = 0;
    while got < n && start.elapsed() < WAIT {
        subscriber
            .drain(usize::MAX, |_, batch| {
                got += batch.iter().filter(|t| t.actor == sender).count() as u64;
            })
            .expect("drain");
        std::thread::sleep(Duration::from_micros(200));
    }
    got
}

#[test]
fn first_burst_is_not_lost_when_the_publisher_starts_first() {
    let run = run_id("burst1");
    // The publisher starts before any subscriber exists and sends 10,000 single transitions.
    let mut publisher = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--batch",
            "1",
        ])
        .expect("probe"),
    )
    .expect("publisher starts");
    std::thread::sleep(Duration::from_millis(300));
    let subscriber = Proc::spawn(
        probe(&[
            "subscribe",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--timeout-secs",
            "60",
        ])
        .expect("probe"),
    )
    .expect("subscriber starts");
    assert_eq!(
        subscriber.json(WAIT).expect("subscribed")["subscribed"],
        true
    );
    let report: SubscribeReport =
        serde_json::from_value(subscriber.json(WAIT).expect("report")).expect("report parses");
    assert_eq!(report.received, 10_000, "{report:?}");
    assert_eq!(report.out_of_order, 0, "{report:?}");
    assert_eq!(report.rejected, 0, "{report:?}");
    assert_eq!(publisher.wait(WAIT).expect("publisher exits"), Some(0));
}

#[test]
fn burst_into_an_idle_subscriber_is_not_lost() {
    let run = run_id("burst2");
    let transport = probe_transport(run.as_str(), "idle-sub").expect("transport");
    let mut subscriber = transport.transitions_subscriber().expect("subscriber");
    // The subscriber exists but does not receive while the other process bursts: iceoryx2
    // would drop everything past the buffer (256) until the subscriber connects.
    let mut publisher = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--batch",
            "1",
            "--sender",
            "3",
        ])
        .expect("probe"),
    )
    .expect("publisher starts");
    std::thread::sleep(Duration::from_millis(500));
    let mut steps = Vec::with_capacity(10_000);
    let start = Instant::now();
    while steps.len() < 10_000 && start.elapsed() < WAIT {
        subscriber
            .drain(usize::MAX, |h, batch| {
                assert_eq!(h.sender.0, 3);
                steps.extend(batch.iter().map(|t| t.step));
            })
            .expect("drain");
    }
    assert_eq!(steps.len(), 10_000, "every transition arrives");
    assert!(
        steps.iter().enumerate().all(|(i, s)| *s as usize == i),
        "in order"
    );
    assert_eq!(publisher.wait(WAIT).expect("publisher exits"), Some(0));
}

#[test]
fn batches_of_64_cross_without_loss() {
    let run = run_id("batch64");
    let subscriber = Proc::spawn(
        probe(&[
            "subscribe",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--senders",
            "2",
        ])
        .expect("probe"),
    )
    .expect("subscriber starts");
    assert_eq!(
        subscriber.json(WAIT).expect("subscribed")["subscribed"],
        true
    );
    let mut a = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--batch",
            "64",
            "--sender",
            "0",
        ])
        .expect("probe"),
    )
    .expect("publisher a");
    let mut b = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--count",
            "10000",
            "--batch",
            "64",
            "--sender",
            "1",
        ])
        .expect("probe"),
    )
    .expect("publisher b");
    let report: SubscribeReport =
        serde_json::from_value(subscriber.json(WAIT).expect("report")).expect("report parses");
    assert_eq!(report.received, 20_000, "{report:?}");
    assert_eq!(report.per_sender.get(&0), Some(&10_000));
    assert_eq!(report.per_sender.get(&1), Some(&10_000));
    assert_eq!(report.out_of_order, 0, "{report:?}");
    assert_eq!(a.wait(WAIT).expect("a exits"), Some(0));
    assert_eq!(b.wait(WAIT).expect("b exits"), Some(0));
}

#[test]
fn a_killed_publisher_is_replaced_and_cleaned_up() {
    let run = run_id("sigkill");
    let transport: Transport = probe_transport(run.as_str(), "kill-sub").expect("transport");
    let mut subscriber = transport.transitions_subscriber().expect("subscriber");

    let mut first =
        Proc::spawn(probe(&["linger", "--run", run.as_str(), "--sender", "0"]).expect("probe"))
            .expect("first publisher");
    assert_eq!(first.json(WAIT).expect("ready")["ready"], true);
    assert_eq!(receive_from(&mut subscriber, ActorId(0), 10), 10);
    first.kill().expect("SIGKILL and reap");
    // Nobody has told the service yet: the dead publisher still counts.
    assert_eq!(subscriber.publishers(), 1);

    let mut second = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run.as_str(),
            "--sender",
            "0",
            "--count",
            "1000",
            "--batch",
            "10",
        ])
        .expect("probe"),
    )
    .expect("second publisher");
    assert_eq!(receive_from(&mut subscriber, ActorId(0), 1000), 1000);
    assert_eq!(second.wait(WAIT).expect("second exits"), Some(0));

    // The dead node is gone once someone cleans up (the new process may already have).
    let report = transport.cleanup_dead_nodes();
    assert_eq!(report.failed, 0);
    let start = Instant::now();
    while subscriber.publishers() > 0 && start.elapsed() < WAIT {
        transport.cleanup_dead_nodes();
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(
        subscriber.publishers(),
        0,
        "the dead publisher was cleaned up"
    );
}

#[test]
fn two_runs_do_not_see_each_other() {
    let run_a = run_id("iso-a");
    let run_b = run_id("iso-b");
    let transport_a = probe_transport(run_a.as_str(), "iso-sub-a").expect("transport a");
    let transport_b = probe_transport(run_b.as_str(), "iso-sub-b").expect("transport b");
    let mut sub_a = transport_a.transitions_subscriber().expect("subscriber a");
    let mut sub_b = transport_b.transitions_subscriber().expect("subscriber b");
    let mut publisher = Proc::spawn(
        probe(&[
            "publish",
            "--run",
            run_a.as_str(),
            "--count",
            "1000",
            "--batch",
            "10",
        ])
        .expect("probe"),
    )
    .expect("publisher");
    assert_eq!(receive_from(&mut sub_a, ActorId(0), 1000), 1000);
    assert_eq!(publisher.wait(WAIT).expect("exits"), Some(0));
    let mut leaked = 0;
    sub_b
        .drain(usize::MAX, |_, batch| leaked += batch.len())
        .expect("drain b");
    assert_eq!(leaked, 0, "run b received run a's transitions");
    assert_eq!(sub_b.publishers(), 0, "run b sees no publisher of run a");
}

#[test]
fn sample_requests_cross_processes() {
    let run = run_id("samples");
    let server = Proc::spawn(
        probe(&[
            "serve-samples",
            "--run",
            run.as_str(),
            "--history",
            "4",
            "--requests",
            "21",
        ])
        .expect("probe"),
    )
    .expect("server starts");
    assert_eq!(server.json(WAIT).expect("serving")["serving"], true);
    let transport = probe_transport(run.as_str(), "samples-client").expect("transport");
    let mut client = transport
        .sample_client(alsac_common::wire::SenderId::LEARNER)
        .expect("client");
    for _ in 0..20 {
        let response = client
            .sample(
                256,
                1.0,
                Duration::ZERO,
                alsac_common::wire::PolicyVersion(0),
                WAIT,
            )
            .expect("answered");
        assert_eq!(response.status(), alsac_common::wire::SampleStatus::Ok);
        let batch = response.batch().expect("parses");
        assert_eq!(batch.layout.history_len, 4);
        assert_eq!(batch.states.len(), 256 * 5 * 30);
        // The probe fills states with 0, 1, 2, ... and keys with the item index.
        assert_eq!(batch.states[12_345], 12_345.0);
        assert_eq!(batch.keys[255], 255);
    }
    let bad = client
        .sample(
            0,
            1.0,
            Duration::ZERO,
            alsac_common::wire::PolicyVersion(0),
            WAIT,
        )
        .expect("answered");
    assert_eq!(bad.status(), alsac_common::wire::SampleStatus::BadRequest);
}
