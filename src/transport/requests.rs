//! Every request, accounted for in one place: admission, deadline, status, metrics, drain.
//!
//! This tower layer sits in front of all gRPC services. It exists because the honest answer
//! for a request is only known at the HTTP level:
//! - **Counting.** A request whose caller goes away, or whose deadline passes, never returns from
//!   its handler, so a handler cannot count it. Here every reward RPC is counted in
//!   `reward_requests_total` with the status it really ended with, read from the response (or
//!   `cancelled` when the stream was dropped first).
//! - **Deadlines.** tonic answers an expired `grpc-timeout` with CANCELLED. This layer ends the
//!   request itself just before tonic would, with DEADLINE_EXCEEDED; dropping the handler drops
//!   its queued jobs, which the batchers then skip.
//! - **Tenants.** Each request is resolved to its tenant ([`crate::tenancy`]): the API key's,
//!   else the client certificate's common name (`--tenant-from-client-cert`), else the
//!   `x-reward-tenant` header, else the peer's IP address. The tenant and the deadline travel
//!   to the handler as a [`Caller`] in the request's extensions.
//! - **Admission.** At most `--max-concurrent-requests` reward RPCs run at once; one more is
//!   refused with RESOURCE_EXHAUSTED before its body is read. Request bodies take their bytes
//!   from one server-wide budget (`--max-inflight-request-bytes`), a whole message at once when
//!   its gRPC header arrives, and hold them until the request ends; a body that does not fit
//!   now is refused with RESOURCE_EXHAUSTED. Both are [`FairPool`]s: a tenant over its fair
//!   share is refused before one within it, and a key file's `max-concurrent` is a quota.
//!   Together these bound the memory that request messages can take.
//! - **Details.** Every error status leaves with `google.rpc.ErrorInfo` (and `RetryInfo` on
//!   RESOURCE_EXHAUSTED) in `grpc-status-details-bin`; a status made without them (tonic's
//!   own) gets an `ErrorInfo` named after its code here.
//! - **Codes.** tonic's own refusals of oversized messages (OUT_OF_RANGE, or RESOURCE_EXHAUSTED
//!   after decompression) are the caller's mistake: they become INVALID_ARGUMENT, so
//!   RESOURCE_EXHAUSTED only ever means "full now, retry later".
//! - **Authentication.** With `--api-key-file`, every RPC but `grpc.health.v1` must carry a valid
//!   `authorization: Bearer` key ([`crate::transport::auth`]); refusals are UNAUTHENTICATED and counted.
//! - **Drain.** Requests in flight (until their response body is sent) are counted, so shutdown
//!   waits for exactly those and not for idle connections.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http::{HeaderMap, Request, Response};
use http_body::Frame;
use tokio::sync::Notify;
use tonic::body::Body;
use tonic::{Code, Status};
use tonic_types::StatusExt;

use crate::error::{Pool, ServiceError, status_for};
use crate::tenancy::fair_pool::{FairPool, PoolPermit, PoolRefusal};
use crate::tenancy::tenant::{TenantBook, check_name};
use crate::tenancy::{Caller, Tenant};

/// The request header naming a tenant when no API keys are configured (cooperative).
pub(crate) const TENANT_HEADER: &str = "x-reward-tenant";

/// The reward RPCs, as they appear in `/reward.v1.RewardService/<name>` paths; a test checks
/// that this is every method of the proto's service.
const RPCS: [&str; 4] = ["Embed", "Similarity", "Info", "ScoreTrajectory"];

/// How much earlier than the caller's deadline the layer answers, so it beats tonic's timer.
const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// Requests in flight, shared by the layer and the shutdown logic.
#[derive(Debug, Default)]
pub(crate) struct InFlight {
    count: AtomicUsize,
    idle: Notify,
}

impl InFlight {
    /// Requests whose response has not been fully sent.
    pub(crate) fn count(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }

    /// Completes when no request is in flight.
    pub(crate) async fn drained(&self) {
        loop {
            let notified = self.idle.notified();
            if self.count() == 0 {
                return;
            }
            notified.await;
        }
    }

