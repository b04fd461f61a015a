//! The decoder of everything a remote peer sends: round trips, every rejection by name, and
//! random and mutated samples (proptest), which must never panic and never decode into
//! something that was not sent.

use alsac_bridge::envelope::{
    decode, encode, encode_control, Ack, EnvelopeError, EnvelopeHeader, RemoteEpisode, RemoteKind,
    SegmentMeta, MAX_HEADER_BYTES,
};
use alsac_common::wire::{
    ActorId, PolicyVersion, RolloutSegment, RolloutSegmentMut, SegmentLayout, Transition,
    WIRE_VERSION,
};
use proptest::prelude::*;

const RUN: &str = "run-a";

fn transitions(actor: u32, n: usize) -> Vec<Transition> {
    (0..n)
        .map(|i| {
            let mut t = Transition {
                actor: ActorId(actor),
                step: i as u32,
                reward: i as f32 * 0.5 - 1.0,
                policy_version: PolicyVersion(7),
                ..Transition::default()
            };
            t.obs[3] = i as f32;
            t.next_obs[4] = -(i as f32);
            t.action = [0.1, -0.2, 0.3];
            t
        })
        .collect()
}

fn batch_envelope(actor: u32, batch: &[Transition]) -> Vec<u8> {
    let payload: &[u8] = bytemuck::cast_slice(batch);
    let mut h = EnvelopeHeader::new(RemoteKind::Transitions, RUN, 42, actor, payload);
    h.sequence = 3;
    h.policy_version = 7;
    encode(&h, payload)
}

#[test]
fn a_batch_of_transitions_round_trips_bit_for_bit() {
    let batch = transitions(5, 64);
    let bytes = batch_envelope(5, &batch);
    let env = decode(&bytes, RUN).expect("valid envelope");
    assert_eq!(env.header.kind, RemoteKind::Transitions);
    assert_eq!(
        (env.header.host, env.header.sequence, env.header.sender),
        (42, 3, 5)
    );
    assert_eq!(env.transitions().expect("valid transitions"), batch);
}

/// A PPO segment of `steps` steps (K = 1) whose every column is recognisable.
fn segment(steps: usize) -> (SegmentMeta, Vec<f32>) {
    let layout = SegmentLayout {
        steps,
        history_len: 1,
    };
    let mut floats = vec![0.0f32; layout.float_len()];
    let s = RolloutSegmentMut::split(layout, &mut floats).expect("layout");
    for (i, v) in s.states.iter_mut().enumerate() {
        *v = i as f32 * 0.01;
    }
    s.mask.fill(1.0);
    s.actions.fill(-0.25);
    for t in 0..steps {
        s.log_probs[t] = -1.5;
        s.values[t] = t as f32;
        s.rewards[t] = 0.5;
        s.costs[t] = f32::from(u8::from(t % 3 == 0));
    }
    s.truncated[steps - 1] = 1.0;
    let meta = SegmentMeta {
        env: 1,
        steps: steps as u32,
        history_len: 1,
        bootstrap_value: 2.5,
    };
    (meta, floats)
}

fn rollout_envelope(actor: u32, meta: &SegmentMeta, floats: &[f32]) -> Vec<u8> {
    let payload = meta.payload(floats);
    let mut h = EnvelopeHeader::new(RemoteKind::Rollout, RUN, 42, actor, &payload);
    h.sequence = 9;
    h.policy_version = 4;
    encode(&h, &payload)
}

