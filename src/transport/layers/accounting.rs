//! The outermost layer: every request counted in flight, every reward RPC recorded with the
//! status it really ended with, every error given details and the right code.
//!
//! A request whose caller goes away, or whose deadline passes, never returns from its handler,
//! so a handler cannot count it. Here the status is read from the response (its headers for a
//! trailers-only answer, else its trailers), or `cancelled` when the response or the request
//! future is dropped unfinished. The layer also:
//! - gives a status made without details (tonic's own) an `ErrorInfo` named after its code;
//! - turns tonic's own refusals of oversized messages (OUT_OF_RANGE, or RESOURCE_EXHAUSTED
//!   after decompression) into INVALID_ARGUMENT `MESSAGE_TOO_LARGE`, so RESOURCE_EXHAUSTED only
//!   ever means "full now, retry later";
//! - counts requests in flight until their response body is sent, so shutdown waits for exactly
//!   those and not for idle connections, and marks the connection busy meanwhile.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Instant;

use http::{HeaderMap, Request, Response};
use http_body::Frame;
use tokio::sync::Notify;
use tonic::body::Body;
use tonic::{Code, Status};
use tonic_types::StatusExt;

use super::{Inner, RecentLatency, ResponseFuture, Ticket, reward_rpc, take_ready};
use crate::error::status_for;
use crate::transport::connection::{ActiveGuard, ConnectionInfo};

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

/// Adds accounting to a service.
#[derive(Debug, Clone)]
pub(crate) struct AccountingLayer {
    in_flight: Arc<InFlight>,
    recent: Arc<RecentLatency>,
    /// Largest request message, in bytes (`--max-message-bytes`), named in size refusals.
    max_message_bytes: usize,
}

impl AccountingLayer {
    /// Counts requests in `in_flight`, successful durations in `recent`.
    pub(crate) fn new(
        in_flight: Arc<InFlight>,
        recent: Arc<RecentLatency>,
        max_message_bytes: usize,
    ) -> Self {
        Self {
            in_flight,
            recent,
            max_message_bytes,
        }
    }
}

impl<S> tower::Layer<S> for AccountingLayer {
    type Service = Accounting<S>;

    fn layer(&self, inner: S) -> Accounting<S> {
        Accounting {
            inner,
            layer: self.clone(),
        }
    }
}

/// The service made by [`AccountingLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Accounting<S> {
    inner: S,
    layer: AccountingLayer,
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

/// Records one finished request (metrics for reward RPCs only).
struct Outcome {
    rpc: Option<&'static str>,
    started: Instant,
    ticket: Arc<Ticket>,
    recent: Arc<RecentLatency>,
    _in_flight: InFlightGuard,
    /// Marks the connection busy (not idle) until the request ends.
    _connection: Option<ActiveGuard>,
}

impl Outcome {
    /// Records the request's end with `code` and, for a refusal, its reason.
    fn record(self, code: Code, reason: Option<&str>) {
        // The slot and bytes go back the moment the answer is out, whenever the request's body
        // and extensions (which share the ticket) are dropped.
        self.ticket.release();
        let Some(rpc) = self.rpc else { return };
        let status = code_label(code);
        let elapsed = self.started.elapsed();
        metrics::counter!("reward_requests_total", "rpc" => rpc, "status" => status).increment(1);
        metrics::histogram!("reward_request_duration_seconds", "rpc" => rpc, "status" => status)
            .record(elapsed.as_secs_f64());
        if let Some(label) = self.ticket.tenant_label() {
            let refused = reason.filter(|_| {
                code == Code::ResourceExhausted || reason == Some("DEADLINE_TOO_SHORT")
            });
            crate::metrics::tenant_request(label, rpc, status, refused);
        }
        if code == Code::Ok {
            self.recent.record(elapsed);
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

/// Records `Cancelled` if the request future is dropped before it answers.
struct Pending(Option<Outcome>);

impl Drop for Pending {
    fn drop(&mut self) {
        if let Some(o) = self.0.take() {
            o.record(Code::Cancelled, None);
        }
    }
}

impl<S: Inner> tower::Service<Request<Body>> for Accounting<S> {
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<Body>) -> ResponseFuture {
        let ticket = Arc::new(Ticket::default());
        request.extensions_mut().insert(ticket.clone());
        let outcome = Outcome {
            rpc: reward_rpc(request.uri().path()),
            started: Instant::now(),
            ticket: ticket.clone(),
            recent: self.layer.recent.clone(),
            _in_flight: self.layer.in_flight.enter(),
            _connection: request
                .extensions()
                .get::<ConnectionInfo>()
                .map(|c| c.state.enter()),
        };
        let mut inner = take_ready(&mut self.inner);
        let max_message_bytes = self.layer.max_message_bytes;
        Box::pin(async move {
            let mut pending = Pending(Some(outcome));
            let mut response = inner.call(request).await?;
            let outcome = pending.0.take().expect("recorded once");
            if let Some((mut code, reason)) = fix_status(&mut response, max_message_bytes) {
                if code != Code::Ok && ticket.body_broken() {
                    // The caller reset the stream mid-message: nobody reads this answer.
                    code = Code::Cancelled;
                }
                outcome.record(code, reason.as_deref());
                return Ok(response);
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

    #[test]
    fn labels_match_the_metric_names_in_use() {
        assert_eq!(code_label(Code::DeadlineExceeded), "deadline_exceeded");
        assert_eq!(code_label(Code::InvalidArgument), "invalid_argument");
        assert_eq!(code_label(Code::ResourceExhausted), "resource_exhausted");
    }

    #[test]
    fn tonic_size_refusals_become_invalid_argument_with_the_flag() {
        let mut response = Status::out_of_range("message too large").into_http::<Body>();
        let (code, reason) = fix_status(&mut response, 1024).expect("a trailers-only status");
        assert_eq!(code, Code::InvalidArgument);
        assert_eq!(reason.as_deref(), Some("MESSAGE_TOO_LARGE"));
        let status = Status::from_header_map(response.headers()).unwrap();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert_eq!(
            status.get_error_details().error_info().unwrap().metadata["flag"],
            "--max-message-bytes"
        );
    }

    #[test]
    fn a_status_without_details_gets_one_named_after_its_code() {
        let mut response = Status::unimplemented("no such method").into_http::<Body>();
        let (code, reason) = fix_status(&mut response, 1024).unwrap();
        assert_eq!(code, Code::Unimplemented);
        assert_eq!(reason.as_deref(), Some("UNIMPLEMENTED"));
        let status = Status::from_header_map(response.headers()).unwrap();
        assert_eq!(reason_of(&status).as_deref(), Some("UNIMPLEMENTED"));
    }
}
