//! An actor host's bridge: its actors' batches out, the learner's weights in.
//!
//! Locally it stands where the replay server and the learner would: it subscribes to the
//! host's `transitions` (PPO: `rollouts`, one segment per envelope) and `episodes` services
//! and publishes into its `weights` service. The
//! local batches waiting in a row from one actor go to the learner host together, as one
//! envelope of at most [`COALESCE_TRANSITIONS`] in one zenoh query on `up/<host>`
//! ([`crate::keys`]) (it never waits to fill one), and that envelope stays in the window until
//! the learner host acknowledges it as stored (or as a duplicate).
//! At most `remote.window_batches` envelopes are in the window: with no credit left the bridge takes
//! nothing more from the local queues, they fill, and the local actors block on their sends,
//! exactly as they block behind a local replay's rate limiter. A batch without an answer
//! within `remote.ack_timeout_ms` (the link is down, the learner host is away) is sent again,
//! with the same sequence number, until it is acknowledged; the learner host stores it once.
//!
//! The learner host's `Stop` (its run reached its budget) writes `stopped_marker`; the actor
//! host's launcher then stops its actors, then this bridge. A SIGTERM ends it after the batches
//! still queued locally are sent and acknowledged (at most `FLUSH_SECS`), and a `Done` tells the
//! learner host that nothing more comes from this host.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use alsac_common::config::{AlgorithmKind, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::PolicyVersion;
use alsac_common::{RunId, Shutdown};
use serde::Serialize;
use zenoh::bytes::ZBytes;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::Reply;
use zenoh::{Session, Wait};

use crate::envelope::{
    decode, decode_control, encode, encode_control, Ack, EnvelopeHeader, RemoteEpisode, RemoteKind,
    SegmentMeta, MAX_EPISODES,
};
use crate::keys::Keys;
use crate::session::{open, Side};
use crate::BridgeError;

/// At most this many transitions go in one envelope (see `coalesce`); 512 are 147 KB.
pub const COALESCE_TRANSITIONS: usize = 512;

/// How long a stopping bridge keeps sending what its actors left queued.
pub const FLUSH_SECS: u64 = 10;

/// What an actor host's bridge needs.
#[derive(Debug, Clone)]
pub struct ConnectSettings {
    /// The learner host's run (its key expressions and envelopes).
    pub remote_run: RunId,
    /// This host's own run id (its iceoryx2 services, apart from any local run).
    pub local_run: RunId,
    /// The run's config, as the learner host sent it.
    pub config: RunConfig,
    /// The learner host's endpoint.
    pub endpoint: String,
    /// Written when the learner host says its run has ended.
    pub stopped_marker: PathBuf,
    /// The ledger of what was taken and acknowledged ([`crate::ledger`]), if kept.
    pub ledger: Option<PathBuf>,
}

/// What an actor host's bridge did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ConnectReport {
    /// The learner host's endpoint.
    pub endpoint: String,
    /// Batches taken from the local services and sent (each counted once).
    pub batches_sent: u64,
    /// Transitions in those batches (PPO: env steps of the rollout segments).
    pub transitions_sent: u64,
    /// PPO's rollout segments sent (one per batch).
    pub segments_sent: u64,
    /// Episode summaries sent.
    pub episodes_sent: u64,
    /// Batches the learner host acknowledged as stored.
    pub acknowledged: u64,
    /// Batches it acknowledged as already stored (a resend whose first copy got in).
    pub duplicates: u64,
    /// Sends again after a timeout or a lost link.
    pub resent: u64,
    /// Batches the learner host refused (not sent again).
    pub rejected: u64,
    /// The newest refusal's reason.
    pub last_rejection: Option<String>,
    /// Weights versions received and published locally.
    pub weights_received: u64,
    /// Weights samples refused (another run, malformed).
    pub weights_rejected: u64,
    /// Batches still unacknowledged at the end (lost if the learner host never got them).
    pub unacknowledged_at_exit: u64,
    /// True when the learner host ended the run.
    pub stopped_by_learner: bool,
    /// Whether the learner host acknowledged this host's `Done`.
    pub done_acknowledged: bool,
}

/// One batch in the window.
struct InFlight {
    payload: ZBytes,
    kind: RemoteKind,
    /// Transitions (PPO: segment steps) in it (0 for episode summaries).
    transitions: u64,
    replies: Option<FifoChannelHandler<Reply>>,
    sent: Instant,
    retry_at: Option<Instant>,
}

