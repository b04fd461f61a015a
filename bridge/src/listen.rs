//! The learner host's bridge: remote batches in, weights out.
//!
//! One thread, one loop over three zenoh queryables and one iceoryx2 subscriber:
//! - `hello`: an actor host joins with its name and actor count and gets its block of actor
//!   ids (kept per name in `hosts_file` for the run's life, so a restarted host gets the same
//!   ids) and the run's config;
//! - `up/<host>`: one batch per query, decoded and checked ([`crate::envelope`]), dropped if its
//!   sequence number was already stored (by this process or an earlier one of the run:
//!   [`crate::stored`]), else published into the local `transitions` (PPO:
//!   `rollouts`; one publisher per remote actor id, as if the actor were local) or `episodes`
//!   service, and only then acknowledged. The publish blocks while the replay's rate limiter
//!   holds inserts back (PPO: while the learner's queue is full), so the acknowledgements stop
//!   and the actor hosts, out of credits, stop sending;
//! - `weights`: the newest weights, for a host that joins between two publications;
//! - the local `weights` service: each new version is put to every actor host.
//!
//! At the stop, if the launcher marked the run finished (`finished_marker`), a `Stop` goes to
//! the actor hosts, and the bridge goes on taking batches until every actor host that sent any
//! has said it is `Done` (its actors stopped and their last batches acknowledged), at most
//! [`DRAIN_SECS`]; the launcher stops the replay server and the learner only after that.
//! Otherwise (Ctrl-C, a kill) the actor hosts keep their batches and wait for the learner host
//! to come back.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::Duration;

use alsac_common::config::{AlgorithmKind, RunConfig};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::{
    EpisodesPublisher, RolloutsPublisher, TransitionsPublisher, Transport,
};
use alsac_common::wire::{ActorId, EnvId, PolicyVersion, SegmentLayout, SenderId, WIRE_VERSION};
use alsac_common::{RunId, Shutdown};
use serde::Serialize;
use zenoh::query::Query;
use zenoh::Wait;

use crate::envelope::{
    decode, decode_control, encode, encode_control, Ack, EnvelopeError, EnvelopeHeader, Hello,
    Join, RemoteKind,
};
use crate::keys::Keys;
use crate::session::{open, Side};
use crate::sliced::publish_sliced;
use crate::stored::Stored;
use crate::BridgeError;

/// What the learner host's bridge needs.
#[derive(Debug, Clone)]
pub struct ListenSettings {
    /// The run.
    pub run: RunId,
    /// Its config (with `remote.actors` > 0).
    pub config: RunConfig,
    /// The config file's text, sent to joining hosts.
    pub config_toml: String,
    /// `tcp/ADDR:PORT` or `tls/ADDR:PORT`.
    pub endpoint: String,
    /// Where the blocks of actor ids given to hosts are kept (JSON).
    pub hosts_file: PathBuf,
    /// A file the launcher creates when the run reached its budget.
    pub finished_marker: Option<PathBuf>,
}

/// What the learner host's bridge did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ListenReport {
    /// The endpoint it listened on.
    pub endpoint: String,
    /// Batch queries received (valid or not).
    pub batches_received: u64,
    /// Transitions published into the local services, by remote actor id (PPO: the env
    /// steps of its rollout segments).
    pub transitions_stored: BTreeMap<u32, u64>,
    /// PPO's rollout segments published into the local `rollouts` service.
    pub segments_stored: u64,
    /// Episode summaries published.
    pub episodes_stored: u64,
    /// Batches received again after they were stored (acknowledged, not stored).
    pub duplicates: u64,
    /// Batches rejected (another run or wire version, malformed, an actor id not granted).
    pub rejected: u64,
    /// The newest rejection's reason.
    pub last_rejection: Option<String>,
    /// Weights versions put to the actor hosts.
    pub weights_sent: u64,
    /// Hosts that joined: name -> their actor ids.
    pub hosts: BTreeMap<String, HostBlock>,
    /// Whether the stop was sent to the actor hosts.
    pub stop_sent: bool,
    /// Actor hosts that had not said they were done when the drain after the stop ended.
    pub hosts_not_done: u64,
}