    fn enter(self: &Arc<Self>) -> InFlightGuard {
        self.count.fetch_add(1, Ordering::SeqCst);
        metrics::gauge!("reward_requests_in_flight").increment(1.0);
        InFlightGuard(self.clone())
    }
}

struct InFlightGuard(Arc<InFlight>);

impl Drop for InFlightGuard {
    fn drop(&mut self) {
        metrics::gauge!("reward_requests_in_flight").decrement(1.0);
        if self.0.count.fetch_sub(1, Ordering::SeqCst) == 1 {
            self.0.idle.notify_waiters();
        }
    }
}

/// The layer's settings.
#[derive(Debug, Clone)]
pub(crate) struct RequestLimits {
    /// Most reward RPCs running at once.
    pub max_concurrent: usize,
    /// Deadline of a request whose caller sets none (or a later one).
    pub request_timeout: Option<Duration>,
    /// The API keys every RPC but health must carry; `None` lets anyone in.
    pub api_keys: Option<Arc<crate::transport::auth::ApiKeys>>,
    /// Most bytes of reward-RPC request bodies held at once, server-wide.
    pub max_request_bytes: u64,
    /// Largest request message, in bytes (`--max-message-bytes`), named in refusals.
    pub max_message_bytes: usize,
    /// The part of each pool (0 to 1) kept for tenants within their fair share.
    pub fair_reserve: f64,
    /// Name tenants by their client certificate's common name (mutual TLS).
    pub tenant_from_client_cert: bool,
    /// The tenants known, and the label set.
    pub tenants: Arc<TenantBook>,
}

/// Adds [`Requests`] accounting to a service.
#[derive(Debug, Clone)]
pub(crate) struct RequestsLayer {
    limits: RequestLimits,
    in_flight: Arc<InFlight>,
    running: FairPool,
    body_bytes: FairPool,
    /// Recent duration of a successful reward RPC (an exponential average), in microseconds:
    /// the retry delay of a refusal for a full pool.
    recent_micros: Arc<std::sync::atomic::AtomicU64>,
}

impl RequestsLayer {
    /// A layer enforcing `limits`, counting requests in `in_flight`.
    pub(crate) fn new(limits: RequestLimits, in_flight: Arc<InFlight>) -> Self {
        Self {
            running: FairPool::new(limits.max_concurrent as u64, limits.fair_reserve),
            body_bytes: FairPool::new(limits.max_request_bytes, limits.fair_reserve),
            limits,
            in_flight,
            recent_micros: Arc::new(std::sync::atomic::AtomicU64::new(0)),
        }
    }

    /// The retry delay for a pool that is full now: about one recent request, 10 ms to 5 s.
    fn retry_after(&self) -> Duration {
        let us = self.recent_micros.load(Ordering::Relaxed);
        Duration::from_micros(us).clamp(Duration::from_millis(10), Duration::from_secs(5))
    }

    /// The tenant of a request, or why it names none that can be used.
    fn tenant(&self, request: &Request<Body>, keyed: Option<String>) -> Result<Tenant, Status> {
        let book = &self.limits.tenants;
        if let Some(name) = keyed {
            return Ok(book.resolve(&name));
        }
        let info = request
            .extensions()
            .get::<crate::transport::connection::ConnectionInfo>();
        if self.limits.tenant_from_client_cert
            && let Some(cn) = info.and_then(|i| i.client_cn.as_deref())
        {
            // A common name may hold spaces and more: only its safe characters name the tenant.
            let name: String = cn
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || "._:@-".contains(c) {
                        c
                    } else {
                        '_'
                    }
                })
                .take(crate::tenancy::tenant::MAX_TENANT_NAME)
                .collect();
            if !name.is_empty() {
                return Ok(book.resolve(&name));
            }
        }
        if let Some(value) = request.headers().get(TENANT_HEADER) {
            let name = value.to_str().map_err(|_| {
                status_for(
                    Code::InvalidArgument,
                    "INVALID_TENANT",
                    format!("the {TENANT_HEADER} header is not printable ASCII"),
                    &[("field", TENANT_HEADER.into())],
                )
            })?;
            check_name(name).map_err(|e| {
                status_for(
                    Code::InvalidArgument,
                    "INVALID_TENANT",
                    format!("the {TENANT_HEADER} header is unusable: {e}"),
                    &[("field", TENANT_HEADER.into())],
                )
            })?;
            return Ok(book.resolve(name));
        }
        let ip = info
            .and_then(|i| i.peer)
            .map_or_else(|| "unknown".to_string(), |p| p.ip().to_string());
        Ok(book.resolve(&ip))
    }
}

