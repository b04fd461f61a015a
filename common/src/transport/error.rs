//! [`TransportError`], the one error of the transport, and the helper that turns iceoryx2's
//! errors into it.

use std::fmt::Debug;
use std::time::Duration;

use crate::wire::WireError;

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
    /// A send blocked by a full queue, or waiting for a subscriber, gave up because the process
    /// is stopping; the message was not delivered.
    #[error("service {service}: the send gave up waiting for room or a subscriber (the process is stopping)")]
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

pub(super) fn service_err(service: &str, operation: &'static str, e: impl Debug) -> TransportError {
    TransportError::Service {
        service: service.to_string(),
        operation,
        message: format!("{e:?}"),
    }
}
