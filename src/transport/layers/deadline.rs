//! Deadlines: a request is answered DEADLINE_EXCEEDED at its deadline, not CANCELLED.
//!
//! tonic answers an expired `grpc-timeout` with CANCELLED. This layer ends the request itself
//! just before tonic would, with DEADLINE_EXCEEDED; dropping the handler drops its queued jobs,
//! which the batchers then skip. The deadline is the caller's `grpc-timeout`, or for the reward
//! RPCs `--request-timeout` when that is sooner (health's Watch and reflection are streams that
//! may stay open). The deadline travels on as a [`Deadline`] extension, into the handler's
//! [`crate::tenancy::Caller`], so a request that cannot be served in time is refused
//! (`DEADLINE_TOO_SHORT`) before any work.

use std::convert::Infallible;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http::{HeaderMap, Request, Response};
use tonic::Code;
use tonic::body::Body;

use super::{Deadline, Inner, ResponseFuture, reward_rpc, take_ready};
use crate::error::status_for;

/// How much earlier than the caller's deadline the layer answers, so it beats tonic's timer.
const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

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

/// Adds deadlines to a service.
#[derive(Debug, Clone)]
pub(crate) struct DeadlineLayer {
    /// Deadline of a reward RPC whose caller sets none (or a later one).
    request_timeout: Option<Duration>,
}

impl DeadlineLayer {
    /// Ends reward RPCs after `request_timeout` at the latest, every request at its caller's.
    pub(crate) fn new(request_timeout: Option<Duration>) -> Self {
        Self { request_timeout }
    }
}

impl<S> tower::Layer<S> for DeadlineLayer {
    type Service = Deadlined<S>;

    fn layer(&self, inner: S) -> Deadlined<S> {
        Deadlined {
            inner,
            request_timeout: self.request_timeout,
        }
    }
}

/// The service made by [`DeadlineLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Deadlined<S> {
    inner: S,
    request_timeout: Option<Duration>,
}

impl<S: Inner> tower::Service<Request<Body>> for Deadlined<S> {
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<Body>) -> ResponseFuture {
        let started = Instant::now();
        let rpc = reward_rpc(request.uri().path());
        let server = rpc.and(self.request_timeout);
        let deadline = match (grpc_timeout(request.headers()), server) {
            (Some(caller), Some(server)) => Some(caller.min(server)),
            (caller, server) => caller.or(server),
        };
        request
            .extensions_mut()
            .insert(Deadline(deadline.map(|d| started + d)));
        let mut inner = take_ready(&mut self.inner);
        let call = inner.call(request);
        let Some(d) = deadline else {
            return Box::pin(call);
        };
        Box::pin(async move {
            match tokio::time::timeout(d.saturating_sub(DEADLINE_MARGIN), call).await {
                Ok(response) => response,
                Err(_) => {
                    if rpc.is_some() {
                        metrics::counter!("reward_deadline_estimate_misses_total").increment(1);
                    }
                    Ok(status_for(
                        Code::DeadlineExceeded,
                        "DEADLINE_EXCEEDED",
                        format!(
                            "the deadline of {} ms (the caller's, or --request-timeout) passed before the reply",
                            d.as_millis()
                        ),
                        &[],
                    )
                    .into_http())
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