/// How long a finished learner host waits for its actor hosts' last batches.
pub const DRAIN_SECS: u64 = 15;

/// Runs the bridge until `shutdown`.
pub fn run(settings: ListenSettings, shutdown: &Shutdown) -> Result<ListenReport, BridgeError> {
    let config = &settings.config;
    if config.remote.actors == 0 {
        return Err(BridgeError::Config(
            "remote.actors is 0: the learner host accepts no remote actor".into(),
        ));
    }
    let first_remote = config.run.actors;
    let keys = Keys::new(&settings.run);
    let session = open(Side::Listen, &settings.endpoint, &config.remote)?;
    let transport = Transport::connect(
        &settings.run,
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
    let hello_q = session
        .declare_queryable(keys.hello())
        .wait()
        .map_err(zerr("declaring the hello queryable"))?;
    let up_q = session
        .declare_queryable(keys.up_any())
        .wait()
        .map_err(zerr("declaring the batches queryable"))?;
    let weights_q = session
        .declare_queryable(keys.weights())
        .wait()
        .map_err(zerr("declaring the weights queryable"))?;
    let weights_out = session
        .declare_publisher(keys.weights())
        .wait()
        .map_err(zerr("declaring the weights publisher"))?;
    let mut weights_in = transport.weights_subscriber()?;
    let mut episodes_out = transport.episodes_publisher(SenderId::actor(ActorId(first_remote)))?;

    let mut report = ListenReport {
        endpoint: settings.endpoint.clone(),
        hosts: read_hosts(&settings.hosts_file)?,
        ..ListenReport::default()
    };
    let mut state = Inbound {
        run: settings.run.as_str().to_string(),
        granted: first_remote..first_remote + config.remote.actors,
        transitions: HashMap::new(),
        rollouts: HashMap::new(),
        segment_shape: (config.learner.algorithm == AlgorithmKind::Ppo).then_some(SegmentLayout {
            steps: config.ppo.segment_steps as usize,
            history_len: config.nets.history_len as usize,
        }),
        stored_file: Stored::path_beside(&settings.hosts_file),
        stored: Stored::load(
            &Stored::path_beside(&settings.hosts_file),
            settings.run.as_str(),
        )?,
        save_failed: false,
        active: std::collections::HashSet::new(),
        slice: config.actor.publish_batch_transitions as usize,
        partial: HashMap::new(),
    };
    // Kept as `ZBytes`: a put or a reply shares its buffer instead of copying megabytes.
    let mut latest_weights: Option<(u64, zenoh::bytes::ZBytes)> = None;
    let host_epoch = crate::host_epoch();
    // After the stop: until every actor host that sent batches has said it is done.
    let mut draining: Option<std::time::Instant> = None;
    let mut idle = crate::Idle::default();
    loop {
        if shutdown.is_triggered() && draining.is_none() {
            let finished = settings
                .finished_marker
                .as_ref()
                .is_some_and(|m| m.exists());
            if !finished {
                break;
            }
            let h = EnvelopeHeader::new(
                RemoteKind::Stop,
                settings.run.as_str(),
                host_epoch,
                u32::MAX,
                &[],
            );
            session
                .put(keys.stop(), encode(&h, &[]))
                .wait()
                .map_err(zerr("putting the stop"))?;
            report.stop_sent = true;
            draining = Some(std::time::Instant::now() + Duration::from_secs(DRAIN_SECS));
        }
        if let Some(deadline) = draining {
            if state.active.is_empty() || std::time::Instant::now() >= deadline {
                report.hosts_not_done = state.active.len() as u64;
                break;
            }
        }
        let mut busy = false;
        while let Ok(Some(q)) = hello_q.try_recv() {
            busy = true;
            answer_hello(&q, &settings, &mut report)?;
        }
        // New weights out first: a host waiting for its first weights is not held up by batches.
        let fresh = weights_in.latest_weights(|w| {
            let version = w.header.header.policy_version.0;
            let mut h = EnvelopeHeader::new(
                RemoteKind::Weights,
                settings.run.as_str(),
                host_epoch,
                u32::MAX,
                w.safetensors,
            );
            h.sequence = version;
            h.policy_version = version;
            h.nets_hash = w.header.nets_hash;
            (
                version,
                zenoh::bytes::ZBytes::from(encode(&h, w.safetensors)),
            )
        })?;
        if let Some((version, bytes)) = fresh {
            if latest_weights.as_ref().is_none_or(|(v, _)| version > *v) {
                weights_out
                    .put(bytes.clone())
                    .wait()
                    .map_err(zerr("putting weights"))?;
                report.weights_sent += 1;
                latest_weights = Some((version, bytes));
                busy = true;
            }
        }
        while let Ok(Some(q)) = weights_q.try_recv() {
            if let Some((_, bytes)) = &latest_weights {
                q.reply(keys.weights(), bytes.clone())
                    .wait()
                    .map_err(zerr("replying with weights"))?;
            }
        }
        // A bounded number of batches per pass, so weights and joins are never starved.
        for _ in 0..64 {
            let Ok(Some(q)) = up_q.try_recv() else { break };
            busy = true;
            report.batches_received += 1;
            let ack = state.take(&q, &mut episodes_out, &transport, shutdown);
            if let Ack::Rejected(reason) = &ack {
                report.rejected += 1;
                report.last_rejection = Some(reason.clone());
            }
            q.reply(q.key_expr().clone(), encode_control(&ack))
                .wait()
                .map_err(zerr("acknowledging a batch"))?;
        }
        idle.pass(busy);
    }
    let _ = session.close().wait();
    let stored = &state.stored;
    report.transitions_stored = stored.transitions.clone();
    report.segments_stored = stored.segments;
    report.episodes_stored = stored.episodes;
    report.duplicates = stored.duplicates;
    Ok(report)
}

/// The publishing side of the learner host: one transitions publisher per remote actor id,
/// and the stored sequence numbers of every sending bridge.
struct Inbound {
    run: String,
    granted: std::ops::Range<u32>,
    transitions: HashMap<u32, TransitionsPublisher>,
    /// PPO's runs: one rollouts publisher per remote actor id, and the segments' shape.
    rollouts: HashMap<u32, RolloutsPublisher>,
    segment_shape: Option<SegmentLayout>,
    /// The run's stored counts and sequence numbers per sending bridge (one counter for all
    /// its kinds), from earlier processes of the run too, and where they are kept.
    stored: Stored,
    stored_file: PathBuf,
    save_failed: bool,
    /// Actor hosts (by epoch) that sent batches and have not said they are done.
    active: std::collections::HashSet<u64>,
    /// Transitions per local publish: the actors' own batch size, so that an envelope of up
    /// to 512 reaches the replay's rate limiter in the lumps a local actor sends.
    slice: usize,
    /// Envelopes (host, sequence) whose publish stopped part way: how many of their
    /// transitions are stored already, so that the resend stores only the rest.
    partial: HashMap<(u64, u64), usize>,
}

impl Inbound {
    /// Refuses a batch of an actor id this run did not give to a remote host.
    fn check_granted(&self, sender: u32) -> Result<(), Ack> {
        if self.granted.contains(&sender) {
            Ok(())
        } else {
            Err(Ack::Rejected(format!(
                "actor {sender} is not a remote actor of this run (granted {:?})",
                self.granted
            )))
        }
    }

    /// Checks, de-duplicates and publishes one batch; the acknowledgement to send.
    fn take(
        &mut self,
        q: &Query,
        episodes_out: &mut EpisodesPublisher,
        transport: &Transport,
        shutdown: &Shutdown,
    ) -> Ack {
        let bytes = q.payload().map(|p| p.to_bytes()).unwrap_or_default();
        let env = match decode(&bytes, &self.run) {
            Ok(e) => e,
            Err(e) => return Ack::Rejected(e.to_string()),
        };
        let h = &env.header;
        if h.kind == RemoteKind::Done {
            self.active.remove(&h.host);
            return Ack::Stored;
        }
        self.active.insert(h.host);
        let key = h.host;
        if self
            .stored
            .seen
            .get(&key)
            .is_some_and(|s| s.contains(h.sequence))
        {
            self.stored.duplicates += 1;
            return Ack::Duplicate;
        }
        let stored = match h.kind {
            RemoteKind::Transitions => {
                if let Err(ack) = self.check_granted(h.sender) {
                    return ack;
                }
                let batch = match env.transitions() {
                    Ok(b) => b,
                    Err(e) => return Ack::Rejected(e.to_string()),
                };
                let made = publisher(&mut self.transitions, h.sender, "transitions", || {
                    transport
                        .transitions_publisher_until(SenderId::actor(ActorId(h.sender)), shutdown)
                });
                let publisher = match made {
                    Ok(p) => p,
                    Err(ack) => return ack,
                };
                let part = (key, h.sequence);
                let from = self.partial.get(&part).copied().unwrap_or(0);
                match publish_sliced(&batch, from, self.slice, |s| publisher.publish(s)) {
                    Ok(()) => {
                        self.partial.remove(&part);
                        *self.stored.transitions.entry(h.sender).or_default() += batch.len() as u64;
                        true
                    }
                    // Not all stored (the stop came while the replay held inserts back): not
                    // acknowledged as stored, so the actor host keeps it and sends it again;
                    // the slices stored already are not stored twice.
                    Err((at, e)) => {
                        self.partial.insert(part, at);
                        return Ack::Rejected(format!("retry: local transitions: {e}"));
                    }
                }
            }
            RemoteKind::Rollout => {
                if let Err(ack) = self.check_granted(h.sender) {
                    return ack;
                }
                let Some(shape) = self.segment_shape else {
                    return Ack::Rejected(
                        "a rollout segment reached a run that is not PPO's".to_string(),
                    );
                };
                let (meta, floats) = match env.rollout(shape.history_len, shape.steps) {
                    Ok(s) => s,
                    Err(e) => return Ack::Rejected(e.to_string()),
                };
                let made = publisher(&mut self.rollouts, h.sender, "rollouts", || {
                    transport.rollouts_publisher(SenderId::actor(ActorId(h.sender)), shutdown)
                });
                let publisher = match made {
                    Ok(p) => p,
                    Err(ack) => return ack,
                };
                let layout = SegmentLayout {
                    steps: meta.steps as usize,
                    history_len: meta.history_len as usize,
                };
                match publisher.publish(
                    layout,
                    (ActorId(h.sender), EnvId(meta.env)),
                    PolicyVersion(h.policy_version),
                    meta.bootstrap_value,
                    &floats,
                ) {
                    Ok(_) => {
                        *self.stored.transitions.entry(h.sender).or_default() +=
                            u64::from(meta.steps);
                        self.stored.segments += 1;
                        true
                    }
                    // The learner's queue was full when the stop came: sent again later.
                    Err(e) => return Ack::Rejected(format!("retry: local rollouts: {e}")),
                }
            }
            RemoteKind::Episodes => {
                let episodes = match env.episodes() {
                    Ok(e) => e,
                    Err(e) => return Ack::Rejected(e.to_string()),
                };
                if let Some(e) = episodes.iter().find(|e| !self.granted.contains(&e.actor)) {
                    return Ack::Rejected(format!(
                        "episode of actor {}, not a remote actor of this run",
                        e.actor
                    ));
                }
                for e in &episodes {
                    if let Err(err) =
                        episodes_out.publish(e.summary(), PolicyVersion(e.policy_version))
                    {
                        return Ack::Rejected(format!("retry: local episodes: {err}"));
                    }
                    self.stored.episodes += 1;
                }
                true
            }
            other => {
                return Ack::Rejected(
                    EnvelopeError::WrongKind {
                        found: other,
                        expected: RemoteKind::Transitions,
                    }
                    .to_string(),
                )
            }
        };
        if stored {
            self.stored.seen.entry(key).or_default().insert(h.sequence);
            // Published already: a failed write costs the restart-proof count, not the batch
            // (said once, not once a batch).
            if let Err(e) = self.stored.save(&self.stored_file) {
                if !self.save_failed {
                    eprintln!("bridge: warning: could not keep the stored counts: {e}");
                }
                self.save_failed = true;
            }
        }
        Ack::Stored
    }
}

/// The local publisher of remote actor `id` in `map`, made on its first batch; a failure to
/// make it is the batch's rejection, naming the `service`.
fn publisher<'a, P, E: std::fmt::Display>(
    map: &'a mut HashMap<u32, P>,
    id: u32,
    service: &str,
    make: impl FnOnce() -> Result<P, E>,
) -> Result<&'a mut P, Ack> {
    match map.entry(id) {
        std::collections::hash_map::Entry::Occupied(o) => Ok(o.into_mut()),
        std::collections::hash_map::Entry::Vacant(v) => match make() {
            Ok(p) => Ok(v.insert(p)),
            Err(e) => Err(Ack::Rejected(format!("local {service}: {e}"))),
        },
    }
}

