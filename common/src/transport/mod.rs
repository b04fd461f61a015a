//! The transport: typed endpoints over iceoryx2 shared memory. The only code that names iceoryx2.
//!
//! A process opens one [`Transport`] (one iceoryx2 node) for its run and asks it for the
//! endpoints it needs. Every endpoint stamps and checks the wire [`Header`]: a message with a
//! wrong magic, version or kind is dropped and counted in [`Inlet::rejected`], never handed on.
//!
//! The traps of iceoryx2 0.10 this module handles (see `shared/CRATES.md`):
//! - A publisher drops samples silently while its subscriber has not connected yet and the
//!   buffer is full. Publishers of services with `require_subscriber` look at the recipient
//!   count that `send` returns and retry until at least one subscriber holds the message (or
//!   `send_timeout_secs` pass), and subscribers update their connections whenever the number of
//!   publishers changes.
//! - Dead nodes (a SIGKILLed peer) are removed only when someone asks: long-lived processes
//!   call [`Transport::cleanup_dead_nodes`] periodically.
//! - Ports are `!Send`: a [`Transport`] and its endpoints live on the thread that made them.
//! - Late joiners of a service with history get the stored sample when the publisher updates
//!   its connections: [`Outlet::update_connections`] is called from the publisher's loop.
//! - Every run uses its own iceoryx2 prefix (`alsac_<run id>_`), so two runs never meet.
//!
//! Over 600 lines: the node, endpoints, outlet, inlet and request/response live together;
//! their split into files (issue 17) is still to do.

pub mod topology;

use std::collections::VecDeque;
use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::port::client::Client;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::{
    ipc, Alignment, AllocationStrategy, BackpressureStrategy, NodeName, PortFactory,
    SemanticString, ServiceName,
};
use iceoryx2::prelude::{FileName, IceoryxSend};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

pub use iceoryx2::prelude::ZeroCopySend;

use crate::wire::{
    BatchLayout, EpisodeSummary, Header, LearnerStats, MessageKind, PolicyVersion, PolicyWeights,
    PolicyWeightsHeader, PriorityUpdate, ReplayStats, SampleRequest, SampleStatus, SampledBatch,
    SampledBatchHeader, SampledBatchMut, SenderId, Transition, WireError, WireHeader,
};
use crate::wire::{RolloutHeader, SegmentLayout};
use crate::{RunId, Shutdown};
use topology::{Overflow, Pattern, ServiceSpec, Topology};

/// Why a transport operation failed; every variant names the service or the run.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The iceoryx2 node of this process could not be created.
    #[error("run {run}: cannot create the transport node {node:?}: {message}")]
    Node {
        /// The run.
        run: String,
        /// The node name.
        node: String,
        /// What iceoryx2 said.
        message: String,
    },
    /// A service or port could not be opened, or a loan/send/receive failed.
    #[error("service {service}: {operation} failed: {message}")]
    Service {
        /// Full service name.
        service: String,
        /// What was attempted.
        operation: &'static str,
        /// What iceoryx2 said.
        message: String,
    },
    /// No subscriber took a message within the send timeout.
    #[error("service {service}: no subscriber took the message within {waited:?}")]
    NotDelivered {
        /// Full service name.
        service: String,
        /// How long the publisher tried.
        waited: Duration,
    },
    /// A wait for a peer timed out.
    #[error("service {service}: timed out after {waited:?} waiting for {what}")]
    Timeout {
        /// Full service name.
        service: String,
        /// What never came.
        what: &'static str,
        /// How long was waited.
        waited: Duration,
    },
    /// A send blocked by a full queue gave up because the process is stopping; the message
    /// was not delivered.
    #[error("service {service}: the send gave up waiting for room (the process is stopping)")]
    GaveUp {
        /// Full service name.
        service: String,
    },
    /// A received message failed validation.
    #[error("service {service}: {source}")]
    Wire {
        /// Full service name.
        service: String,
        /// What was wrong with it.
        source: WireError,
    },
}

fn service_err(service: &str, operation: &'static str, e: impl Debug) -> TransportError {
    TransportError::Service {
        service: service.to_string(),
        operation,
        message: format!("{e:?}"),
    }
}

/// What one call of [`Transport::cleanup_dead_nodes`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Dead nodes whose resources were removed.
    pub cleaned: u64,
    /// Dead nodes that could not be removed (for example, another process is at it).
    pub failed: u64,
}

/// One process's connection to the services of one run.
pub struct Transport {
    node: Node<ipc::Service>,
    run: RunId,
    topology: Topology,
    send_timeout: Duration,
}

impl Debug for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Transport")
            .field("run", &self.run)
            .field("node", &self.node.name())
            .finish()
    }
}

/// The iceoryx2 file prefix of a run: every shared-memory file of the run starts with it.
pub fn run_prefix(run: &RunId) -> String {
    format!("alsac_{}_", run.as_str())
}

