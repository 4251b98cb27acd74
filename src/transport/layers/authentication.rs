//! Authentication: with `--api-key-file`, every RPC but health must carry a valid key.
//!
//! Health stays open for probes; everything else (the reward RPCs, which disclose model paths,
//! and reflection) needs `authorization: Bearer <key>` ([`crate::transport::auth`]). Refusals
//! are UNAUTHENTICATED (`MISSING_API_KEY`, `INVALID_API_KEY`) and counted in
//! `reward_auth_refused_total`; an accepted key's tenant travels on as a [`KeyTenant`].

use std::sync::Arc;

use http::Request;
use tonic::body::Body;
use tonic::{Code, Status};

use super::{Check, is_health};
use crate::error::status_for;
use crate::transport::auth::{ApiKeys, AuthError};

/// The tenant of the API key a request carried.
#[derive(Debug, Clone)]
pub(crate) struct KeyTenant(pub String);

/// The key check, for a [`super::CheckLayer`]; `None` keys let anyone in.
#[derive(Debug, Clone)]
pub(crate) struct Authentication {
    keys: Option<Arc<ApiKeys>>,
}

impl Authentication {
    /// Checks requests against `keys`, when there are keys.
    pub(crate) fn new(keys: Option<Arc<ApiKeys>>) -> Self {
        Self { keys }
    }
}

impl Check for Authentication {
    fn check(&self, request: &mut Request<Body>) -> Result<(), Status> {
        let Some(keys) = &self.keys else {
            return Ok(());
        };
        if is_health(request.uri().path()) {
            return Ok(());
        }
        match keys.check(request.headers()) {
            Ok(tenant) => {
                request.extensions_mut().insert(KeyTenant(tenant));
                Ok(())
            }
            Err(refused) => {
                metrics::counter!("reward_auth_refused_total", "reason" => refused.label())
                    .increment(1);
                let reason = match refused {
                    AuthError::Missing => "MISSING_API_KEY",
                    AuthError::Invalid => "INVALID_API_KEY",
                };
                Err(status_for(
                    Code::Unauthenticated,
                    reason,
                    refused.to_string(),
                    &[],
                ))
            }
        }
    }
}