/// Gives a joining host its block of ids (the same block to the same name) and the config.
fn answer_hello(
    q: &Query,
    settings: &ListenSettings,
    report: &mut ListenReport,
) -> Result<(), BridgeError> {
    let bytes = q.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let reply = match decode_control::<Join>(&bytes) {
        Err(e) => Err(format!("malformed join: {e}")),
        Ok(j) if j.wire_version != WIRE_VERSION => Err(format!(
            "wire version {} (the learner host speaks {WIRE_VERSION})",
            j.wire_version
        )),
        Ok(j) => grant(&j, settings, &mut report.hosts).map(|first| Hello {
            wire_version: WIRE_VERSION,
            run_id: settings.run.as_str().to_string(),
            first_actor: first,
            actors: j.actors,
            config_toml: settings.config_toml.clone(),
        }),
    };
    let zerr = |e: zenoh::Error| BridgeError::Zenoh {
        what: "answering a join",
        message: e.to_string(),
    };
    match reply {
        Ok(hello) => {
            write_hosts(&settings.hosts_file, &report.hosts)?;
            q.reply(q.key_expr().clone(), encode_control(&hello))
                .wait()
                .map_err(zerr)
        }
        Err(reason) => {
            report.rejected += 1;
            report.last_rejection = Some(reason.clone());
            q.reply_err(reason).wait().map_err(zerr)
        }
    }
}