#[test]
fn a_rollout_segment_round_trips_bit_for_bit_and_a_bad_one_is_named() {
    let (meta, floats) = segment(40);
    let bytes = rollout_envelope(2, &meta, &floats);
    let env = decode(&bytes, RUN).expect("valid envelope");
    let (got_meta, got) = env.rollout(1, 256).expect("a valid segment");
    assert_eq!((got_meta, &got), (meta, &floats));
    // Another K, or a longer segment than the run takes, is refused before any copy.
    let shape = |e: EnvelopeError| matches!(e, EnvelopeError::Payload { kind: RemoteKind::Rollout, ref reason } if reason.contains("T = 40"));
    assert!(shape(env.rollout(4, 256).expect_err("K 4")));
    assert!(shape(env.rollout(1, 32).expect_err("T > 32")));
    // A flag other than 0 or 1 is what the learner's own check refuses.
    let mut bad = floats.clone();
    let layout = SegmentLayout {
        steps: 40,
        history_len: 1,
    };
    RolloutSegmentMut::split(layout, &mut bad)
        .expect("layout")
        .terminals[3] = 0.5;
    let bytes = rollout_envelope(2, &meta, &bad);
    let err = decode(&bytes, RUN)
        .expect("framing")
        .rollout(1, 256)
        .expect_err("flag 0.5");
    assert!(err.to_string().contains("0 or 1"), "{err}");
    // Floats short of the shape.
    let bytes = rollout_envelope(2, &meta, &floats[..floats.len() - 1]);
    let err = decode(&bytes, RUN)
        .expect("framing")
        .rollout(1, 256)
        .expect_err("short");
    assert!(err.to_string().contains("its shape needs"), "{err}");
    // A transitions envelope is no segment.
    let bytes = batch_envelope(2, &transitions(2, 4));
    assert!(matches!(
        decode(&bytes, RUN).expect("framing").rollout(1, 256),
        Err(EnvelopeError::WrongKind { .. })
    ));
}

#[test]
fn episode_summaries_round_trip() {
    let episodes: Vec<RemoteEpisode> = (0..3)
        .map(|i| RemoteEpisode {
            actor: 2,
            env: i,
            episode: 10 + u64::from(i),
            episode_return: 12.5,
            success_rate: 0.9,
            safety_rate: 0.8,
            collision_steps: 20,
            length_steps: 100,
            final_distance_m: 0.03,
            diverged_resets: 0,
            policy_version: 99,
        })
        .collect();
    let payload = encode_control(&episodes);
    let h = EnvelopeHeader::new(RemoteKind::Episodes, RUN, 1, u32::MAX, &payload);
    let bytes = encode(&h, &payload);
    let env = decode(&bytes, RUN).expect("valid");
    assert_eq!(env.episodes().expect("valid summaries"), episodes);
    // The summary the learner host publishes keeps every field.
    let s = episodes[1].summary();
    assert_eq!(
        (s.actor.0, s.env.0, s.episode.0, s.length_steps),
        (2, 1, 11, 100)
    );
}

#[test]
fn each_kind_of_bad_envelope_is_rejected_by_name() {
    let batch = transitions(5, 4);
    let good = batch_envelope(5, &batch);

    assert!(matches!(
        decode(&good, "run-b"),
        Err(EnvelopeError::WrongRun { .. })
    ));
    assert!(matches!(
        decode(&good[..3], RUN),
        Err(EnvelopeError::Truncated { .. })
    ));
    let mut long = good.clone();
    long[..4].copy_from_slice(&(MAX_HEADER_BYTES as u32 + 1).to_le_bytes());
    assert!(matches!(
        decode(&long, RUN),
        Err(EnvelopeError::HeaderTooLong(_))
    ));

    let payload: &[u8] = bytemuck::cast_slice(&batch);
    let mut h = EnvelopeHeader::new(RemoteKind::Transitions, RUN, 42, 5, payload);
    h.magic ^= 1;
    assert!(matches!(
        decode(&encode(&h, payload), RUN),
        Err(EnvelopeError::BadMagic(_))
    ));
    let mut h = EnvelopeHeader::new(RemoteKind::Transitions, RUN, 42, 5, payload);
    h.wire_version = WIRE_VERSION + 1;
    assert!(matches!(
        decode(&encode(&h, payload), RUN),
        Err(EnvelopeError::Version { .. })
    ));

    // A flipped payload byte fails the checksum; a missing one the length.
    let mut flipped = good.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x40;
    assert!(matches!(
        decode(&flipped, RUN),
        Err(EnvelopeError::Checksum { .. })
    ));
    assert!(matches!(
        decode(&good[..good.len() - 1], RUN),
        Err(EnvelopeError::PayloadLength { .. })
    ));

    // Checked payloads: a NaN, another actor's transition, a partial transition, a flag or a
    // cost of 2.
    let mut nan = batch.clone();
    nan[1].obs[0] = f32::NAN;
    let mut other = batch.clone();
    other[2].actor = ActorId(6);
    let mut flag = batch.clone();
    flag[0].terminal = 2;
    let mut cost = batch.clone();
    cost[1].cost = 2;
    for bad in [nan, other, flag, cost] {
        let bytes = batch_envelope(5, &bad);
        let env = decode(&bytes, RUN).expect("framing is valid");
        assert!(matches!(
            env.transitions(),
            Err(EnvelopeError::Payload { .. })
        ));
    }
    let partial = &payload[..payload.len() - 1];
    let h = EnvelopeHeader::new(RemoteKind::Transitions, RUN, 42, 5, partial);
    let bytes = encode(&h, partial);
    assert!(matches!(
        decode(&bytes, RUN).expect("framing").transitions(),
        Err(EnvelopeError::Payload { .. })
    ));
    // A control message where transitions belong is the wrong kind.
    let ack = encode_control(&Ack::Stored);
    let h = EnvelopeHeader::new(RemoteKind::Weights, RUN, 42, 5, &ack);
    let bytes = encode(&h, &ack);
    assert!(matches!(
        decode(&bytes, RUN).expect("framing").transitions(),
        Err(EnvelopeError::WrongKind { .. })
    ));
}