/// The status of a refusal by a [`FairPool`].
fn pool_refusal(
    pool: Pool,
    capacity: u64,
    tenant: &Tenant,
    refusal: PoolRefusal,
    retry_after: Duration,
) -> Status {
    let error = match refusal {
        PoolRefusal::Full { .. } => ServiceError::Busy {
            pool,
            capacity,
            retry_after,
        },
        PoolRefusal::OverShare { held, share } => ServiceError::OverShare {
            pool,
            tenant: tenant.name().to_string(),
            held,
            share,
            capacity,
            retry_after,
        },
        PoolRefusal::Quota { limit } => ServiceError::QuotaExceeded {
            tenant: tenant.name().to_string(),
            quota: "max-concurrent",
            limit,
            retry_after,
        },
    };
    error.into()
}

impl<S> tower::Layer<S> for RequestsLayer {
    type Service = Requests<S>;

    fn layer(&self, inner: S) -> Requests<S> {
        Requests {
            inner,
            layer: self.clone(),
        }
    }
}

/// The service made by [`RequestsLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Requests<S> {
    inner: S,
    layer: RequestsLayer,
}

/// The metric label of a gRPC code.
pub(crate) fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "ok",
        Code::Cancelled => "cancelled",
        Code::Unknown => "unknown",
        Code::InvalidArgument => "invalid_argument",
        Code::DeadlineExceeded => "deadline_exceeded",
        Code::NotFound => "not_found",
        Code::AlreadyExists => "already_exists",
        Code::PermissionDenied => "permission_denied",
        Code::ResourceExhausted => "resource_exhausted",
        Code::FailedPrecondition => "failed_precondition",
        Code::Aborted => "aborted",
        Code::OutOfRange => "out_of_range",
        Code::Unimplemented => "unimplemented",
        Code::Internal => "internal",
        Code::Unavailable => "unavailable",
        Code::DataLoss => "data_loss",
        Code::Unauthenticated => "unauthenticated",
    }
}

/// The caller's deadline from a `grpc-timeout` header (`<digits><unit>`), if any.
pub(crate) fn grpc_timeout(headers: &HeaderMap) -> Option<Duration> {
    let value = headers.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok().filter(|_| digits.len() <= 8)?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Records one finished reward RPC.
struct Outcome {
    rpc: Option<&'static str>,
    started: Instant,
    _in_flight: InFlightGuard,
    _running: Option<PoolPermit>,
    /// The tenant's metric label, once known.
    tenant: Option<Arc<str>>,
    recent_micros: Arc<std::sync::atomic::AtomicU64>,
    /// The request body's bytes, counted until the request ends.
    _body: Arc<BodyState>,
    /// Marks the connection busy (not idle) until the request ends.
    _connection: Option<crate::transport::connection::ActiveGuard>,
}

impl Outcome {
    /// Records the request's end with `code` and, for a refusal, its reason.
    fn record(self, code: Code, reason: Option<&str>) {
        if let Some(rpc) = self.rpc {
            let status = code_label(code);
            let elapsed = self.started.elapsed();
            metrics::counter!("reward_requests_total", "rpc" => rpc, "status" => status)
                .increment(1);
            metrics::histogram!("reward_request_duration_seconds", "rpc" => rpc, "status" => status)
                .record(elapsed.as_secs_f64());
            if let Some(label) = &self.tenant {
                let refused = reason.filter(|_| {
                    code == Code::ResourceExhausted || reason == Some("DEADLINE_TOO_SHORT")
                });
                crate::metrics::tenant_request(label, rpc, status, refused);
            }
            if code == Code::Ok {
                let us = elapsed.as_micros() as u64;
                let old = self.recent_micros.load(Ordering::Relaxed);
                let new = if old == 0 { us } else { (old * 15 + us) / 16 };
                self.recent_micros.store(new, Ordering::Relaxed);
            }
        }
    }
}

/// The `ErrorInfo` reason a status carries, if any.
fn reason_of(status: &Status) -> Option<String> {
    status
        .get_error_details()
        .error_info()
        .map(|info| info.reason.clone())
}

/// The reason given to a status that left without details: its code, upper case.
fn code_reason(code: Code) -> &'static str {
    match code {
        Code::InvalidArgument => "INVALID_REQUEST",
        Code::OutOfRange => "MESSAGE_TOO_LARGE",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Unavailable => "UNAVAILABLE",
        Code::Unauthenticated => "UNAUTHENTICATED",
        Code::Cancelled => "CANCELLED",
        Code::Internal => "INTERNAL",
        _ => "UNKNOWN",
    }
}