impl Transport {
    /// Opens the node of process `process` (e.g. `actor-0`) in run `run`.
    pub fn connect(
        run: &RunId,
        topology: Topology,
        send_timeout: Duration,
        process: &str,
    ) -> Result<Self, TransportError> {
        let node_err = |message: String| TransportError::Node {
            run: run.to_string(),
            node: process.to_string(),
            message,
        };
        iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
        let mut config = iceoryx2::config::Config::default();
        config.global.prefix = FileName::new(run_prefix(run).as_bytes())
            .map_err(|e| node_err(format!("invalid prefix: {e:?}")))?;
        let name = NodeName::new(process).map_err(|e| node_err(format!("invalid name: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .create::<ipc::Service>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        Ok(Self {
            node,
            run: run.clone(),
            topology,
            send_timeout,
        })
    }

    /// The run this transport belongs to.
    pub fn run(&self) -> &RunId {
        &self.run
    }

    /// The services of the run.
    pub fn topology(&self) -> &Topology {
        &self.topology
    }

    /// The full name of a service: `alsac/<run id>/<name>`.
    pub fn service_name(&self, spec: &ServiceSpec) -> String {
        format!("alsac/{}/{}", self.run.as_str(), spec.name)
    }

    /// Removes the resources of dead nodes (peers that were killed) of this run.
    pub fn cleanup_dead_nodes(&self) -> CleanupReport {
        let state = self.node.try_cleanup_dead_nodes();
        CleanupReport {
            cleaned: state.cleanups,
            failed: state.failed_cleanups,
        }
    }

    fn pubsub_builder<P, H>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<(String, PubSubBuilder<P, H>), TransportError>
    where
        P: Debug + IceoryxSend + ?Sized + 'static,
        H: WireHeader,
    {
        debug_assert_eq!(spec.pattern, Pattern::PublishSubscribe);
        let full = self.service_name(spec);
        let name =
            ServiceName::new(&full).map_err(|e| service_err(&full, "naming the service", e))?;
        let builder = self
            .node
            .service_builder(&name)
            .publish_subscribe::<P>()
            .user_header::<H>()
            .payload_alignment(eight_bytes())
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .subscriber_max_buffer_size(spec.subscriber_buffer)
            // At least 2: `latest_weights` holds the newest sample while it receives the
            // next, which can arrive meanwhile even with a buffer of 1.
            .subscriber_max_borrowed_samples(spec.subscriber_buffer.clamp(2, 4))
            .history_size(spec.history)
            .enable_safe_overflow(spec.overflow == Overflow::ReplaceOldest);
        Ok((full, builder))
    }

    fn slice_service<T, H>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<PubSubFactory<ipc::Service, [T], H>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
        H: WireHeader,
    {
        let (full, builder) = self.pubsub_builder::<[T], H>(spec)?;
        builder
            .open_or_create()
            .map_err(|e| service_err(&full, "opening the service", e))
    }

    fn value_service<T, H>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<PubSubFactory<ipc::Service, T, H>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
        H: WireHeader,
    {
        let (full, builder) = self.pubsub_builder::<T, H>(spec)?;
        builder
            .open_or_create()
            .map_err(|e| service_err(&full, "opening the service", e))
    }

    fn strategy(spec: &ServiceSpec) -> BackpressureStrategy {
        match spec.overflow {
            Overflow::Block => BackpressureStrategy::RetryUntilDelivered,
            Overflow::ReplaceOldest => BackpressureStrategy::DiscardData,
        }
    }

    fn slice_outlet<T, H>(
        &self,
        spec: &ServiceSpec,
        kind: MessageKind,
        sender: SenderId,
        give_up: Option<Shutdown>,
    ) -> Result<Outlet<[T], H>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
        H: WireHeader,
    {
        let factory = self.slice_service::<T, H>(spec)?;
        let service = self.service_name(spec);
        let mut builder = factory
            .publisher_builder()
            .backpressure_strategy(Self::strategy(spec));
        if let Some(stop) = give_up.as_ref() {
            // A send that waits on a full subscriber queue keeps retrying until the stop
            // signal is raised, then fails instead of holding the process forever.
            let stop = stop.clone();
            builder = builder.set_backpressure_handler(move |_: &BackpressureInfo| {
                if stop.is_triggered() {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            });
        }
        let port = builder
            .max_loaned_samples(2)
            .initial_max_slice_len(spec.initial_slice_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| service_err(&service, "creating a publisher", e))?;
        let mut outlet = self.outlet(factory, port, service, spec, kind, sender);
        outlet.give_up = give_up;
        Ok(outlet)
    }

    fn value_outlet<T>(
        &self,
        spec: &ServiceSpec,
        kind: MessageKind,
        sender: SenderId,
    ) -> Result<Outlet<T, Header>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        let factory = self.value_service::<T, Header>(spec)?;
        let service = self.service_name(spec);
        let port = factory
            .publisher_builder()
            .backpressure_strategy(Self::strategy(spec))
            .max_loaned_samples(2)
            .create()
            .map_err(|e| service_err(&service, "creating a publisher", e))?;
        Ok(self.outlet(factory, port, service, spec, kind, sender))
    }

    fn outlet<P, H>(
        &self,
        factory: PubSubFactory<ipc::Service, P, H>,
        port: Publisher<ipc::Service, P, H>,
        service: String,
        spec: &ServiceSpec,
        kind: MessageKind,
        sender: SenderId,
    ) -> Outlet<P, H>
    where
        P: Debug + IceoryxSend + ?Sized + 'static,
        H: WireHeader,
    {
        Outlet {
            factory,
            port,
            service,
            kind,
            sender,
            seq: 0,
            send_timeout: self.send_timeout,
            require_subscriber: spec.require_subscriber,
            give_up: None,
        }
    }

    fn inlet<P, H>(
        &self,
        factory: PubSubFactory<ipc::Service, P, H>,
        spec: &ServiceSpec,
        kind: MessageKind,
    ) -> Result<Inlet<P, H>, TransportError>
    where
        P: Debug + IceoryxSend + ?Sized + 'static,
        H: WireHeader,
    {
        let full = self.service_name(spec);
        let port = factory
            .subscriber_builder()
            .buffer_size(spec.subscriber_buffer)
            .create()
            .map_err(|e| service_err(&full, "creating a subscriber", e))?;
        let inlet = Inlet {
            factory,
            port,
            service: full,
            kind,
            publishers_seen: usize::MAX,
            rejected: 0,
            last_rejection: None,
            staged: VecDeque::new(),
        };
        inlet.connect_new_publishers()?;
        Ok(inlet)
    }

    fn slice_inlet<T, H>(
        &self,
        spec: &ServiceSpec,
        kind: MessageKind,
    ) -> Result<SliceSubscriber<T, H>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
        H: WireHeader,
    {
        let factory = self.slice_service::<T, H>(spec)?;
        self.inlet(factory, spec, kind).map(SliceSubscriber)
    }

    fn value_inlet<T>(
        &self,
        spec: &ServiceSpec,
        kind: MessageKind,
    ) -> Result<ValueSubscriber<T>, TransportError>
    where
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        let factory = self.value_service::<T, Header>(spec)?;
        self.inlet(factory, spec, kind).map(ValueSubscriber)
    }

