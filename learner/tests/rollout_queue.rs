//! PPO's rollout queue: a whole iteration is handed over once, in arrival order; a stale
//! segment is dropped and counted, on arrival and after an update; a malformed one is refused
//! and counted; nothing is used twice.

use alsac_common::wire::{
    ActorId, EnvId, Header, MessageKind, PolicyVersion, RolloutHeader, RolloutSegmentMut,
    SegmentLayout, SenderId, WireError,
};
use alsac_learner::rollout_queue::{Offer, QueueCounters, Rollout, RolloutQueue};

const T: usize = 4;
const K: usize = 2;

fn segment(version: u64, env: u32, reward: f32) -> (RolloutHeader, Vec<f32>) {
    let layout = SegmentLayout {
        steps: T,
        history_len: K,
    };
    let mut floats = vec![0.0f32; layout.float_len()];
    let s = RolloutSegmentMut::split(layout, &mut floats).expect("split");
    s.rewards.fill(reward);
    s.mask.fill(1.0);
    s.truncated[T - 1] = 1.0;
    s.next_values[T - 1] = 0.5;
    s.costs[1] = 1.0;
    let header = RolloutHeader {
        header: Header::new(
            MessageKind::RolloutSegment,
            SenderId(env),
            0,
            PolicyVersion(version),
        ),
        actor: ActorId(0),
        env: EnvId(env),
        steps: T as u32,
        history_len: K as u32,
        bootstrap_value: reward * 10.0,
        reserved: 0,
    };
    (header, floats)
}

#[test]
fn an_iteration_is_handed_over_once_in_arrival_order() {
    let mut q = RolloutQueue::new(T, K, 1, QueueCounters::default());
    for env in 0..3 {
        let (h, f) = segment(5, env, env as f32);
        assert_eq!(q.offer(&h, &f, 5), Offer::Queued);
    }
    let mut out = Rollout::default();
    assert!(
        !q.take(4, &mut out),
        "three segments are not an iteration of four"
    );
    assert_eq!(q.len(), 3, "a failed take leaves the queue alone");
    assert!(q.take(2, &mut out));
    assert_eq!((out.segments, out.steps, out.history_len), (2, T, K));
    assert_eq!(out.rewards, vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
    assert_eq!(out.bootstrap, vec![0.0, 10.0]);
    assert_eq!(out.costs, vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
    assert_eq!(out.versions, vec![5, 5]);
    out.batch().check().expect("a whole batch");
    assert_eq!(q.len(), 1);
    assert_eq!(
        q.counters,
        QueueCounters {
            received: 3,
            used: 2,
            stale: 0,
            rejected: 0
        }
    );
}

#[test]
fn stale_segments_are_dropped_and_counted_on_arrival_and_after_an_update() {
    let mut q = RolloutQueue::new(T, K, 1, QueueCounters::default());
    let (old, f) = segment(3, 0, 1.0);
    assert_eq!(q.offer(&old, &f, 5), Offer::Stale { version: 3 });
    let (lagging, f2) = segment(4, 1, 1.0);
    assert_eq!(q.offer(&lagging, &f2, 5), Offer::Queued, "lag 1 is allowed");
    let (fresh, f3) = segment(5, 2, 2.0);
    assert_eq!(q.offer(&fresh, &f3, 5), Offer::Queued);
    // The learner moves on to version 6: the version-4 segment is now two behind.
    assert_eq!(q.drop_stale(6), 1);
    let mut out = Rollout::default();
    assert!(q.take(1, &mut out));
    assert_eq!(out.versions, vec![5]);
    assert_eq!(q.counters.stale, 2);
    assert_eq!(q.counters.used, 1);
    assert!(q.is_empty());
}

#[test]
fn malformed_segments_are_refused_and_counted() {
    let mut q = RolloutQueue::new(T, K, 1, QueueCounters::default());
    let (mut h, f) = segment(0, 0, 1.0);
    h.steps = (T + 1) as u32;
    assert!(matches!(
        q.offer(&h, &f, 0),
        Offer::Rejected(WireError::BadShape { .. })
    ));
    let (h, mut f) = segment(0, 0, 1.0);
    f[3] = f32::NAN;
    assert!(matches!(
        q.offer(&h, &f, 0),
        Offer::Rejected(WireError::NonFinite { .. })
    ));
    let (h, f) = segment(0, 0, 1.0);
    assert!(matches!(
        q.offer(&h, &f[1..], 0),
        Offer::Rejected(WireError::BadLength { .. })
    ));
    let (mut h, f) = segment(0, 0, 1.0);
    h.header.kind = MessageKind::Transitions as u16;
    assert!(matches!(
        q.offer(&h, &f, 0),
        Offer::Rejected(WireError::WrongKind { .. })
    ));
    let (h, mut f) = segment(0, 0, 1.0);
    let layout = SegmentLayout {
        steps: T,
        history_len: K,
    };
    RolloutSegmentMut::split(layout, &mut f)
        .expect("split")
        .terminals[0] = 0.5;
    assert!(matches!(
        q.offer(&h, &f, 0),
        Offer::Rejected(WireError::NonFinite { .. })
    ));
    let (h, mut f) = segment(0, 0, 1.0);
    RolloutSegmentMut::split(layout, &mut f)
        .expect("split")
        .costs[2] = 2.0;
    assert!(
        matches!(
            q.offer(&h, &f, 0),
            Offer::Rejected(WireError::NonFinite { .. })
        ),
        "a cost other than 0 or 1"
    );
    assert_eq!(q.counters.rejected, 6);
    assert_eq!(q.counters.received, 6);
    assert!(q.is_empty());
}