/// Writes `status` (its code, message and details) into `headers`.
fn write_status(status: &Status, headers: &mut HeaderMap) {
    let mut fresh = HeaderMap::new();
    if status.add_header(&mut fresh).is_ok() {
        for (name, value) in fresh {
            if let Some(name) = name {
                headers.insert(name, value);
            }
        }
    }
}

/// Gives a non-OK status in `headers` an `ErrorInfo` if it has none; returns the code and reason.
fn ensure_details(headers: &mut HeaderMap) -> Option<(Code, Option<String>)> {
    let status = Status::from_header_map(headers)?;
    if status.code() == Code::Ok {
        return Some((Code::Ok, None));
    }
    if let Some(reason) = reason_of(&status) {
        return Some((status.code(), Some(reason)));
    }
    let reason = code_reason(status.code());
    let fixed = status_for(status.code(), reason, status.message().to_string(), &[]);
    write_status(&fixed, headers);
    Some((status.code(), Some(reason.to_string())))
}

/// Rewrites tonic's own size refusals to INVALID_ARGUMENT (`MESSAGE_TOO_LARGE`) and gives
/// every error details; returns the final code and reason, if the response carries its status
/// in the headers (a trailers-only response).
fn fix_status(
    response: &mut Response<Body>,
    max_message_bytes: usize,
) -> Option<(Code, Option<String>)> {
    let status = Status::from_header_map(response.headers())?;
    let oversize = match status.code() {
        Code::OutOfRange => true,
        Code::ResourceExhausted => status
            .message()
            .starts_with("Error decompressing: size limit"),
        _ => false,
    };
    if !oversize {
        return ensure_details(response.headers_mut());
    }
    let fixed = status_for(
        Code::InvalidArgument,
        "MESSAGE_TOO_LARGE",
        status.message().to_string(),
        &[
            ("flag", "--max-message-bytes".into()),
            ("limit", max_message_bytes.to_string()),
        ],
    );
    write_status(&fixed, response.headers_mut());
    Some((Code::InvalidArgument, Some("MESSAGE_TOO_LARGE".into())))
}

/// A response body that records the request's outcome when its trailers pass (or when it is
/// dropped unfinished: the caller went away).
struct Tracked {
    inner: Body,
    outcome: Option<Outcome>,
}

impl Tracked {
    fn finish(&mut self, code: Code, reason: Option<&str>) {
        if let Some(o) = self.outcome.take() {
            o.record(code, reason);
        }
    }
}

impl http_body::Body for Tracked {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let mut polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &mut polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_mut() {
                    let (code, reason) = ensure_details(trailers).unwrap_or((Code::Ok, None));
                    self.finish(code, reason.as_deref());
                }
            }
            Poll::Ready(Some(Err(_))) => self.finish(Code::Internal, None),
            Poll::Ready(None) => self.finish(Code::Ok, None),
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

impl Drop for Tracked {
    fn drop(&mut self) {
        self.finish(Code::Cancelled, None);
    }
}

/// What a request's body has done: bytes held from the budget, and whether it broke.
#[derive(Default)]
struct BodyState {
    /// The caller reset the stream mid-message.
    broken: std::sync::atomic::AtomicBool,
    held: std::sync::Mutex<Option<PoolPermit>>,
}