    /// Actors publish batches of transitions here.
    pub fn transitions_publisher(
        &self,
        sender: SenderId,
    ) -> Result<TransitionsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.transitions,
            MessageKind::Transitions,
            sender,
            None,
        )
        .map(SlicePublisher)
    }

    /// Like [`Transport::transitions_publisher`], but a send blocked by a full queue (the
    /// replay server's rate limiter holding inserts back) gives up once `stop` is raised and
    /// returns [`TransportError::GaveUp`]; what it held is dropped. Actors use this so that a
    /// stop is never stuck behind the limiter.
    pub fn transitions_publisher_until(
        &self,
        sender: SenderId,
        stop: &Shutdown,
    ) -> Result<TransitionsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.transitions,
            MessageKind::Transitions,
            sender,
            Some(stop.clone()),
        )
        .map(SlicePublisher)
    }

    /// The replay server takes transitions from every actor here.
    pub fn transitions_subscriber(&self) -> Result<TransitionsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.transitions, MessageKind::Transitions)
    }

    /// PPO's actors publish rollout segments here; a send blocked by a full queue gives up
    /// once `stop` is raised, like [`Transport::transitions_publisher_until`].
    pub fn rollouts_publisher(
        &self,
        sender: SenderId,
        stop: &Shutdown,
    ) -> Result<RolloutsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.rollouts,
            MessageKind::RolloutSegment,
            sender,
            Some(stop.clone()),
        )
        .map(SlicePublisher)
    }

    /// PPO's learner takes rollout segments from every actor here.
    pub fn rollouts_subscriber(&self) -> Result<RolloutsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.rollouts, MessageKind::RolloutSegment)
    }

    /// Actors publish a summary at each episode end.
    pub fn episodes_publisher(
        &self,
        sender: SenderId,
    ) -> Result<EpisodesPublisher, TransportError> {
        self.value_outlet(&self.topology.episodes, MessageKind::EpisodeSummary, sender)
            .map(ValuePublisher)
    }

    /// The launcher reads episode summaries here.
    pub fn episodes_subscriber(&self) -> Result<EpisodesSubscriber, TransportError> {
        self.value_inlet(&self.topology.episodes, MessageKind::EpisodeSummary)
    }

    /// The learner broadcasts weights here (latest wins, history 1).
    pub fn weights_publisher(&self) -> Result<WeightsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.weights,
            MessageKind::PolicyWeights,
            SenderId::LEARNER,
            None,
        )
        .map(SlicePublisher)
    }

    /// Actors pick up the newest weights here.
    pub fn weights_subscriber(&self) -> Result<WeightsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.weights, MessageKind::PolicyWeights)
    }

    /// The learner sends priority updates here.
    pub fn priorities_publisher(&self) -> Result<PrioritiesPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.priorities,
            MessageKind::PriorityUpdates,
            SenderId::LEARNER,
            None,
        )
        .map(SlicePublisher)
    }

    /// The replay server takes priority updates here.
    pub fn priorities_subscriber(&self) -> Result<PrioritiesSubscriber, TransportError> {
        self.slice_inlet(&self.topology.priorities, MessageKind::PriorityUpdates)
    }

    /// The replay server publishes its statistics here.
    pub fn replay_stats_publisher(&self) -> Result<ReplayStatsPublisher, TransportError> {
        self.value_outlet(
            &self.topology.replay_stats,
            MessageKind::ReplayStats,
            SenderId::REPLAY,
        )
        .map(ValuePublisher)
    }

    /// The launcher reads replay statistics here.
    pub fn replay_stats_subscriber(&self) -> Result<ReplayStatsSubscriber, TransportError> {
        self.value_inlet(&self.topology.replay_stats, MessageKind::ReplayStats)
    }

    /// The learner publishes its statistics here.
    pub fn learner_stats_publisher(&self) -> Result<LearnerStatsPublisher, TransportError> {
        self.value_outlet(
            &self.topology.learner_stats,
            MessageKind::LearnerStats,
            SenderId::LEARNER,
        )
        .map(ValuePublisher)
    }

    /// The launcher reads learner statistics here.
    pub fn learner_stats_subscriber(&self) -> Result<LearnerStatsSubscriber, TransportError> {
        self.value_inlet(&self.topology.learner_stats, MessageKind::LearnerStats)
    }

    fn samples_factory(&self) -> Result<SamplesFactory, TransportError> {
        let spec = &self.topology.samples;
        debug_assert_eq!(spec.pattern, Pattern::RequestResponse);
        let full = self.service_name(spec);
        let name =
            ServiceName::new(&full).map_err(|e| service_err(&full, "naming the service", e))?;
        self.node
            .service_builder(&name)
            .request_response::<SampleRequest, [u8]>()
            .response_user_header::<SampledBatchHeader>()
            .response_payload_alignment(eight_bytes())
            .max_clients(spec.max_publishers)
            .max_servers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(spec.subscriber_buffer)
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .open_or_create()
            .map_err(|e| service_err(&full, "opening the service", e))
    }

    /// The learner asks the replay server for batches here.
    pub fn sample_client(&self, sender: SenderId) -> Result<SampleClient, TransportError> {
        let factory = self.samples_factory()?;
        let service = self.service_name(&self.topology.samples);
        let port = factory
            .client_builder()
            .create()
            .map_err(|e| service_err(&service, "creating a client", e))?;
        Ok(SampleClient {
            factory,
            port,
            service,
            sender,
            seq: 0,
        })
    }

    /// The replay server answers sample requests here.
    pub fn sample_server(&self) -> Result<SampleServer, TransportError> {
        let factory = self.samples_factory()?;
        let service = self.service_name(&self.topology.samples);
        let port = factory
            .server_builder()
            .initial_max_slice_len(1 << 16)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| service_err(&service, "creating a server", e))?;
        Ok(SampleServer {
            _factory: factory,
            port,
            service,
            seq: 0,
            rejected: 0,
            last_rejection: None,
        })
    }
}

