//! Who a request belongs to, and what that tenant may spend.
//!
//! A shared server is only fair if it knows whose work it is doing. Each request is resolved to a
//! [`Tenant`] once, at the transport layer (from the API key, the client certificate, the
//! `x-reward-tenant` header or the peer's address), and the tenant travels with the request into
//! admission, the batchers' fair queues and the metrics. Tenants named in the API key file carry
//! their weight and quotas; every other tenant has weight 1 and no quota.
//!
//! Metric labels must stay bounded whatever names callers invent: the key file's tenants get
//! their own label, then the first `--max-tenant-labels` others, and every later one is `other`.

use std::collections::HashMap;
use std::num::NonZeroU32;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use governor::clock::{Clock, DefaultClock};
use governor::{Quota, RateLimiter};

/// Longest tenant name, in bytes.
pub(crate) const MAX_TENANT_NAME: usize = 64;

/// The metric label of tenants beyond `--max-tenant-labels`.
pub(crate) const OTHER_LABEL: &str = "other";

/// Checks a tenant name: 1 to [`MAX_TENANT_NAME`] characters of `A-Z a-z 0-9 . _ : @ -`.
pub(crate) fn check_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("a tenant name is empty".into());
    }
    if name.len() > MAX_TENANT_NAME {
        return Err(format!(
            "tenant name {} is longer than {MAX_TENANT_NAME} bytes",
            crate::error::quoted(name)
        ));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || "._:@-".contains(*c)))
    {
        return Err(format!(
            "tenant name {} holds {c:?}; use letters, digits and . _ : @ -",
            crate::error::quoted(name)
        ));
    }
    Ok(())
}

/// What the key file says of one tenant.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TenantPolicy {
    /// Its weight in fair queuing and fair admission (default 1).
    pub weight: u32,
    /// Most images a second it may send (a token bucket), if limited.
    pub images_per_second: Option<NonZeroU32>,
    /// Most reward RPCs it may run at once, if limited.
    pub max_concurrent: Option<usize>,
}

impl Default for TenantPolicy {
    fn default() -> Self {
        Self {
            weight: 1,
            images_per_second: None,
            max_concurrent: None,
        }
    }
}

type Bucket = RateLimiter<
    governor::state::NotKeyed,
    governor::state::InMemoryState,
    DefaultClock,
    governor::middleware::NoOpMiddleware,
>;

/// One tenant: its name, metric label, weight and quotas. Cheap to clone.
#[derive(Clone)]
pub(crate) struct Tenant(Arc<TenantInner>);

struct TenantInner {
    name: Arc<str>,
    label: Arc<str>,
    policy: TenantPolicy,
    bucket: Option<Bucket>,
}

impl std::fmt::Debug for Tenant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tenant")
            .field("name", &self.0.name)
            .field("weight", &self.0.policy.weight)
            .finish()
    }
}

/// Why a tenant's quota refused a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct QuotaRefusal {
    /// The tenant's limit, in images a second.
    pub limit: u32,
    /// When the bucket will hold enough.
    pub retry_after: Duration,
}

impl Tenant {
    /// A tenant named `name` (already checked) under `policy`, labelled `label` in metrics.
    fn new(name: Arc<str>, label: Arc<str>, policy: TenantPolicy, burst: u32) -> Self {
        let bucket = policy.images_per_second.map(|rate| {
            let burst = NonZeroU32::new(burst.max(rate.get())).unwrap_or(rate);
            RateLimiter::direct(Quota::per_second(rate).allow_burst(burst))
        });
        Self(Arc::new(TenantInner {
            name,
            label,
            policy,
            bucket,
        }))
    }

    /// A tenant outside any book (tests and in-process callers): weight 1, no quotas.
    pub(crate) fn anonymous(name: &str) -> Self {
        let name: Arc<str> = Arc::from(name);
        Self::new(name.clone(), name, TenantPolicy::default(), 0)
    }

    /// The tenant's name (validated; safe to echo).
    pub(crate) fn name(&self) -> &str {
        &self.0.name
    }

    /// The shared name, for keys of per-tenant maps.
    pub(crate) fn key(&self) -> &Arc<str> {
        &self.0.name
    }

    /// Its metric label: its name, or `other` beyond `--max-tenant-labels`.
    pub(crate) fn label(&self) -> &str {
        &self.0.label
    }

    /// Its shared metric label.
    pub(crate) fn label_arc(&self) -> &Arc<str> {
        &self.0.label
    }

    /// Its weight (at least 1).
    pub(crate) fn weight(&self) -> u32 {
        self.0.policy.weight.max(1)
    }

    /// Its quota of concurrent reward RPCs, if any.
    pub(crate) fn max_concurrent(&self) -> Option<usize> {
        self.0.policy.max_concurrent
    }

    /// Takes `images` from the tenant's images-per-second bucket, or says when to retry.
    pub(crate) fn take_images(&self, images: usize) -> Result<(), QuotaRefusal> {
        let (Some(bucket), Some(rate)) = (&self.0.bucket, self.0.policy.images_per_second) else {
            return Ok(());
        };
        let Some(n) = u32::try_from(images).ok().and_then(NonZeroU32::new) else {
            return Ok(());
        };
        let refusal = |retry_after| QuotaRefusal {
            limit: rate.get(),
            retry_after,
        };
        match bucket.check_n(n) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(not_until)) => Err(refusal(
                not_until.wait_time_from(DefaultClock::default().now()),
            )),
            // More than the bucket ever holds; the burst covers every valid request, so only a
            // request over --max-images-per-request gets here, and validation refuses it first.
            Err(_) => Err(refusal(Duration::from_secs(1))),
        }
    }
}

