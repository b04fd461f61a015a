//! The publishing side: [`Outlet`], the half every publisher shares (sequence numbers, the
//! no-silent-drop delivery rule, the linger on close), [`SlicePublisher`] and
//! [`ValuePublisher`] with each message's `publish`, and how [`Transport`] makes them.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::IceoryxSend;
use iceoryx2::prelude::{ipc, AllocationStrategy, BackpressureStrategy, PortFactory};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::error::service_err;
use super::topology::{Overflow, ServiceSpec};
use super::{Transport, TransportError, ZeroCopySend};
use crate::wire::{
    Header, MessageKind, PolicyVersion, PolicyWeightsHeader, PriorityUpdate, SenderId, Transition,
    WireHeader,
};
use crate::wire::{RolloutHeader, SegmentLayout};
use crate::Shutdown;

impl Transport {
    fn strategy(spec: &ServiceSpec) -> BackpressureStrategy {
        match spec.overflow {
            Overflow::Block => BackpressureStrategy::RetryUntilDelivered,
            Overflow::ReplaceOldest => BackpressureStrategy::DiscardData,
        }
    }

    pub(super) fn slice_outlet<T, H>(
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

    pub(super) fn value_outlet<T>(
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
}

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
            // whose buffer is full. Resend the same message; the order is kept. A process that
            // is stopping does not wait for a subscriber that may never come (its launcher and
            // the replay server died with it): the message is given up, and counted so.
            if self.give_up.as_ref().is_some_and(Shutdown::is_triggered) {
                return Err(TransportError::GaveUp {
                    service: self.service.clone(),
                });
            }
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
pub struct SlicePublisher<T: Debug + ZeroCopySend + Copy + 'static, H: WireHeader>(
    pub(super) Outlet<[T], H>,
);

/// Publishes single values `T` with a [`Header`].
pub struct ValuePublisher<T: Debug + ZeroCopySend + Copy + 'static>(pub(super) Outlet<T, Header>);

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
