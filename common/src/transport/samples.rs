//! The `samples` request/response service: the learner's [`SampleClient`] (requests, waits,
//! [`SampleResponse`]s borrowed from shared memory) and the replay server's [`SampleServer`]
//! (validated requests, batches written straight into the response).

use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::{ipc, AllocationStrategy, PortFactory, ServiceName};
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use super::error::service_err;
use super::node::eight_bytes;
use super::topology::Pattern;
use super::{Transport, TransportError};
use crate::wire::{
    BatchLayout, Header, MessageKind, PolicyVersion, SampleRequest, SampleStatus, SampledBatch,
    SampledBatchHeader, SampledBatchMut, SenderId, WireError,
};

impl Transport {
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

type SamplesFactory = ReqResFactory<ipc::Service, SampleRequest, (), [u8], SampledBatchHeader>;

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
