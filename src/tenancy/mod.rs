//! Sharing one server between training jobs: who a request belongs to ([`tenant`]) and fair
//! admission to the bounded pools ([`fair_pool`]). The batchers' fair queues live with them
//! (`engine/fair_queue.rs`); the rule all three follow is in `docs/sharing.md`.

pub(crate) mod fair_pool;
pub(crate) mod tenant;

use std::time::Instant;

pub(crate) use tenant::Tenant;

/// The request context the engine needs: whose work it is and when its caller stops waiting.
#[derive(Debug, Clone)]
pub(crate) struct Caller {
    /// The tenant the request belongs to.
    pub tenant: Tenant,
    /// When the caller's deadline (or `--request-timeout`) passes, if ever.
    pub deadline: Option<Instant>,
}

impl Caller {
    /// A caller of an anonymous tenant with no deadline (in-process use and tests).
    pub(crate) fn anonymous() -> Self {
        Self {
            tenant: Tenant::anonymous("local"),
            deadline: None,
        }
    }
}