/// The tenants a server knows: the key file's, with their policies, and the bounded label set.
#[derive(Debug)]
pub(crate) struct TenantBook {
    max_labels: usize,
    /// The bucket burst: a tenant may always send one full request.
    burst: u32,
    /// Tenants seen so far (key file first), by name. Bounded: see [`TenantBook::resolve`].
    known: Mutex<HashMap<Arc<str>, Tenant>>,
    /// Tenants outside the key file given their own label so far.
    labelled: Mutex<usize>,
}

/// Most tenants remembered outside the key file; beyond it new names are built afresh per
/// request (their quotas are the defaults, so nothing is lost but a map lookup).
const MAX_REMEMBERED: usize = 4096;

impl TenantBook {
    /// A book with no key-file tenants, `max_labels` labels for the others, and quota buckets
    /// that hold at least `burst` images.
    pub(crate) fn new(max_labels: usize, burst: usize) -> Self {
        Self {
            max_labels,
            burst: u32::try_from(burst).unwrap_or(u32::MAX),
            known: Mutex::new(HashMap::new()),
            labelled: Mutex::new(0),
        }
    }

    /// Replaces the key file's tenants (at start and on reload); their metric series start at 0.
    pub(crate) fn set_policies(&self, policies: &[(String, TenantPolicy)]) {
        let mut known = self.known.lock().unwrap_or_else(|p| p.into_inner());
        for (name, policy) in policies {
            let name: Arc<str> = Arc::from(name.as_str());
            let unchanged = known
                .get(&name)
                .is_some_and(|t| t.0.policy == *policy && t.label() == &*name);
            if !unchanged {
                let tenant = Tenant::new(name.clone(), name.clone(), policy.clone(), self.burst);
                crate::metrics::tenant_series_at_zero(&name);
                known.insert(name, tenant);
            }
        }
    }

    /// The tenant named `name` (checked by the caller), created with the default policy and
    /// the next free label (or `other`) when first seen.
    pub(crate) fn resolve(&self, name: &str) -> Tenant {
        let mut known = self.known.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(t) = known.get(name) {
            return t.clone();
        }
        let name: Arc<str> = Arc::from(name);
        let label: Arc<str> = {
            let mut labelled = self.labelled.lock().unwrap_or_else(|p| p.into_inner());
            if *labelled < self.max_labels {
                *labelled += 1;
                name.clone()
            } else {
                Arc::from(OTHER_LABEL)
            }
        };
        let tenant = Tenant::new(name.clone(), label, TenantPolicy::default(), self.burst);
        if known.len() < MAX_REMEMBERED {
            known.insert(name, tenant.clone());
        }
        tenant
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_short_and_printable() {
        for good in ["a", "sweep-3", "10.0.0.7", "::1", "job@host", "a.b_c:d"] {
            assert!(check_name(good).is_ok(), "{good}");
        }
        let long = "x".repeat(MAX_TENANT_NAME + 1);
        for bad in [
            "",
            "has space",
            "new\nline",
            "\u{1b}[31m",
            "é",
            long.as_str(),
        ] {
            let err = check_name(bad).unwrap_err();
            assert!(!err.contains('\n') && !err.contains('\u{1b}'), "{err}");
        }
    }

    #[test]
    fn labels_are_bounded_and_key_file_tenants_keep_theirs() {
        let book = TenantBook::new(2, 1);
        book.set_policies(&[("keyed".into(), TenantPolicy::default())]);
        assert_eq!(book.resolve("keyed").label(), "keyed");
        assert_eq!(book.resolve("a").label(), "a");
        assert_eq!(book.resolve("b").label(), "b");
        assert_eq!(book.resolve("c").label(), OTHER_LABEL);
        assert_eq!(book.resolve("a").label(), "a", "a label, once given, stays");
        assert_eq!(
            book.resolve("c").name(),
            "c",
            "the name is kept beyond the labels"
        );
    }

    #[test]
    fn the_image_bucket_refuses_past_its_rate_and_says_when_to_retry() {
        let book = TenantBook::new(8, 4);
        let policy = TenantPolicy {
            images_per_second: NonZeroU32::new(4),
            ..TenantPolicy::default()
        };
        book.set_policies(&[("q".into(), policy)]);
        let q = book.resolve("q");
        assert!(q.take_images(4).is_ok(), "a full burst is allowed");
        let refusal = q.take_images(2).unwrap_err();
        assert_eq!(refusal.limit, 4);
        assert!(
            refusal.retry_after > Duration::ZERO && refusal.retry_after <= Duration::from_secs(1),
            "{refusal:?}"
        );
        std::thread::sleep(refusal.retry_after + Duration::from_millis(20));
        assert!(q.take_images(2).is_ok(), "honouring the delay succeeds");
        assert!(book.resolve("free").take_images(1000).is_ok());
    }
}