/// The first actor id of `join`'s block: its old block if the name has one (and the count
/// matches), else the next free ids, else an error saying how many are left.
fn grant(
    join: &Join,
    settings: &ListenSettings,
    hosts: &mut BTreeMap<String, HostBlock>,
) -> Result<u32, String> {
    let remote = &settings.config.remote;
    let first_remote = settings.config.run.actors;
    if join.name.is_empty() || join.name.len() > 64 {
        return Err(format!("host name {:?}: 1..=64 bytes", join.name));
    }
    if join.actors == 0 {
        return Err("a host with 0 actors".into());
    }
    if let Some(b) = hosts.get(&join.name) {
        if join.actors != b.actors {
            return Err(format!(
                "host {:?} joined before with {} actors and now asks for {}",
                join.name, b.actors, join.actors
            ));
        }
        return Ok(b.first);
    }
    let next_free = hosts
        .values()
        .map(|b| b.first + b.actors)
        .max()
        .unwrap_or(first_remote);
    let end = first_remote + remote.actors;
    if next_free + join.actors > end {
        return Err(format!(
            "host {:?} asks for {} actors; {} of remote.actors = {} are left",
            join.name,
            join.actors,
            end.saturating_sub(next_free),
            remote.actors
        ));
    }
    hosts.insert(
        join.name.clone(),
        HostBlock {
            first: next_free,
            actors: join.actors,
        },
    );
    Ok(next_free)
}

/// The actor ids one host was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct HostBlock {
    /// The first id.
    pub first: u32,
    /// How many.
    pub actors: u32,
}

fn read_hosts(path: &std::path::Path) -> Result<BTreeMap<String, HostBlock>, BridgeError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map_err(|e| BridgeError::Config(format!("{}: not a hosts file: {e}", path.display()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(BTreeMap::new()),
        Err(source) => Err(BridgeError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

fn write_hosts(
    path: &std::path::Path,
    hosts: &BTreeMap<String, HostBlock>,
) -> Result<(), BridgeError> {
    let io = |source| BridgeError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(hosts).unwrap_or_default();
    std::fs::write(&tmp, text).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
