//! The subscribing side: [`Inlet`], the half every subscriber shares (connection upkeep,
//! header checks, rejection counting), [`SliceSubscriber`] (drain, fair drain, latest, latest
//! weights) and [`ValueSubscriber`], and how [`Transport`] makes them.

use std::collections::VecDeque;
use std::fmt::Debug;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::IceoryxSend;
use iceoryx2::prelude::{ipc, PortFactory};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::error::service_err;
use super::topology::ServiceSpec;
use super::{Transport, TransportError, ZeroCopySend};
use crate::wire::{Header, MessageKind, PolicyWeights, PolicyWeightsHeader, WireError, WireHeader};

impl Transport {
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

    pub(super) fn slice_inlet<T, H>(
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

    pub(super) fn value_inlet<T>(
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
