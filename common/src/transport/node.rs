//! The node: [`Transport`], one process's iceoryx2 node in one run, the run's file prefix,
//! dead-node cleanup, and the publish-subscribe service builder every endpoint opens.

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::prelude::{ipc, Alignment, NodeName, SemanticString, ServiceName};
use iceoryx2::prelude::{FileName, IceoryxSend};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::error::service_err;
use super::topology::{Overflow, Pattern, ServiceSpec, Topology};
use super::{TransportError, ZeroCopySend};
use crate::wire::WireHeader;
use crate::RunId;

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
    pub(super) node: Node<ipc::Service>,
    run: RunId,
    pub(super) topology: Topology,
    pub(super) send_timeout: Duration,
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

    pub(super) fn slice_service<T, H>(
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

    pub(super) fn value_service<T, H>(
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
}

/// Payloads hold `u64` and `f32` columns: align them for both.
pub(super) fn eight_bytes() -> Alignment {
    Alignment::new(8).unwrap_or(Alignment::ALIGN_1)
}

type PubSubBuilder<P, H> =
    iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>;
