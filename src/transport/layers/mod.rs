//! The request layers: one concern each, composed with `tower::ServiceBuilder` in
//! [`crate::server`], outermost first:
//!
//! 1. [`accounting`]: counts every request in flight (shutdown drains exactly those), records
//!    each reward RPC in `reward_requests_total` with the status it really ended with (read
//!    from the response, or `cancelled` when the caller went away first), and gives every error
//!    `google.rpc` details and the right code.
//! 2. [`deadline`]: ends a request at the caller's deadline (or `--request-timeout`) with
//!    DEADLINE_EXCEEDED, just before tonic would answer CANCELLED.
//! 3. [`authentication`]: with `--api-key-file`, every RPC but health needs a valid key.
//! 4. [`admission`]: resolves the tenant and takes a request slot from the fair pool, waiting
//!    for one in fair order when they are all taken, or refuses with RESOURCE_EXHAUSTED; all
//!    before the body is read.
//! 5. [`body_budget`]: request bodies take their bytes from the server-wide fair budget.
//!
//! The layers share what they learn about a request through its extensions: the
//! [`Ticket`] made by accounting (the tenant's label, the pool permits held until the request
//! ends, whether the body broke), the [`Deadline`], the key's tenant, and the
//! [`crate::tenancy::Caller`] that the handler reads. A layer that refuses answers with a
//! trailers-only status response, which accounting reads like any other answer.

pub(crate) mod accounting;
pub(crate) mod admission;
pub(crate) mod authentication;
pub(crate) mod body_budget;
pub(crate) mod deadline;

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http::{Request, Response};
use tonic::Status;
use tonic::body::Body;

use crate::tenancy::fair_pool::PoolPermit;

/// The reward RPCs, as they appear in `/reward.v1.RewardService/<name>` paths; a test checks
/// that this is every method of the proto's service.
const RPCS: [&str; 4] = ["Embed", "Similarity", "Info", "ScoreTrajectory"];

/// The reward RPC a request path names, if it names one.
pub(crate) fn reward_rpc(path: &str) -> Option<&'static str> {
    path.strip_prefix("/reward.v1.RewardService/")
        .and_then(|name| RPCS.iter().copied().find(|r| *r == name))
}

/// Whether a request path is a gRPC health check (open without a key, no server deadline).
pub(crate) fn is_health(path: &str) -> bool {
    path.starts_with("/grpc.health.v1.Health/")
}

/// What the layers learn about one request, shared through its extensions; made by
/// [`accounting`], which holds it until the request ends.
#[derive(Debug, Default)]
pub(crate) struct Ticket {
    /// The tenant's metric label, once [`admission`] knows it.
    tenant_label: OnceLock<Arc<str>>,
    /// The caller reset the stream mid-message.
    body_broken: AtomicBool,
    /// Pool permits (a request slot, body bytes) held until the request ends ([`Ticket::release`]).
    held: Mutex<Vec<PoolPermit>>,
}

impl Ticket {
    /// Notes the tenant's metric label.
    pub(crate) fn set_tenant_label(&self, label: Arc<str>) {
        let _ = self.tenant_label.set(label);
    }

    /// The tenant's metric label, if the request got that far.
    pub(crate) fn tenant_label(&self) -> Option<&Arc<str>> {
        self.tenant_label.get()
    }

    /// Keeps `permit` until the request ends.
    pub(crate) fn hold(&self, permit: PoolPermit) {
        self.held
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(permit);
    }

    /// Adds `permit` to the body-bytes permit already held (the last one), or holds it.
    pub(crate) fn hold_more(&self, permit: PoolPermit) {
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        match held.last_mut().filter(|h| h.same_pool(&permit)) {
            Some(last) => last.merge(permit),
            None => held.push(permit),
        }
    }

    /// Gives back every permit held: the request has ended (its answer is sent, or its caller
    /// left), even if its body or extensions are dropped later.
    pub(crate) fn release(&self) {
        self.held.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }

    /// Notes that the request body failed (the caller reset the stream).
    pub(crate) fn mark_body_broken(&self) {
        self.body_broken.store(true, Ordering::SeqCst);
    }

    /// Whether the request body failed.
    pub(crate) fn body_broken(&self) -> bool {
        self.body_broken.load(Ordering::SeqCst)
    }
}

