//! The transport: typed endpoints over iceoryx2 shared memory. The only code that names iceoryx2.
//!
//! A process opens one [`Transport`] (one iceoryx2 node) for its run and asks it for the
//! endpoints it needs. Every endpoint stamps and checks the wire
//! [`Header`](crate::wire::Header): a message with a wrong magic, version or kind is dropped
//! and counted in [`Inlet::rejected`], never handed on.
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
//! The files follow the roles: `error` ([`TransportError`]), `node` ([`Transport`]: the node,
//! the run's prefix, dead-node cleanup, the service builder), `endpoints` (a publisher and a
//! subscriber per pub/sub service), `outlet` (publishers and the delivery rule), `inlet`
//! (subscribers, the fair drain, rejection counting) and `samples` (the `samples`
//! request/response client and server).

mod endpoints;
mod error;
mod inlet;
mod node;
mod outlet;
mod samples;
pub mod topology;

pub use iceoryx2::prelude::ZeroCopySend;

pub use endpoints::{
    EpisodesPublisher, EpisodesSubscriber, LearnerStatsPublisher, LearnerStatsSubscriber,
    PrioritiesPublisher, PrioritiesSubscriber, ReplayStatsPublisher, ReplayStatsSubscriber,
    RolloutsPublisher, RolloutsSubscriber, TransitionsPublisher, TransitionsSubscriber,
    WeightsPublisher, WeightsSubscriber,
};
pub use error::TransportError;
pub use inlet::{Inlet, SliceSubscriber, ValueSubscriber};
pub use node::{run_prefix, CleanupReport, Transport};
pub use outlet::{Outlet, SlicePublisher, ValuePublisher};
pub use samples::{ActiveSample, PendingSample, SampleClient, SampleResponse, SampleServer};