/// A request body that takes its bytes from the server-wide budget, and notes when it fails
/// (the caller reset the stream mid-message).
///
/// A message's bytes are taken all at once when its 5-byte gRPC header (flag, big-endian
/// length) arrives, when the whole message fits the budget: taken piece by piece as they
/// arrive, concurrent messages could each hold part of the budget and all be refused, none
/// able to finish. Bytes beyond what a header announced (a header split across frames, a
/// length over the budget, which the message-size limit then refuses) are taken as they come.
struct Watched {
    inner: Body,
    state: Arc<BodyState>,
    /// The budget and the tenant charged, for reward RPCs; `None` counts nothing.
    budget: Option<(FairPool, Tenant)>,
    /// When a refusal should be retried.
    retry_after: Duration,
    /// Bytes taken for the message being received that have not arrived yet.
    reserved: u64,
    /// Whether the message header has been read whole.
    header_seen: bool,
    /// The message header's bytes gathered so far (at most 5).
    header: Vec<u8>,
    /// Bytes that arrived before the header was whole (not yet taken).
    charged: u64,
}

impl Watched {
    /// Bytes to take from the budget for a data frame of `n` bytes starting with `data`.
    ///
    /// The 5-byte message header may be split across frames (several streams share a
    /// connection's flow-control window, so a first frame can be tiny): its bytes are gathered,
    /// free (at most 4 bytes a stream), until all 5 are in, and then the whole message is taken
    /// at once. Charging those few bytes early would make a pool that is otherwise empty look
    /// busy, and refuse a large message an empty pool admits.
    fn bytes_to_take(&mut self, data: &[u8], limit: u64) -> u64 {
        let n = data.len() as u64;
        if !self.header_seen {
            let need = 5 - self.header.len();
            self.header.extend_from_slice(&data[..need.min(data.len())]);
            if self.header.len() < 5 {
                self.charged += n;
                return 0;
            }
            self.header_seen = true;
            let h = &self.header;
            let length = u32::from_be_bytes([h[1], h[2], h[3], h[4]]);
            let whole = 5 + u64::from(length);
            let already = self.charged;
            if whole <= limit && whole >= already + n {
                self.reserved = whole - already - n;
                return whole;
            }
            // No whole-message reservation: the bytes that came free are taken now.
            return n + already;
        }
        let covered = n.min(self.reserved);
        self.reserved -= covered;
        n - covered
    }
}

impl http_body::Body for Watched {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Err(_))) => self.state.broken.store(true, Ordering::SeqCst),
            Poll::Ready(Some(Ok(frame))) => {
                if let (Some(data), Some((budget, tenant))) =
                    (frame.data_ref(), self.budget.clone())
                {
                    let limit = budget.capacity();
                    let take = self.bytes_to_take(data, limit);
                    match budget.try_acquire(tenant.key(), tenant.weight(), None, take) {
                        Ok(permit) => {
                            let mut held =
                                self.state.held.lock().unwrap_or_else(|p| p.into_inner());
                            match held.as_mut() {
                                Some(h) => h.merge(permit),
                                None => *held = Some(permit),
                            }
                        }
                        Err(refusal) => {
                            return Poll::Ready(Some(Err(pool_refusal(
                                Pool::RequestBytes,
                                limit,
                                &tenant,
                                refusal,
                                self.retry_after,
                            ))));
                        }
                    }
                }
            }
            _ => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Records `Cancelled` if the request future is dropped before it answers.
struct Pending(Option<Outcome>);

impl Drop for Pending {
    fn drop(&mut self) {
        if let Some(o) = self.0.take() {
            o.record(Code::Cancelled, None);
        }
    }
}