/// The ticket of a request (every request passing accounting has one).
pub(crate) fn ticket_of(request: &Request<Body>) -> Arc<Ticket> {
    request
        .extensions()
        .get::<Arc<Ticket>>()
        .cloned()
        .unwrap_or_default()
}

/// When the request must be answered by, set by [`deadline`]; `None`: no deadline.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Deadline(pub Option<Instant>);

/// Recent duration of a successful reward RPC (an exponential average): the retry delay of a
/// refusal for a full pool. Written by [`accounting`], read by the pools' layers.
#[derive(Debug, Default)]
pub(crate) struct RecentLatency(AtomicU64);

impl RecentLatency {
    /// Folds one successful request's duration into the average.
    pub(crate) fn record(&self, elapsed: Duration) {
        let us = elapsed.as_micros() as u64;
        let old = self.0.load(Ordering::Relaxed);
        let new = if old == 0 { us } else { (old * 15 + us) / 16 };
        self.0.store(new, Ordering::Relaxed);
    }

    /// The retry delay for a pool that is full now: about one recent request, 10 ms to 5 s.
    pub(crate) fn retry_after(&self) -> Duration {
        let us = self.0.load(Ordering::Relaxed);
        Duration::from_micros(us).clamp(Duration::from_millis(10), Duration::from_secs(5))
    }
}

/// The service each layer wraps: the next layer, or tonic's routes.
pub(crate) trait Inner:
    tower::Service<
        Request<Body>,
        Response = Response<Body>,
        Error = Infallible,
        Future: Send + 'static,
    > + Clone
    + Send
    + 'static
{
}

impl<S> Inner for S where
    S: tower::Service<
            Request<Body>,
            Response = Response<Body>,
            Error = Infallible,
            Future: Send + 'static,
        > + Clone
        + Send
        + 'static
{
}

/// Takes the service that was driven ready and leaves a fresh clone in its place (tower's
/// usual dance: the clone may not be ready).
pub(crate) fn take_ready<S: Clone>(slot: &mut S) -> S {
    let clone = slot.clone();
    std::mem::replace(slot, clone)
}

/// A check made on each request before the inner service sees it: it lets the request through
/// (perhaps with more extensions or a wrapped body) or answers it with a status.
pub(crate) trait Check: Clone + Send + Sync + 'static {
    /// Lets `request` through, or says why not.
    fn check(&self, request: &mut Request<Body>) -> Result<(), Status>;
}

/// The tower layer of a [`Check`].
#[derive(Debug, Clone)]
pub(crate) struct CheckLayer<C>(pub C);

impl<S, C: Clone> tower::Layer<S> for CheckLayer<C> {
    type Service = Checked<S, C>;

    fn layer(&self, inner: S) -> Checked<S, C> {
        Checked {
            inner,
            check: self.0.clone(),
        }
    }
}

/// The service made by a [`CheckLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Checked<S, C> {
    inner: S,
    check: C,
}

/// The boxed future every layer's service returns.
pub(crate) type ResponseFuture =
    Pin<Box<dyn Future<Output = Result<Response<Body>, Infallible>> + Send>>;

impl<S: Inner, C: Check> tower::Service<Request<Body>> for Checked<S, C> {
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<Body>) -> ResponseFuture {
        match self.check.check(&mut request) {
            Ok(()) => Box::pin(take_ready(&mut self.inner).call(request)),
            Err(status) => Box::pin(async move { Ok(status.into_http()) }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn reward_rpcs_are_named_by_their_path_only() {
        assert_eq!(reward_rpc("/reward.v1.RewardService/Embed"), Some("Embed"));
        assert_eq!(reward_rpc("/reward.v1.RewardService/Nope"), None);
        assert_eq!(reward_rpc("/other.Service/Embed"), None);
        assert!(is_health("/grpc.health.v1.Health/Check"));
    }

    #[test]
    fn the_retry_delay_follows_recent_requests_within_bounds() {
        let recent = RecentLatency::default();
        assert_eq!(recent.retry_after(), Duration::from_millis(10));
        recent.record(Duration::from_millis(100));
        assert_eq!(recent.retry_after(), Duration::from_millis(100));
        recent.record(Duration::from_millis(260));
        assert_eq!(
            recent.retry_after(),
            Duration::from_millis(110),
            "a 1/16 step"
        );
        let slow = RecentLatency::default();
        slow.record(Duration::from_secs(60));
        assert_eq!(slow.retry_after(), Duration::from_secs(5));
    }
}
