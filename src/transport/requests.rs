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
//! - **Admission.** At most `--max-concurrent-requests` reward RPCs run at once; one more is
//!   refused with RESOURCE_EXHAUSTED before its body is read. Request bodies take their bytes
//!   from one server-wide budget (`--max-inflight-request-bytes`), a whole message at once when
//!   its gRPC header arrives, and hold them until the request ends; a body that does not fit
//!   now is refused with RESOURCE_EXHAUSTED.
//!   Together these bound the memory that request messages can take.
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
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tonic::body::Body;
use tonic::{Code, Status};

/// The reward RPCs, as they appear in `/reward.v1.RewardService/<name>` paths.
const RPCS: [&str; 4] = ["Embed", "Similarity", "Info", "ScoreTrajectory"];

/// How much earlier than the caller's deadline the layer answers, so it beats tonic's timer.
const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// Requests in flight, shared by the layer and the shutdown logic.
#[derive(Debug, Default)]
pub struct InFlight {
    count: AtomicUsize,
    idle: Notify,
}

impl InFlight {
    /// Requests whose response has not been fully sent.
    pub fn count(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }

    /// Completes when no request is in flight.
    pub async fn drained(&self) {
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
pub struct RequestLimits {
    /// Most reward RPCs running at once.
    pub max_concurrent: usize,
    /// Deadline of a request whose caller sets none (or a later one).
    pub request_timeout: Option<Duration>,
    /// The API keys every RPC but health must carry; `None` lets anyone in.
    pub api_keys: Option<Arc<crate::transport::auth::ApiKeys>>,
    /// Most bytes of reward-RPC request bodies held at once, server-wide.
    pub max_request_bytes: u64,
}

/// Adds [`Requests`] accounting to a service.
#[derive(Debug, Clone)]
pub struct RequestsLayer {
    limits: RequestLimits,
    in_flight: Arc<InFlight>,
    running: Arc<AtomicUsize>,
    body_bytes: Arc<Semaphore>,
}

impl RequestsLayer {
    /// A layer enforcing `limits`, counting requests in `in_flight`.
    pub fn new(limits: RequestLimits, in_flight: Arc<InFlight>) -> Self {
        let bytes = (limits.max_request_bytes as usize).clamp(1, Semaphore::MAX_PERMITS);
        Self {
            limits,
            in_flight,
            running: Arc::new(AtomicUsize::new(0)),
            body_bytes: Arc::new(Semaphore::new(bytes)),
        }
    }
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
pub struct Requests<S> {
    inner: S,
    layer: RequestsLayer,
}

/// The metric label of a gRPC code.
pub fn code_label(code: Code) -> &'static str {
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
pub fn grpc_timeout(headers: &HeaderMap) -> Option<Duration> {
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
    _running: Option<RunningGuard>,
    /// The request body's bytes, counted until the request ends.
    _body: Arc<BodyState>,
    /// Marks the connection busy (not idle) until the request ends.
    _connection: Option<crate::transport::connection::ActiveGuard>,
}

impl Outcome {
    fn record(self, code: Code) {
        if let Some(rpc) = self.rpc {
            let status = code_label(code);
            metrics::counter!("reward_requests_total", "rpc" => rpc, "status" => status)
                .increment(1);
            metrics::histogram!("reward_request_duration_seconds", "rpc" => rpc, "status" => status)
                .record(self.started.elapsed().as_secs_f64());
        }
    }
}

struct RunningGuard(Arc<AtomicUsize>);

impl Drop for RunningGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Rewrites tonic's own size refusals to INVALID_ARGUMENT; returns the final code, if the
/// response carries its status in the headers (a trailers-only response).
fn fix_status(response: &mut Response<Body>) -> Option<Code> {
    let status = Status::from_header_map(response.headers())?;
    let oversize = match status.code() {
        Code::OutOfRange => true,
        Code::ResourceExhausted => status
            .message()
            .starts_with("Error decompressing: size limit"),
        _ => false,
    };
    if !oversize {
        return Some(status.code());
    }
    let fixed = Status::invalid_argument(status.message().to_string());
    let mut headers = HeaderMap::new();
    if fixed.add_header(&mut headers).is_ok() {
        for (name, value) in headers {
            if let Some(name) = name {
                response.headers_mut().insert(name, value);
            }
        }
    }
    Some(Code::InvalidArgument)
}

/// A response body that records the request's outcome when its trailers pass (or when it is
/// dropped unfinished: the caller went away).
struct Tracked {
    inner: Body,
    outcome: Option<Outcome>,
}

impl Tracked {
    fn finish(&mut self, code: Code) {
        if let Some(o) = self.outcome.take() {
            o.record(code);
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
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref() {
                    let code = Status::from_header_map(trailers).map_or(Code::Ok, |s| s.code());
                    self.finish(code);
                }
            }
            Poll::Ready(Some(Err(_))) => self.finish(Code::Internal),
            Poll::Ready(None) => self.finish(Code::Ok),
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
        self.finish(Code::Cancelled);
    }
}

/// What a request's body has done: bytes held from the budget, and whether it broke.
#[derive(Default)]
struct BodyState {
    /// The caller reset the stream mid-message.
    broken: std::sync::atomic::AtomicBool,
    held: std::sync::Mutex<Option<OwnedSemaphorePermit>>,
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
    /// The budget, for reward RPCs; `None` counts nothing.
    budget: Option<(Arc<Semaphore>, u64)>,
    /// Bytes taken for the message being received that have not arrived yet.
    reserved: u64,
    /// Whether the first frame has been looked at for a message header.
    header_seen: bool,
}

impl Watched {
    /// Bytes to take from the budget for a data frame of `n` bytes starting with `data`.
    fn bytes_to_take(&mut self, data: &[u8], limit: u64) -> u64 {
        let n = data.len() as u64;
        if !std::mem::replace(&mut self.header_seen, true) && data.len() >= 5 {
            let length = u32::from_be_bytes([data[1], data[2], data[3], data[4]]);
            let whole = 5 + u64::from(length);
            if whole <= limit && whole >= n {
                self.reserved = whole - n;
                return whole;
            }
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
                if let (Some(data), Some((budget, limit))) = (frame.data_ref(), self.budget.clone())
                {
                    let take = self.bytes_to_take(data, limit);
                    let n = u32::try_from(take).unwrap_or(u32::MAX);
                    match budget.try_acquire_many_owned(n) {
                        Ok(permit) => {
                            let mut held =
                                self.state.held.lock().unwrap_or_else(|p| p.into_inner());
                            match held.as_mut() {
                                Some(h) => h.merge(permit),
                                None => *held = Some(permit),
                            }
                        }
                        Err(_) => {
                            return Poll::Ready(Some(Err(Status::resource_exhausted(format!(
                                "the server holds its limit of {limit} bytes of request messages (--max-inflight-request-bytes); retry later"
                            )))));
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
            o.record(Code::Cancelled);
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

    fn call(&mut self, request: Request<Body>) -> Self::Future {
        let started = Instant::now();
        let path = request.uri().path();
        let rpc = path
            .strip_prefix("/reward.v1.RewardService/")
            .and_then(|name| RPCS.iter().copied().find(|r| *r == name));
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
            _body: body.clone(),
            _connection: connection,
        };
        // Health stays open for probes; everything else (the reward RPCs, which disclose model
        // paths, and reflection) needs a key when keys are configured.
        if let Some(keys) = &self.layer.limits.api_keys
            && !path.starts_with("/grpc.health.v1.Health/")
            && let Err(refused) = keys.check(request.headers())
        {
            metrics::counter!("reward_auth_refused_total", "reason" => refused.label())
                .increment(1);
            outcome.record(Code::Unauthenticated);
            let status = Status::unauthenticated(refused.to_string());
            return Box::pin(async move { Ok(status.into_http()) });
        }
        if rpc.is_some() {
            let running = self.layer.running.fetch_add(1, Ordering::SeqCst) + 1;
            outcome._running = Some(RunningGuard(self.layer.running.clone()));
            let limit = self.layer.limits.max_concurrent;
            if running > limit {
                outcome.record(Code::ResourceExhausted);
                let status = Status::resource_exhausted(format!(
                    "the server is running its limit of {limit} requests (--max-concurrent-requests); retry later"
                ));
                return Box::pin(async move { Ok(status.into_http()) });
            }
        }
        // Take the service that was driven ready, leave a fresh clone (tower's usual dance).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let budget = rpc.map(|_| {
            (
                self.layer.body_bytes.clone(),
                self.layer.limits.max_request_bytes,
            )
        });
        let request = request.map(|inner| {
            Body::new(Watched {
                inner,
                state: body.clone(),
                budget,
                reserved: 0,
                header_seen: false,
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
                        Err(_) => Status::deadline_exceeded(format!(
                            "the deadline of {} ms (the caller's, or --request-timeout) passed before the reply",
                            d.as_millis()
                        ))
                        .into_http(),
                    }
                }
            };
            let outcome = pending.0.take().expect("recorded once");
            if let Some(mut code) = fix_status(&mut response) {
                if code != Code::Ok && body.broken.load(Ordering::SeqCst) {
                    // The caller reset the stream mid-message: nobody reads this answer.
                    code = Code::Cancelled;
                }
                let (parts, body) = response.into_parts();
                outcome.record(code);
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
            reserved: 0,
            header_seen: false,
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
        // A header split across frames.
        let mut w = watched();
        assert_eq!(w.bytes_to_take(&[0, 0, 0], 4096), 3);
        assert_eq!(w.bytes_to_take(&[0; 10], 4096), 10);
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
    fn labels_match_the_metric_names_in_use() {
        assert_eq!(code_label(Code::DeadlineExceeded), "deadline_exceeded");
        assert_eq!(code_label(Code::InvalidArgument), "invalid_argument");
        assert_eq!(code_label(Code::ResourceExhausted), "resource_exhausted");
    }
}
