//! Admission: each reward RPC is resolved to its tenant and takes a request slot, or is refused
//! before its body is read.
//!
//! The tenant ([`crate::tenancy`]) is the API key's, else the client certificate's common name
//! (`--tenant-from-client-cert`), else the `x-reward-tenant` header, else the peer's IP
//! address. At most `--max-concurrent-requests` reward RPCs run at once, from a [`FairPool`].
//! When the slots are full a request waits in the pool's [`WaitLine`] (at most
//! `--max-waiting-requests`, each at most `--admission-wait`), and each slot that frees goes to
//! the waiting tenant that holds the fewest for its weight: so a tenant alone fills every slot,
//! and a newcomer is served at the next release however many callers a greedy tenant has. Its
//! places are shared fairly too: a tenant over its share of them is refused
//! (RESOURCE_EXHAUSTED, `TENANT_OVER_SHARE`) before one within it. With
//! `--max-waiting-requests 0` nothing waits and the slots keep a `--fair-reserve` instead. A key
//! file's `max-concurrent` is a quota, refused at once. The tenant and the deadline travel to the
//! handler as a [`Caller`] in the request's extensions.

use std::convert::Infallible;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use http::Request;
use tonic::body::Body;
use tonic::{Code, Status};

use super::authentication::KeyTenant;
use super::{Deadline, Inner, RecentLatency, ResponseFuture, reward_rpc, take_ready, ticket_of};
use crate::error::{Pool, ServiceError, status_for};
use crate::limits::Limits;
use crate::tenancy::fair_pool::{FairPool, PoolRefusal, WaitLine};
use crate::tenancy::tenant::{MAX_TENANT_NAME, TenantBook, check_name};
use crate::tenancy::{Caller, Tenant};
use crate::transport::connection::ConnectionInfo;

/// The request header naming a tenant when no API keys are configured (cooperative).
pub(crate) const TENANT_HEADER: &str = "x-reward-tenant";

/// The admission layer: tenants and request slots.
#[derive(Debug, Clone)]
pub(crate) struct AdmissionLayer(Arc<Admission>);

/// What admission needs to know, shared by every connection's service.
#[derive(Debug)]
struct Admission {
    running: FairPool,
    tenants: Arc<TenantBook>,
    tenant_from_client_cert: bool,
    recent: Arc<RecentLatency>,
}

impl AdmissionLayer {
    /// Request slots and their wait line as `limits` say; tenants from `tenants` (and from
    /// client certificates when `tenant_from_client_cert`).
    pub(crate) fn new(
        limits: &Limits,
        tenants: Arc<TenantBook>,
        tenant_from_client_cert: bool,
        recent: Arc<RecentLatency>,
    ) -> Self {
        let slots = limits.max_concurrent_requests.max(1) as u64;
        let running = if limits.max_waiting_requests == 0 {
            FairPool::new(slots, limits.fair_reserve)
        } else {
            let line = WaitLine::new(
                limits.max_waiting_requests as u64,
                limits.fair_reserve,
                limits.admission_wait,
                metrics::gauge!("reward_admission_waiting"),
            );
            FairPool::with_line(slots, line)
        };
        Self(Arc::new(Admission {
            running,
            tenants,
            tenant_from_client_cert,
            recent,
        }))
    }
}

impl<S> tower::Layer<S> for AdmissionLayer {
    type Service = Admitting<S>;

    fn layer(&self, inner: S) -> Admitting<S> {
        Admitting {
            inner,
            admission: self.0.clone(),
        }
    }
}

/// The service made by [`AdmissionLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Admitting<S> {
    inner: S,
    admission: Arc<Admission>,
}

impl<S: Inner> tower::Service<Request<Body>> for Admitting<S> {
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<Body>) -> ResponseFuture {
        let mut inner = take_ready(&mut self.inner);
        if reward_rpc(request.uri().path()).is_none() {
            return Box::pin(inner.call(request));
        }
        let admission = self.admission.clone();
        let tenant = match admission.tenant(&request) {
            Ok(tenant) => tenant,
            Err(status) => return Box::pin(async move { Ok(status.into_http()) }),
        };
        Box::pin(async move {
            match admission.admit(&mut request, tenant).await {
                Ok(()) => inner.call(request).await,
                Err(status) => Ok(status.into_http()),
            }
        })
    }
}

impl Admission {
    /// Takes a request slot for `tenant` (waiting for one if the line has a place), or says why
    /// not; the slot is held by the request's ticket and the [`Caller`] goes in its extensions.
    async fn admit(&self, request: &mut Request<Body>, tenant: Tenant) -> Result<(), Status> {
        let ticket = ticket_of(request);
        ticket.set_tenant_label(tenant.label_arc().clone());
        let quota = tenant.max_concurrent().map(|n| n as u64);
        let admitted = self
            .running
            .acquire(tenant.key(), tenant.weight(), quota, 1)
            .await
            .map_err(|refusal| {
                pool_refusal(
                    Pool::Requests,
                    self.running.capacity(),
                    &tenant,
                    refusal,
                    self.recent.retry_after(),
                )
            })?;
        metrics::histogram!("reward_admission_wait_seconds").record(admitted.waited.as_secs_f64());
        ticket.hold(admitted.permit);
        crate::metrics::tenant_share(
            tenant.label(),
            self.running.share_of(tenant.name(), tenant.weight()),
        );
        let deadline = request.extensions().get::<Deadline>().and_then(|d| d.0);
        request.extensions_mut().insert(Caller { tenant, deadline });
        Ok(())
    }

    /// The tenant of a request, or why it names none that can be used.
    fn tenant(&self, request: &Request<Body>) -> Result<Tenant, Status> {
        let book = &self.tenants;
        if let Some(KeyTenant(name)) = request.extensions().get::<KeyTenant>() {
            return Ok(book.resolve(name));
        }
        let info = request.extensions().get::<ConnectionInfo>();
        if self.tenant_from_client_cert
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
                .take(MAX_TENANT_NAME)
                .collect();
            if !name.is_empty() {
                return Ok(book.resolve(&name));
            }
        }
        if let Some(value) = request.headers().get(TENANT_HEADER) {
            let unusable = |why: String| {
                status_for(
                    Code::InvalidArgument,
                    "INVALID_TENANT",
                    format!("the {TENANT_HEADER} header is {why}"),
                    &[("field", TENANT_HEADER.into())],
                )
            };
            let name = value
                .to_str()
                .map_err(|_| unusable("not printable ASCII".into()))?;
            check_name(name).map_err(|e| unusable(format!("unusable: {e}")))?;
            return Ok(book.resolve(name));
        }
        let ip = info
            .and_then(|i| i.peer)
            .map_or_else(|| "unknown".to_string(), |p| p.ip().to_string());
        Ok(book.resolve(&ip))
    }
}

/// The status of a refusal by a [`FairPool`].
pub(crate) fn pool_refusal(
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
