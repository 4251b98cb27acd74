//! Admission: each reward RPC is resolved to its tenant and takes a request slot, or is refused
//! before its body is read.
//!
//! The tenant ([`crate::tenancy`]) is the API key's, else the client certificate's common name
//! (`--tenant-from-client-cert`), else the `x-reward-tenant` header, else the peer's IP
//! address. At most `--max-concurrent-requests` reward RPCs run at once, from a [`FairPool`]:
//! a tenant over its fair share is refused (RESOURCE_EXHAUSTED, `OVER_FAIR_SHARE`) before one
//! within it, and a key file's `max-concurrent` is a quota. The tenant and the deadline travel
//! to the handler as a [`Caller`] in the request's extensions.

use std::sync::Arc;
use std::time::Duration;

use http::Request;
use tonic::body::Body;
use tonic::{Code, Status};

use super::authentication::KeyTenant;
use super::{Check, Deadline, RecentLatency, reward_rpc, ticket_of};
use crate::error::{Pool, ServiceError, status_for};
use crate::tenancy::fair_pool::{FairPool, PoolRefusal};
use crate::tenancy::tenant::{MAX_TENANT_NAME, TenantBook, check_name};
use crate::tenancy::{Caller, Tenant};
use crate::transport::connection::ConnectionInfo;

/// The request header naming a tenant when no API keys are configured (cooperative).
pub(crate) const TENANT_HEADER: &str = "x-reward-tenant";

/// The admission check, for a [`super::CheckLayer`].
#[derive(Debug, Clone)]
pub(crate) struct Admission {
    running: FairPool,
    tenants: Arc<TenantBook>,
    tenant_from_client_cert: bool,
    recent: Arc<RecentLatency>,
}

impl Admission {
    /// At most `max_concurrent` reward RPCs at once, the last `fair_reserve` of them for
    /// tenants within their share.
    pub(crate) fn new(
        max_concurrent: usize,
        fair_reserve: f64,
        tenants: Arc<TenantBook>,
        tenant_from_client_cert: bool,
        recent: Arc<RecentLatency>,
    ) -> Self {
        Self {
            running: FairPool::new(max_concurrent.max(1) as u64, fair_reserve),
            tenants,
            tenant_from_client_cert,
            recent,
        }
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

impl Check for Admission {
    fn check(&self, request: &mut Request<Body>) -> Result<(), Status> {
        if reward_rpc(request.uri().path()).is_none() {
            return Ok(());
        }
        let tenant = self.tenant(request)?;
        let ticket = ticket_of(request);
        ticket.set_tenant_label(tenant.label_arc().clone());
        let quota = tenant.max_concurrent().map(|n| n as u64);
        let permit = self
            .running
            .try_acquire(tenant.key(), tenant.weight(), quota, 1)
            .map_err(|refusal| {
                pool_refusal(
                    Pool::Requests,
                    self.running.capacity(),
                    &tenant,
                    refusal,
                    self.recent.retry_after(),
                )
            })?;
        ticket.hold(permit);
        crate::metrics::tenant_share(
            tenant.label(),
            self.running.share_of(tenant.name(), tenant.weight()),
        );
        let deadline = request.extensions().get::<Deadline>().and_then(|d| d.0);
        request.extensions_mut().insert(Caller { tenant, deadline });
        Ok(())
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