impl<S> tower::Service<Request<Body>> for Requests<S>
where
    S: tower::Service<Request<Body>, Response = Response<Body>, Error = Infallible>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
{
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response<Body>, Infallible>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<Body>) -> Self::Future {
        let started = Instant::now();
        let path = request.uri().path();
        let rpc = path
            .strip_prefix("/reward.v1.RewardService/")
            .and_then(|name| RPCS.iter().copied().find(|r| *r == name));
        let health = path.starts_with("/grpc.health.v1.Health/");
        // The server's own deadline applies to the reward RPCs only: health's Watch and
        // reflection are streams that may stay open.
        let server_deadline = rpc.and(self.layer.limits.request_timeout);
        let deadline = match (grpc_timeout(request.headers()), server_deadline) {
            (Some(caller), Some(server)) => Some(caller.min(server)),
            (caller, server) => caller.or(server),
        };
        let in_flight = self.layer.in_flight.enter();
        let connection = request
            .extensions()
            .get::<crate::transport::connection::ConnectionInfo>()
            .map(|c| c.state.enter());
        let body = Arc::new(BodyState::default());
        let mut outcome = Outcome {
            rpc,
            started,
            _in_flight: in_flight,
            _running: None,
            tenant: None,
            recent_micros: self.layer.recent_micros.clone(),
            _body: body.clone(),
            _connection: connection,
        };
        let refuse = |outcome: Outcome, status: Status| -> Self::Future {
            outcome.record(status.code(), reason_of(&status).as_deref());
            Box::pin(async move { Ok(status.into_http()) })
        };
        // Health stays open for probes; everything else (the reward RPCs, which disclose model
        // paths, and reflection) needs a key when keys are configured.
        let mut keyed = None;
        if let Some(keys) = &self.layer.limits.api_keys
            && !health
        {
            match keys.check(request.headers()) {
                Ok(tenant) => keyed = Some(tenant),
                Err(refused) => {
                    metrics::counter!("reward_auth_refused_total", "reason" => refused.label())
                        .increment(1);
                    let reason = match refused {
                        crate::transport::auth::AuthError::Missing => "MISSING_API_KEY",
                        crate::transport::auth::AuthError::Invalid => "INVALID_API_KEY",
                    };
                    let status =
                        status_for(Code::Unauthenticated, reason, refused.to_string(), &[]);
                    return refuse(outcome, status);
                }
            }
        }
        let mut budget = None;
        if rpc.is_some() {
            let tenant = match self.layer.tenant(&request, keyed) {
                Ok(t) => t,
                Err(status) => return refuse(outcome, status),
            };
            outcome.tenant = Some(tenant.label_arc().clone());
            let limit = self.layer.limits.max_concurrent as u64;
            let quota = tenant.max_concurrent().map(|n| n as u64);
            match self
                .layer
                .running
                .try_acquire(tenant.key(), tenant.weight(), quota, 1)
            {
                Ok(permit) => outcome._running = Some(permit),
                Err(refusal) => {
                    let status = pool_refusal(
                        Pool::Requests,
                        limit,
                        &tenant,
                        refusal,
                        self.layer.retry_after(),
                    );
                    return refuse(outcome, status);
                }
            }
            crate::metrics::tenant_share(
                tenant.label(),
                self.layer.running.share_of(tenant.name(), tenant.weight()),
            );
            request.extensions_mut().insert(Caller {
                tenant: tenant.clone(),
                deadline: deadline.map(|d| started + d),
            });
            budget = Some((self.layer.body_bytes.clone(), tenant));
        }
        // Take the service that was driven ready, leave a fresh clone (tower's usual dance).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let retry_after = self.layer.retry_after();
        let max_message_bytes = self.layer.limits.max_message_bytes;
        let request = request.map(|inner| {
            Body::new(Watched {
                inner,
                state: body.clone(),
                budget,
                retry_after,
                reserved: 0,
                header_seen: false,
                header: Vec::with_capacity(5),
                charged: 0,
            })
        });
        Box::pin(async move {
            let mut pending = Pending(Some(outcome));
            let call = inner.call(request);
            let mut response = match deadline {
                None => call.await?,
                Some(d) => {
                    match tokio::time::timeout(d.saturating_sub(DEADLINE_MARGIN), call).await {
                        Ok(r) => r?,
                        Err(_) => {
                            if rpc.is_some() {
                                metrics::counter!("reward_deadline_estimate_misses_total")
                                    .increment(1);
                            }
                            status_for(
                                Code::DeadlineExceeded,
                                "DEADLINE_EXCEEDED",
                                format!(
                                    "the deadline of {} ms (the caller's, or --request-timeout) passed before the reply",
                                    d.as_millis()
                                ),
                                &[],
                            )
                            .into_http()
                        }
                    }
                }
            };
            let outcome = pending.0.take().expect("recorded once");
            if let Some((mut code, reason)) = fix_status(&mut response, max_message_bytes) {
                if code != Code::Ok && body.broken.load(Ordering::SeqCst) {
                    // The caller reset the stream mid-message: nobody reads this answer.
                    code = Code::Cancelled;
                }
                let (parts, body) = response.into_parts();
                outcome.record(code, reason.as_deref());
                return Ok(Response::from_parts(parts, body));
            }
            Ok(response.map(|inner| {
                Body::new(Tracked {
                    inner,
                    outcome: Some(outcome),
                })
            }))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn watched() -> Watched {
        Watched {
            inner: Body::empty(),
            state: Arc::default(),
            budget: None,
            retry_after: Duration::ZERO,
            reserved: 0,
            header_seen: false,
            header: Vec::new(),
            charged: 0,
        }
    }

    /// A gRPC message frame: flag, big-endian length, then the first `sent` bytes.
    fn message(length: u32, sent: usize) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend(length.to_be_bytes());
        m.resize(5 + sent, 7);
        m
    }

    #[test]
    fn a_message_is_taken_whole_when_its_header_arrives() {
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&message(1000, 100), 4096), 1005);
        assert_eq!(w.bytes_to_take(&[0; 600], 4096), 0, "already taken");
        assert_eq!(w.bytes_to_take(&[0; 300], 4096), 0);
        assert_eq!(
            w.bytes_to_take(&[0; 50], 4096),
            50,
            "beyond the header's length"
        );
    }

    #[test]
    fn without_a_usable_header_bytes_are_taken_as_they_come() {
        // Over the budget: the message-size limit refuses it; count what arrives.
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&message(10_000, 100), 4096), 105);
        assert_eq!(w.bytes_to_take(&[0; 100], 4096), 100);
        // A header split across frames whose message is shorter than what arrives.
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&[0, 0, 0], 4096), 0);
        assert_eq!(w.bytes_to_take(&[0; 10], 4096), 13);
    }

    #[test]
    fn a_header_split_across_frames_still_takes_the_whole_message_at_once() {
        let mut w = watched();
        let m = message(1000, 100);
        assert_eq!(
            w.bytes_to_take(&m[..2], 4096),
            0,
            "free until the header is whole"
        );
        assert_eq!(w.bytes_to_take(&m[2..4], 4096), 0);
        // The fifth byte completes the header: the whole 1005 bytes at once.
        assert_eq!(w.bytes_to_take(&m[4..], 4096), 1005);
        assert_eq!(w.bytes_to_take(&[0; 900], 4096), 0, "already taken");
    }

    #[test]
    fn grpc_timeouts_parse_in_every_unit() {
        let parse = |v: &str| {
            let mut h = HeaderMap::new();
            h.insert("grpc-timeout", v.parse().unwrap());
            grpc_timeout(&h)
        };
        assert_eq!(parse("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse("x"), None);
        assert_eq!(parse("123456789S"), None);
        assert_eq!(grpc_timeout(&HeaderMap::new()), None);
    }

    #[test]
    fn the_rpc_list_is_every_method_of_the_reward_service() {
        use prost::Message;
        let set = prost_types::FileDescriptorSet::decode(crate::proto::FILE_DESCRIPTOR_SET)
            .expect("the descriptor set decodes");
        let mut methods: Vec<String> = set
            .file
            .iter()
            .flat_map(|f| &f.service)
            .filter(|s| s.name() == "RewardService")
            .flat_map(|s| s.method.iter().map(|m| m.name().to_string()))
            .collect();
        methods.sort();
        let mut listed: Vec<String> = RPCS.iter().map(|s| s.to_string()).collect();
        listed.sort();
        assert_eq!(
            methods, listed,
            "a new RPC needs a place in RPCS: deadlines, limits and metrics"
        );
    }

    #[test]
    fn labels_match_the_metric_names_in_use() {
        assert_eq!(code_label(Code::DeadlineExceeded), "deadline_exceeded");
        assert_eq!(code_label(Code::InvalidArgument), "invalid_argument");
        assert_eq!(code_label(Code::ResourceExhausted), "resource_exhausted");
    }
}