/// Payloads hold `u64` and `f32` columns: align them for both.
fn eight_bytes() -> Alignment {
    Alignment::new(8).unwrap_or(Alignment::ALIGN_1)
}

type PubSubBuilder<P, H> =
    iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>;

type SamplesFactory = ReqResFactory<ipc::Service, SampleRequest, (), [u8], SampledBatchHeader>;

/// The shared half of every publisher: the port, the sequence counter and the delivery rule.
pub struct Outlet<P: Debug + IceoryxSend + ?Sized + 'static, H: WireHeader> {
    factory: PubSubFactory<ipc::Service, P, H>,
    port: Publisher<ipc::Service, P, H>,
    service: String,
    kind: MessageKind,
    sender: SenderId,
    seq: u64,
    send_timeout: Duration,
    require_subscriber: bool,
    /// The stop signal on which a send blocked by a full queue gives up (see
    /// [`Transport::transitions_publisher_until`]).
    give_up: Option<Shutdown>,
}

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: WireHeader> Outlet<P, H> {
    /// Full service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Subscribers attached to the service now (dead ones count until cleaned up).
    pub fn subscribers(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Waits until at least `n` subscribers are attached; call before a first burst.
    pub fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> Result<(), TransportError> {
        let start = Instant::now();
        while self.subscribers() < n {
            if start.elapsed() > timeout {
                return Err(TransportError::Timeout {
                    service: self.service.clone(),
                    what: "a subscriber",
                    waited: timeout,
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    }

    /// Connects to subscribers that joined since the last send, and hands late joiners the
    /// stored history sample.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.port
            .update_connections()
            .map_err(|e| service_err(&self.service, "updating connections", e))
    }

    /// Closes the publisher after keeping it open for `linger`, so that a subscriber that has
    /// not yet connected to it can still do so and take what was sent.
    ///
    /// iceoryx2 0.10 keeps a departed publisher's undelivered samples only for subscribers that
    /// had connected to it; it offers the publisher no way to see whether they have (the
    /// zero-copy connection's `is_connected` is internal). Subscribers here connect within one
    /// poll (well under a millisecond), so a linger of a few hundred milliseconds covers a
    /// process that exits right after a burst. A SIGKILLed publisher loses what no subscriber
    /// had connected for.
    pub fn close(self, linger: Duration) -> Result<(), TransportError> {
        let start = Instant::now();
        while start.elapsed() < linger {
            self.update_connections()?;
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// The next header for this sender.
    fn stamp(&mut self, policy: PolicyVersion) -> Header {
        let h = Header::new(self.kind, self.sender, self.seq, policy);
        self.seq += 1;
        h
    }

    /// Runs `attempt` (loan, write, send; returns recipients) until the delivery rule holds.
    fn deliver(
        &self,
        mut attempt: impl FnMut(&Publisher<ipc::Service, P, H>) -> Result<usize, TransportError>,
    ) -> Result<usize, TransportError> {
        let start = Instant::now();
        let mut pause = Duration::from_micros(20);
        loop {
            let recipients = attempt(&self.port)?;
            if recipients > 0 || !self.require_subscriber {
                return Ok(recipients);
            }
            // Nobody holds it: either no subscriber yet, or one that has not connected and
            // whose buffer is full. Resend the same message; the order is kept.
            if start.elapsed() > self.send_timeout {
                return Err(TransportError::NotDelivered {
                    service: self.service.clone(),
                    waited: start.elapsed(),
                });
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_millis(5));
            self.update_connections()?;
        }
    }
}

/// Publishes slices (`[T]`) with a header `H`.
pub struct SlicePublisher<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader>(Outlet<[T], H>);

/// Publishes single values `T` with a [`Header`].
pub struct ValuePublisher<T: Debug + ZeroCopySend + Copy + 'static>(Outlet<T, Header>);

impl<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader> std::ops::Deref
    for SlicePublisher<T, H>
{
    type Target = Outlet<[T], H>;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> std::ops::Deref for ValuePublisher<T> {
    type Target = Outlet<T, Header>;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader> SlicePublisher<T, H> {
    /// Sends `items` with `user_header`, whose common [`Header`] is stamped here (magic, version,
    /// kind, sender, sequence number) keeping its `policy_version`. Returns the sequence number.
    pub fn publish_with(&mut self, mut user_header: H, items: &[T]) -> Result<u64, TransportError> {
        let policy = user_header.header().policy_version;
        *user_header.header_mut() = self.0.stamp(policy);
        self.send_raw(user_header, items)?;
        Ok(user_header.header().seq)
    }

    /// Sends `items` with exactly `user_header`, unstamped: for tools and tests that must
    /// forge a header (another wire version, a wrong magic).
    pub fn send_raw(&mut self, user_header: H, items: &[T]) -> Result<usize, TransportError> {
        let service = self.0.service.clone();
        let stopping = self.0.give_up.clone();
        self.0.deliver(|port| {
            let mut sample = port
                .loan_slice_uninit(items.len())
                .map_err(|e| service_err(&service, "loaning a sample", e))?;
            *sample.user_header_mut() = user_header;
            let sample = sample.write_from_slice(items);
            sample.send().map_err(|e| {
                use iceoryx2::port::SendError;
                // The backpressure handler's refusal, or the wait interrupted by the signal
                // that raised the stop (iceoryx2 reports a failed wait as an internal error).
                let gave_up = matches!(e, SendError::UnableToDeliver)
                    || matches!(e, SendError::InternalError)
                        && stopping.as_ref().is_some_and(Shutdown::is_triggered);
                if gave_up {
                    TransportError::GaveUp {
                        service: service.clone(),
                    }
                } else {
                    service_err(&service, "sending", e)
                }
            })
        })
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader> SlicePublisher<T, H> {
    /// See [`Outlet::close`].
    pub fn close(self, linger: Duration) -> Result<(), TransportError> {
        self.0.close(linger)
    }
}

impl SlicePublisher<Transition, Header> {
    /// Sends a batch of transitions; every transition carries its own policy version, and the
    /// header the newest of them.
    pub fn publish(&mut self, batch: &[Transition]) -> Result<u64, TransportError> {
        let policy = batch
            .iter()
            .map(|t| t.policy_version)
            .max()
            .unwrap_or_default();
        self.publish_with(
            Header::new(MessageKind::Transitions, SenderId(0), 0, policy),
            batch,
        )
    }
}

impl SlicePublisher<f32, RolloutHeader> {
    /// Sends one segment (`floats` laid out by `layout`) collected with `policy` by `actor`'s
    /// env `env`, with the value of the state after its last step.
    pub fn publish(
        &mut self,
        layout: SegmentLayout,
        ids: (crate::wire::ActorId, crate::wire::EnvId),
        policy: PolicyVersion,
        bootstrap_value: f32,
        floats: &[f32],
    ) -> Result<u64, TransportError> {
        let header = RolloutHeader {
            header: Header::new(MessageKind::RolloutSegment, SenderId(0), 0, policy),
            actor: ids.0,
            env: ids.1,
            steps: layout.steps as u32,
            history_len: layout.history_len as u32,
            bootstrap_value,
            reserved: 0,
        };
        self.publish_with(header, floats)
    }
}

impl SlicePublisher<PriorityUpdate, Header> {
    /// Sends new priorities computed at `policy`.
    pub fn publish(
        &mut self,
        updates: &[PriorityUpdate],
        policy: PolicyVersion,
    ) -> Result<u64, TransportError> {
        self.publish_with(
            Header::new(MessageKind::PriorityUpdates, SenderId(0), 0, policy),
            updates,
        )
    }
}

impl SlicePublisher<u8, PolicyWeightsHeader> {
    /// Broadcasts a safetensors file as the weights of `version`.
    pub fn publish(
        &mut self,
        version: PolicyVersion,
        nets_hash: u32,
        safetensors: &[u8],
    ) -> Result<u64, TransportError> {
        let header = PolicyWeightsHeader {
            header: Header::new(MessageKind::PolicyWeights, SenderId(0), 0, version),
            byte_len: safetensors.len() as u64,
            crc32: crc32fast::hash(safetensors),
            nets_hash,
        };
        self.publish_with(header, safetensors)
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> ValuePublisher<T> {
    /// Sends one value at `policy`. Returns the sequence number.
    pub fn publish(&mut self, value: T, policy: PolicyVersion) -> Result<u64, TransportError> {
        let header = self.0.stamp(policy);
        self.send_raw(header, value)?;
        Ok(header.seq)
    }

    /// Sends `value` with exactly `header`, unstamped (see [`SlicePublisher::send_raw`]).
    pub fn send_raw(&mut self, header: Header, value: T) -> Result<usize, TransportError> {
        let service = self.0.service.clone();
        self.0.deliver(|port| {
            let mut sample = port
                .loan_uninit()
                .map_err(|e| service_err(&service, "loaning a sample", e))?;
            *sample.user_header_mut() = header;
            let sample = sample.write_payload(value);
            sample
                .send()
                .map_err(|e| service_err(&service, "sending", e))
        })
    }
}

/// The shared half of every subscriber: the port, connection upkeep and rejection counting.
pub struct Inlet<P: Debug + IceoryxSend + ?Sized + 'static, H: WireHeader> {
    factory: PubSubFactory<ipc::Service, P, H>,
    port: Subscriber<ipc::Service, P, H>,
    service: String,
    kind: MessageKind,
    publishers_seen: usize,
    rejected: u64,
    last_rejection: Option<WireError>,
    /// Samples taken from the ports but not yet handed on ([`SliceSubscriber::drain_fair`]).
    staged: VecDeque<iceoryx2::sample::Sample<ipc::Service, P, H>>,
}

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: WireHeader> Inlet<P, H> {
    /// Full service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Messages dropped because their header failed validation.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Why the last message was rejected.
    pub fn last_rejection(&self) -> Option<&WireError> {
        self.last_rejection.as_ref()
    }

    /// Publishers attached to the service now (dead ones count until cleaned up).
    pub fn publishers(&self) -> usize {
        self.factory.dynamic_config().number_of_publishers()
    }

    fn connect_new_publishers(&self) -> Result<(), TransportError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.port
            .update_connections()
            .map_err(|e| service_err(&self.service, "updating connections", e))
    }

    /// Connects to publishers that joined since the last call; cheap when none did.
    fn keep_connected(&mut self) -> Result<(), TransportError> {
        let now = self.publishers();
        if now != self.publishers_seen {
            self.connect_new_publishers()?;
            self.publishers_seen = now;
        }
        Ok(())
    }

    fn check(&mut self, header: &Header) -> bool {
        match header.validate(self.kind) {
            Ok(()) => true,
            Err(e) => {
                self.rejected += 1;
                self.last_rejection = Some(e);
                false
            }
        }
    }
}

/// Receives slices (`[T]`) with a header `H`.
pub struct SliceSubscriber<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader>(Inlet<[T], H>);

/// Receives single values `T` with a [`Header`].
pub struct ValueSubscriber<T: Debug + ZeroCopySend + Copy + 'static>(Inlet<T, Header>);

impl<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader> std::ops::Deref
    for SliceSubscriber<T, H>
{
    type Target = Inlet<[T], H>;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> std::ops::Deref for ValueSubscriber<T> {
    type Target = Inlet<T, Header>;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader> SliceSubscriber<T, H> {
    /// Hands every waiting valid message to `f` in arrival order, at most `max` of them;
    /// returns how many were handed on. Invalid ones are dropped and counted.
    pub fn drain(
        &mut self,
        max: usize,
        mut f: impl FnMut(&H, &[T]),
    ) -> Result<usize, TransportError> {
        self.0.keep_connected()?;
        let mut taken = 0;
        while taken < max {
            let Some(sample) = self
                .0
                .port
                .receive()
                .map_err(|e| service_err(&self.0.service, "receiving", e))?
            else {
                break;
            };
            let header = *sample.user_header();
            if self.0.check(header.header()) {
                f(&header, sample.payload());
                taken += 1;
            }
        }
        Ok(taken)
    }

    /// Like [`SliceSubscriber::drain`], but fair between publishers.
    ///
    /// iceoryx2 hands out samples from its first connection with data first, so a reader that
    /// takes fewer than arrive (the replay server behind its rate limiter) would serve one
    /// publisher and starve the others. Here samples are first taken into a queue of our own
    /// until every publisher with data is at its borrow limit (the service's
    /// `subscriber_max_borrowed_samples`), and handed on oldest first: each publisher gets
    /// its turn within one round of that limit.
    pub fn drain_fair(
        &mut self,
        max: usize,
        mut f: impl FnMut(&H, &[T]),
    ) -> Result<usize, TransportError> {
        self.0.keep_connected()?;
        let mut taken = 0;
        while taken < max {
            loop {
                match self.0.port.receive() {
                    Ok(Some(sample)) => self.0.staged.push_back(sample),
                    Ok(None) | Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => break,
                    Err(e) => return Err(service_err(&self.0.service, "receiving", e)),
                }
            }
            let Some(sample) = self.0.staged.pop_front() else {
                break;
            };
            let header = *sample.user_header();
            if self.0.check(header.header()) {
                f(&header, sample.payload());
                taken += 1;
            }
        }
        Ok(taken)
    }

    /// Drains everything waiting and hands only the newest valid message to `f`.
    pub fn latest<R>(
        &mut self,
        f: impl FnOnce(&H, &[T]) -> R,
    ) -> Result<Option<R>, TransportError> {
        self.0.keep_connected()?;
        let mut newest = None;
        while let Some(sample) = self
            .0
            .port
            .receive()
            .map_err(|e| service_err(&self.0.service, "receiving", e))?
        {
            let header = *sample.user_header();
            if self.0.check(header.header()) {
                newest = Some(sample);
            }
        }
        Ok(newest.map(|s| f(s.user_header(), s.payload())))
    }
}

impl SliceSubscriber<u8, PolicyWeightsHeader> {
    /// Hands the newest valid weights, if any arrived, to `f`; a message whose length or
    /// checksum is wrong is rejected and counted.
    pub fn latest_weights<R>(
        &mut self,
        f: impl FnOnce(PolicyWeights<'_>) -> R,
    ) -> Result<Option<R>, TransportError> {
        self.0.keep_connected()?;
        let mut newest = None;
        while let Some(sample) = self
            .0
            .port
            .receive()
            .map_err(|e| service_err(&self.0.service, "receiving", e))?
        {
            let header = *sample.user_header();
            if self.0.check(&header.header) {
                match PolicyWeights::verify(header, sample.payload()) {
                    Ok(_) => newest = Some(sample),
                    Err(e) => {
                        self.0.rejected += 1;
                        self.0.last_rejection = Some(e);
                    }
                }
            }
        }
        Ok(newest.map(|s| {
            let weights = PolicyWeights {
                header: *s.user_header(),
                safetensors: s.payload(),
            };
            f(weights)
        }))
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> ValueSubscriber<T> {
    /// Hands every waiting valid message to `f` in arrival order, at most `max`.
    pub fn drain(
        &mut self,
        max: usize,
        mut f: impl FnMut(&Header, &T),
    ) -> Result<usize, TransportError> {
        self.0.keep_connected()?;
        let mut taken = 0;
        while taken < max {
            let Some(sample) = self
                .0
                .port
                .receive()
                .map_err(|e| service_err(&self.0.service, "receiving", e))?
            else {
                break;
            };
            let header = *sample.user_header();
            if self.0.check(&header) {
                f(&header, sample.payload());
                taken += 1;
            }
        }
        Ok(taken)
    }

    /// Drains everything waiting and returns the newest valid value.
    pub fn latest(&mut self) -> Result<Option<(Header, T)>, TransportError> {
        let mut newest = None;
        self.drain(usize::MAX, |h, v| newest = Some((*h, *v)))?;
        Ok(newest)
    }
}

/// Batches of transitions, actor -> replay.
pub type TransitionsPublisher = SlicePublisher<Transition, Header>;
/// See [`TransitionsPublisher`].
pub type TransitionsSubscriber = SliceSubscriber<Transition, Header>;
/// PPO's rollout segments, actor -> learner.
pub type RolloutsPublisher = SlicePublisher<f32, RolloutHeader>;
/// See [`RolloutsPublisher`].
pub type RolloutsSubscriber = SliceSubscriber<f32, RolloutHeader>;
/// Episode summaries, actor -> launcher.
pub type EpisodesPublisher = ValuePublisher<EpisodeSummary>;
/// See [`EpisodesPublisher`].
pub type EpisodesSubscriber = ValueSubscriber<EpisodeSummary>;
/// Policy weights, learner -> actors.
pub type WeightsPublisher = SlicePublisher<u8, PolicyWeightsHeader>;
/// See [`WeightsPublisher`].
pub type WeightsSubscriber = SliceSubscriber<u8, PolicyWeightsHeader>;
/// Priority updates, learner -> replay.
pub type PrioritiesPublisher = SlicePublisher<PriorityUpdate, Header>;
/// See [`PrioritiesPublisher`].
pub type PrioritiesSubscriber = SliceSubscriber<PriorityUpdate, Header>;
/// Replay statistics, replay -> launcher.
pub type ReplayStatsPublisher = ValuePublisher<ReplayStats>;
/// See [`ReplayStatsPublisher`].
pub type ReplayStatsSubscriber = ValueSubscriber<ReplayStats>;
/// Learner statistics, learner -> launcher.
pub type LearnerStatsPublisher = ValuePublisher<LearnerStats>;
/// See [`LearnerStatsPublisher`].
pub type LearnerStatsSubscriber = ValueSubscriber<LearnerStats>;

/// The learner's side of the `samples` service.
pub struct SampleClient {
    factory: SamplesFactory,
    port: Client<ipc::Service, SampleRequest, (), [u8], SampledBatchHeader>,
    service: String,
    sender: SenderId,
    seq: u64,
}

/// A request in flight.
pub struct PendingSample {
    inner: iceoryx2::pending_response::PendingResponse<
        ipc::Service,
        SampleRequest,
        (),
        [u8],
        SampledBatchHeader,
    >,
    service: String,
}

/// The replay server's answer, borrowed from shared memory until dropped.
pub struct SampleResponse {
    inner: iceoryx2::response::Response<ipc::Service, [u8], SampledBatchHeader>,
    service: String,
}

impl SampleClient {
    /// Servers attached to the service now.
    pub fn servers(&self) -> usize {
        self.factory.dynamic_config().number_of_servers()
    }

    /// Sends a request; the answer arrives on the returned [`PendingSample`].
    pub fn request(
        &mut self,
        batch_size: u32,
        beta: f32,
        max_wait: Duration,
        policy: PolicyVersion,
    ) -> Result<PendingSample, TransportError> {
        let request = SampleRequest {
            header: Header::new(MessageKind::SampleRequest, self.sender, self.seq, policy),
            batch_size,
            beta,
            max_wait_ms: max_wait.as_millis().min(u32::MAX as u128) as u32,
            reserved: 0,
        };
        self.seq += 1;
        self.send_raw(request)
    }

    /// Sends `request` exactly as given (for tests that forge a header).
    pub fn send_raw(&mut self, request: SampleRequest) -> Result<PendingSample, TransportError> {
        let inner = self
            .port
            .send_copy(request)
            .map_err(|e| service_err(&self.service, "sending a request", e))?;
        Ok(PendingSample {
            inner,
            service: self.service.clone(),
        })
    }

    /// Sends a request and waits up to `timeout` for the answer (whatever its status). A
    /// request that reached no server is sent again until one is there.
    pub fn sample(
        &mut self,
        batch_size: u32,
        beta: f32,
        max_wait: Duration,
        policy: PolicyVersion,
        timeout: Duration,
    ) -> Result<SampleResponse, TransportError> {
        let start = Instant::now();
        let timed_out = |service: &str| TransportError::Timeout {
            service: service.to_string(),
            what: "a sample response",
            waited: start.elapsed(),
        };
        loop {
            let pending = self.request(batch_size, beta, max_wait, policy)?;
            if pending.inner.number_of_server_connections() == 0 {
                if start.elapsed() > timeout {
                    return Err(timed_out(&self.service));
                }
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            if let Some(response) = self.wait(&pending, start, timeout)? {
                return Ok(response);
            }
            // The server went away; ask its successor.
        }
    }

    /// Waits for the answer to `pending` until `timeout` after `start`. `None` when the
    /// request reached no server or its server went away (send it again).
    pub fn wait(
        &self,
        pending: &PendingSample,
        start: Instant,
        timeout: Duration,
    ) -> Result<Option<SampleResponse>, TransportError> {
        if pending.inner.number_of_server_connections() == 0 {
            return Ok(None);
        }
        let mut spins = 0u32;
        loop {
            if let Some(response) = pending.try_receive()? {
                return Ok(Some(response));
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(1024) {
                if self.servers() == 0 {
                    return Ok(None);
                }
                if start.elapsed() > timeout {
                    return Err(TransportError::Timeout {
                        service: self.service.clone(),
                        what: "a sample response",
                        waited: start.elapsed(),
                    });
                }
            }
            std::hint::spin_loop();
        }
    }
}

impl PendingSample {
    /// The answer, if it has arrived; an answer with a bad header is an error.
    pub fn try_receive(&self) -> Result<Option<SampleResponse>, TransportError> {
        let Some(inner) = self
            .inner
            .receive()
            .map_err(|e| service_err(&self.service, "receiving a response", e))?
        else {
            return Ok(None);
        };
        inner
            .user_header()
            .header
            .validate(MessageKind::SampledBatch)
            .map_err(|source| TransportError::Wire {
                service: self.service.clone(),
                source,
            })?;
        Ok(Some(SampleResponse {
            inner,
            service: self.service.clone(),
        }))
    }
}

impl SampleResponse {
    /// The batch header: status, sizes, table state.
    pub fn header(&self) -> &SampledBatchHeader {
        self.inner.user_header()
    }

    /// The status; an unknown status code reads as `BadRequest`.
    pub fn status(&self) -> SampleStatus {
        SampleStatus::from_u32(self.header().status).unwrap_or(SampleStatus::BadRequest)
    }

    /// The named columns of the batch (only meaningful when the status is Ok).
    pub fn batch(&self) -> Result<SampledBatch<'_>, TransportError> {
        SampledBatch::parse(BatchLayout::of(self.header()), self.inner.payload()).map_err(
            |source| TransportError::Wire {
                service: self.service.clone(),
                source,
            },
        )
    }
}

/// The replay server's side of the `samples` service.
pub struct SampleServer {
    _factory: SamplesFactory,
    port: Server<ipc::Service, SampleRequest, (), [u8], SampledBatchHeader>,
    service: String,
    seq: u64,
    rejected: u64,
    last_rejection: Option<WireError>,
}

/// A request the server holds until it answers it.
pub struct ActiveSample {
    inner: iceoryx2::active_request::ActiveRequest<
        ipc::Service,
        SampleRequest,
        (),
        [u8],
        SampledBatchHeader,
    >,
    request: SampleRequest,
    service: String,
}

impl SampleServer {
    /// Requests dropped because their header failed validation.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Why the last request was rejected.
    pub fn last_rejection(&self) -> Option<&WireError> {
        self.last_rejection.as_ref()
    }

    /// The next valid request, if one waits. Invalid ones are dropped and counted.
    pub fn receive(&mut self) -> Result<Option<ActiveSample>, TransportError> {
        loop {
            let Some(inner) = self
                .port
                .receive()
                .map_err(|e| service_err(&self.service, "receiving a request", e))?
            else {
                return Ok(None);
            };
            let request = *inner.payload();
            match request.header.validate(MessageKind::SampleRequest) {
                Ok(()) => {
                    return Ok(Some(ActiveSample {
                        inner,
                        request,
                        service: self.service.clone(),
                    }))
                }
                Err(e) => {
                    self.rejected += 1;
                    self.last_rejection = Some(e);
                }
            }
        }
    }

    /// Answers `active` with a batch of `layout`, written by `fill` straight into shared memory.
    pub fn respond_batch(
        &mut self,
        active: ActiveSample,
        layout: BatchLayout,
        table_size: u64,
        min_size: u64,
        policy: PolicyVersion,
        fill: impl FnOnce(SampledBatchMut<'_>),
    ) -> Result<(), TransportError> {
        let service = active.service.clone();
        let mut response = active
            .inner
            .loan_slice(layout.byte_len())
            .map_err(|e| service_err(&service, "loaning a response", e))?;
        *response.user_header_mut() = SampledBatchHeader {
            header: Header::new(
                MessageKind::SampledBatch,
                SenderId::REPLAY,
                self.seq,
                policy,
            ),
            status: SampleStatus::Ok as u32,
            batch_size: layout.batch_size as u32,
            history_len: layout.history_len as u32,
            obs_dim: layout.obs_dim as u32,
            action_dim: layout.action_dim as u32,
            reserved: 0,
            table_size,
            min_size,
        };
        self.seq += 1;
        let columns = SampledBatchMut::parse(layout, response.payload_mut()).map_err(|source| {
            TransportError::Wire {
                service: service.clone(),
                source,
            }
        })?;
        fill(columns);
        response
            .send()
            .map_err(|e| service_err(&service, "sending a response", e))
    }

    /// Answers `active` without a batch (not ready, rate limited, bad request).
    pub fn respond_status(
        &mut self,
        active: ActiveSample,
        status: SampleStatus,
        table_size: u64,
        min_size: u64,
    ) -> Result<(), TransportError> {
        let service = active.service.clone();
        let mut response = active
            .inner
            .loan_slice(0)
            .map_err(|e| service_err(&service, "loaning a response", e))?;
        *response.user_header_mut() = SampledBatchHeader {
            header: Header::new(
                MessageKind::SampledBatch,
                SenderId::REPLAY,
                self.seq,
                PolicyVersion(0),
            ),
            status: status as u32,
            table_size,
            min_size,
            ..SampledBatchHeader::default()
        };
        self.seq += 1;
        response
            .send()
            .map_err(|e| service_err(&service, "sending a response", e))
    }
}

impl ActiveSample {
    /// The request.
    pub fn request(&self) -> &SampleRequest {
        &self.request
    }

    /// The client is still waiting for the answer.
    pub fn is_connected(&self) -> bool {
        self.inner.is_connected()
    }
}