/// Runs the bridge until `shutdown` (then flushes) or the learner host's stop.
pub fn run(settings: ConnectSettings, shutdown: &Shutdown) -> Result<ConnectReport, BridgeError> {
    let config = &settings.config;
    let keys = Keys::new(&settings.remote_run);
    let run_id = settings.remote_run.as_str().to_string();
    let session = open(Side::Connect, &settings.endpoint, &config.remote)?;
    let transport = Transport::connect(
        &settings.local_run,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "bridge",
    )?;
    let zerr = |what: &'static str| {
        move |e: zenoh::Error| BridgeError::Zenoh {
            what,
            message: e.to_string(),
        }
    };
    let mut transitions_in = transport.transitions_subscriber()?;
    // PPO's actors publish rollout segments instead of transitions.
    let mut rollouts_in = (config.learner.algorithm == AlgorithmKind::Ppo)
        .then(|| transport.rollouts_subscriber())
        .transpose()?;
    let mut episodes_in = transport.episodes_subscriber()?;
    let mut weights_out = transport.weights_publisher()?;
    let weights_sub = session
        .declare_subscriber(keys.weights())
        .wait()
        .map_err(zerr("subscribing to weights"))?;
    let stop_sub = session
        .declare_subscriber(keys.stop())
        .wait()
        .map_err(zerr("subscribing to the stop"))?;
    let window = config.remote.window_batches as usize;
    let ack_timeout = Duration::from_millis(config.remote.ack_timeout_ms);
    let host = crate::host_epoch();
    let up_key = keys.up(host);
    let mut report = ConnectReport {
        endpoint: settings.endpoint.clone(),
        ..ConnectReport::default()
    };
    let mut ledger = settings
        .ledger
        .as_deref()
        .map(crate::ledger::BridgeLedger::open)
        .transpose()?;
    let mut in_flight: VecDeque<InFlight> = VecDeque::new();
    let mut seq = 0u64;
    // PPO's first weights are version 0 (iterations done), SAC's the learner's update count.
    let mut newest_weights: Option<u64> = None;
    let mut weights_query: Option<(FifoChannelHandler<Reply>, Instant)> = None;
    let mut flush_deadline: Option<Instant> = None;
    // A local batch taken but not yet sent: it belonged to another actor or policy than the
    // envelope being filled, and starts the next one.
    let mut carry: Option<Pending> = None;

    let mut idle = crate::Idle::default();
    let mut connected_at = Instant::now();
    loop {
        // An actor that (re)starts after the newest weights were published gets them when the
        // publisher updates its connections (history 1): PPO's actors wait for them to collect.
        if connected_at.elapsed() >= Duration::from_millis(10) {
            weights_out.update_connections()?;
            connected_at = Instant::now();
        }
        if shutdown.is_triggered() && flush_deadline.is_none() {
            flush_deadline = Some(Instant::now() + Duration::from_secs(FLUSH_SECS));
        }
        let mut busy = false;
        // Weights: pushed ones, and the newest on request while none has come yet.
        // Payloads are kept as zenoh delivered them (`ZBytes` shares its buffers) and read in
        // place below: weights are megabytes, and a copy here would be one more per version.
        let mut samples: Vec<ZBytes> = Vec::new();
        while let Ok(Some(s)) = weights_sub.try_recv() {
            samples.push(s.payload().clone());
        }
        if newest_weights.is_none() {
            if let Some((replies, _)) = &weights_query {
                while let Ok(Some(r)) = replies.try_recv() {
                    if let Ok(s) = r.result() {
                        samples.push(s.payload().clone());
                    }
                }
            }
            if weights_query
                .as_ref()
                .is_none_or(|(_, at)| at.elapsed() >= ack_timeout)
            {
                weights_query = Some((
                    ask(&session, &keys.weights(), None, ack_timeout)?,
                    Instant::now(),
                ));
            }
        }
        for payload in samples {
            busy = true;
            let bytes = payload.to_bytes();
            match decode(&bytes, &run_id).and_then(|e| {
                e.expect(RemoteKind::Weights)?;
                Ok(e)
            }) {
                Ok(e) if newest_weights.is_none_or(|v| e.header.policy_version > v) => {
                    weights_out.publish(
                        PolicyVersion(e.header.policy_version),
                        e.header.nets_hash,
                        e.payload,
                    )?;
                    newest_weights = Some(e.header.policy_version);
                    report.weights_received += 1;
                }
                Ok(_) => {}
                Err(_) => report.weights_rejected += 1,
            }
        }
        if let Ok(Some(s)) = stop_sub.try_recv() {
            let bytes = s.payload().to_bytes();
            if decode(&bytes, &run_id).is_ok_and(|e| e.header.kind == RemoteKind::Stop) {
                // The launcher stops the actors, then this bridge, which sends what they left.
                report.stopped_by_learner = true;
                std::fs::write(&settings.stopped_marker, b"stopped by the learner host\n")
                    .map_err(|source| BridgeError::Io {
                        path: settings.stopped_marker.clone(),
                        source,
                    })?;
            }
        }
        // Acknowledgements, resends.
        let now = Instant::now();
        let mut i = 0;
        while i < in_flight.len() {
            let f = &mut in_flight[i];
            let answer = match &f.replies {
                Some(replies) => match replies.try_recv() {
                    Ok(Some(reply)) => Some(match reply.result() {
                        Ok(sample) => decode_control::<Ack>(&sample.payload().to_bytes())
                            .unwrap_or_else(|e| Ack::Rejected(format!("retry: bad ack: {e}"))),
                        // zenoh's own error replies (a timeout): the learner host refuses
                        // batches only with `Ack::Rejected`, so this one is sent again.
                        Err(e) => Ack::Rejected(format!(
                            "retry: {}",
                            String::from_utf8_lossy(&e.payload().to_bytes())
                        )),
                    }),
                    // Finalised without an answer (timeout, no route): send again soon.
                    Err(_) => Some(Ack::Rejected("retry: no answer".into())),
                    Ok(None) if now.duration_since(f.sent) > ack_timeout * 2 => {
                        Some(Ack::Rejected("retry: no answer".into()))
                    }
                    Ok(None) => None,
                },
                None => None,
            };
            match answer {
                Some(Ack::Stored) => {
                    if let Some(l) = ledger.as_mut() {
                        l.stored(f.transitions)?;
                    }
                    report.acknowledged += 1;
                    in_flight.remove(i);
                    busy = true;
                    continue;
                }
                Some(Ack::Duplicate) => {
                    if let Some(l) = ledger.as_mut() {
                        l.duplicate(f.transitions)?;
                    }
                    report.duplicates += 1;
                    in_flight.remove(i);
                    busy = true;
                    continue;
                }
                Some(Ack::Rejected(reason)) if reason.starts_with("retry:") => {
                    f.replies = None;
                    f.retry_at = Some(now + Duration::from_millis(100).min(ack_timeout));
                }
                Some(Ack::Rejected(reason)) => {
                    if let Some(l) = ledger.as_mut() {
                        l.rejected(f.transitions)?;
                    }
                    report.rejected += 1;
                    report.last_rejection = Some(format!("{:?}: {reason}", f.kind));
                    in_flight.remove(i);
                    continue;
                }
                None => {}
            }
            if f.replies.is_none() && f.retry_at.is_some_and(|t| now >= t) {
                f.replies = Some(ask(
                    &session,
                    &up_key,
                    Some(f.payload.clone()),
                    ack_timeout,
                )?);
                f.sent = now;
                f.retry_at = None;
                report.resent += 1;
            }
            i += 1;
        }
        // New batches while credits last: episodes first (few, small), then transitions.
        while in_flight.len() < window {
            let mut episodes: Vec<RemoteEpisode> = Vec::new();
            episodes_in.drain(MAX_EPISODES, |h, s| {
                episodes.push(RemoteEpisode::of(s, h.policy_version.0))
            })?;
            let (kind, sender, policy, payload, n) = if !episodes.is_empty() {
                let policy = episodes.iter().map(|e| e.policy_version).max().unwrap_or(0);
                let n = episodes.len();
                (
                    RemoteKind::Episodes,
                    u32::MAX,
                    policy,
                    encode_control(&episodes),
                    n,
                )
            } else if let Some(rollouts) = rollouts_in.as_mut() {
                // One segment per envelope (256 steps of the MLP's are 42 KB).
                let mut segment = None;
                rollouts.drain(1, |h, floats| {
                    let meta = SegmentMeta {
                        env: h.env.0,
                        steps: h.steps,
                        history_len: h.history_len,
                        bootstrap_value: h.bootstrap_value,
                    };
                    segment = Some((
                        h.actor.0,
                        h.header.policy_version.0,
                        meta.payload(floats),
                        h.steps as usize,
                    ));
                })?;
                let Some((actor, policy, bytes, steps)) = segment else {
                    break;
                };
                report.segments_sent += 1;
                (RemoteKind::Rollout, actor, policy, bytes, steps)
            } else {
                let Some(b) = coalesce(&mut transitions_in, &mut carry)? else {
                    break;
                };
                (RemoteKind::Transitions, b.actor, b.policy, b.bytes, b.n)
            };
            let mut h = EnvelopeHeader::new(kind, &run_id, host, sender, &payload);
            h.sequence = seq;
            h.policy_version = policy;
            seq += 1;
            let payload = ZBytes::from(encode(&h, &payload));
            let transitions = match kind {
                RemoteKind::Episodes => 0,
                _ => n as u64,
            };
            // In the ledger before it goes: a kill after the send finds it in the window.
            if let Some(l) = ledger.as_mut() {
                if transitions > 0 {
                    l.taken(transitions)?;
                }
            }
            let replies = ask(&session, &up_key, Some(payload.clone()), ack_timeout)?;
            report.batches_sent += 1;
            match kind {
                RemoteKind::Episodes => report.episodes_sent += n as u64,
                _ => report.transitions_sent += n as u64,
            }
            in_flight.push_back(InFlight {
                payload,
                kind,
                transitions,
                replies: Some(replies),
                sent: Instant::now(),
                retry_at: None,
            });
            busy = true;
        }
        if let Some(deadline) = flush_deadline {
            let local_empty = !busy && in_flight.is_empty() && carry.is_none();
            if local_empty || Instant::now() >= deadline {
                break;
            }
        }
        // Acknowledgements come within a round trip: wait for them at most 300 us.
        let cap = if in_flight.is_empty() {
            crate::Idle::MAX_US
        } else {
            300
        };
        idle.pass_at_most(busy, cap);
    }
    report.unacknowledged_at_exit = in_flight.len() as u64;
    if in_flight.is_empty() {
        // Tell the learner host nothing more comes from this host (it waits for that when its
        // run has ended).
        let h = EnvelopeHeader::new(RemoteKind::Done, &run_id, host, u32::MAX, &[]);
        let replies = ask(
            &session,
            &up_key,
            Some(ZBytes::from(encode(&h, &[]))),
            ack_timeout,
        )?;
        report.done_acknowledged = replies
            .recv_timeout(ack_timeout)
            .ok()
            .flatten()
            .is_some_and(|r| r.result().is_ok());
    }
    let _ = session.close().wait();
    Ok(report)
}