/// Flips bits at the given places (each edit changes its byte), then cuts the envelope short.
fn mutate(bytes: &mut Vec<u8>, edits: &[(usize, u8)], cut: Option<usize>) {
    for &(at, v) in edits {
        let i = at % bytes.len();
        bytes[i] ^= v | 1;
    }
    if let Some(c) = cut {
        bytes.truncate(c % (bytes.len() + 1));
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2_000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2_048)) {
        if let Ok(env) = decode(&bytes, RUN) {
            let _ = env.transitions();
            let _ = env.episodes();
            let _ = env.rollout(1, 256);
        }
    }

    #[test]
    fn a_mutated_rollout_is_rejected_or_is_a_segment_the_learner_accepts(
        steps in 1usize..48,
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let (meta, floats) = segment(steps);
        let mut bytes = rollout_envelope(5, &meta, &floats);
        mutate(&mut bytes, &edits, cut);
        if let Ok(env) = decode(&bytes, RUN) {
            if let Ok((m, fs)) = env.rollout(1, 256) {
                let layout = SegmentLayout { steps: m.steps as usize, history_len: 1 };
                prop_assert_eq!(fs.len(), layout.float_len());
                let seg = RolloutSegment::parse_checked(layout, &fs).expect("its own layout");
                prop_assert!(fs.iter().all(|v| v.is_finite()) && m.bootstrap_value.is_finite());
                prop_assert!(seg.terminals.iter().chain(seg.costs).all(|v| *v == 0.0 || *v == 1.0));
            }
        }
    }

    #[test]
    fn a_mutated_envelope_is_rejected_or_decodes_to_what_it_says(
        n in 1usize..32,
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let batch = transitions(3, n);
        let mut bytes = batch_envelope(3, &batch);
        mutate(&mut bytes, &edits, cut);
        // Whatever passes the checks is self-consistent: the checksum holds and every
        // transition is of the header's actor and finite.
        if let Ok(env) = decode(&bytes, RUN) {
            prop_assert_eq!(crc32fast::hash(env.payload), env.header.crc32);
            if let Ok(ts) = env.transitions() {
                prop_assert!(ts.iter().all(|t| t.actor.0 == env.header.sender));
                prop_assert!(ts.iter().all(|t| t.reward.is_finite()));
            }
        }
    }

    #[test]
    fn a_header_announcing_a_huge_payload_allocates_nothing(len in any::<u64>()) {
        let mut h = EnvelopeHeader::new(RemoteKind::Transitions, RUN, 1, 1, &[]);
        h.payload_len = len;
        let bytes = encode(&h, &[0u8; 16]);
        prop_assert!(decode(&bytes, RUN).is_err());
    }
}