/// Sends one query (`payload` for a batch, none to ask for the newest weights).
fn ask(
    session: &Session,
    key: &str,
    payload: Option<ZBytes>,
    timeout: Duration,
) -> Result<FifoChannelHandler<Reply>, BridgeError> {
    let mut get = session.get(key).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    get.wait().map_err(|e| BridgeError::Zenoh {
        what: "sending a query",
        message: e.to_string(),
    })
}

/// Transitions of one actor and policy version, taken from the local service, to go as one
/// envelope.
struct Pending {
    policy: u64,
    actor: u32,
    bytes: Vec<u8>,
    n: usize,
}

/// Fills one envelope: the carried batch, then the local batches waiting behind it while they
/// come from the same actor with the same policy version, up to [`COALESCE_TRANSITIONS`]. It
/// never waits for more: a lone batch goes alone. One zenoh query and one acknowledgement
/// then carry several of the actors' batches (64 transitions each by default), which is what
/// a host-to-host rate of half a million transitions per second needs (`alsac bench hosts`).
fn coalesce(
    local: &mut alsac_common::transport::TransitionsSubscriber,
    carry: &mut Option<Pending>,
) -> Result<Option<Pending>, BridgeError> {
    let mut batch = carry.take();
    while batch.as_ref().is_none_or(|b| b.n < COALESCE_TRANSITIONS) {
        let mut more = false;
        local.drain(1, |h, items| {
            more = true;
            let (policy, actor) = (h.policy_version.0, items.first().map_or(0, |t| t.actor.0));
            match &mut batch {
                Some(b)
                    if b.policy == policy
                        && b.actor == actor
                        && b.n + items.len() <= COALESCE_TRANSITIONS =>
                {
                    b.bytes.extend_from_slice(bytemuck::cast_slice(items));
                    b.n += items.len();
                }
                Some(_) => {
                    *carry = Some(Pending {
                        policy,
                        actor,
                        bytes: bytemuck::cast_slice(items).to_vec(),
                        n: items.len(),
                    })
                }
                None => {
                    let mut bytes = Vec::with_capacity(
                        COALESCE_TRANSITIONS
                            * std::mem::size_of::<alsac_common::wire::Transition>(),
                    );
                    bytes.extend_from_slice(bytemuck::cast_slice(items));
                    batch = Some(Pending {
                        policy,
                        actor,
                        bytes,
                        n: items.len(),
                    });
                }
            }
        })?;
        if !more || carry.is_some() {
            break;
        }
    }
    Ok(batch)
}
