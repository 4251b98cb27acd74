//! Error types, layered by where they arise, and their one mapping to gRPC status codes.
//!
//! Start-up errors ([`StartupError`]) name the file or library that was wrong and end the process
//! with one line. Request errors ([`ServiceError`]) never end the process: each becomes a gRPC
//! status for its own caller only. The mapping to codes lives in one place, `From<ServiceError>`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use thiserror::Error;
use tonic_types::{ErrorDetails, StatusExt};

/// Characters of a client-supplied string quoted in an error message or a log line.
pub(crate) const QUOTE_CHARS: usize = 64;

/// A client-supplied string made safe to echo: escaped (Rust's Debug form, so newlines and
/// terminal escape sequences become `\n` and `\u{1b}`) and cut to [`QUOTE_CHARS`] characters,
/// with its full length in bytes when cut.
pub(crate) fn quoted(s: &str) -> String {
    match s.char_indices().nth(QUOTE_CHARS) {
        None => format!("{s:?}"),
        Some((end, _)) => format!("{:?}... ({} bytes)", &s[..end], s.len()),
    }
}

/// Why the server could not start.
#[derive(Debug, Error)]
pub enum StartupError {
    /// No ONNX Runtime library could be found or loaded.
    #[error("{0}")]
    Runtime(String),
    /// The model directory does not exist.
    #[error("model directory {} does not exist{}", path.display(), relative_hint(path))]
    MissingModelDir {
        /// The directory as given.
        path: PathBuf,
    },
    /// A required model file is absent.
    #[error("model file {} is missing", path.display())]
    MissingFile {
        /// The file that was looked for.
        path: PathBuf,
    },
    /// A graph of the precision asked for (`--precision fp16` or `int8`) is absent: the model
    /// directory has only some of the twins.
    #[error("model file {} is missing: --precision {precision} serves it; make it with `{command}`", path.display())]
    MissingVariant {
        /// The graph that was looked for.
        path: PathBuf,
        /// The precision asked for (`fp16`, `int8`).
        precision: &'static str,
        /// The command that writes it.
        command: String,
    },
    /// A model file exists but cannot be used.
    #[error("model file {} is malformed: {reason}", path.display())]
    Malformed {
        /// The file that was read.
        path: PathBuf,
        /// What was wrong with it.
        reason: String,
    },
    /// A listen address could not be bound or the server failed.
    #[error("{0}")]
    Serve(String),
}

impl StartupError {
    /// A malformed-file error for `path`.
    pub fn malformed(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::Malformed {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}

/// A bounded resource a request can be refused for, named as users set it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pool {
    /// Reward RPCs running at once (`--max-concurrent-requests`).
    Requests,
    /// Bytes of request messages held at once (`--max-inflight-request-bytes`).
    RequestBytes,
    /// One tower's queue slots (`--queue-size`).
    Queue(&'static str),
}

impl Pool {
    /// The flag that sets this bound.
    pub fn flag(self) -> &'static str {
        match self {
            Self::Requests => "--max-concurrent-requests",
            Self::RequestBytes => "--max-inflight-request-bytes",
            Self::Queue(_) => "--queue-size",
        }
    }

    /// The pool in words, for messages.
    fn describe(self) -> String {
        match self {
            Self::Requests => "the server's request slots".into(),
            Self::RequestBytes => "the server's request-message bytes".into(),
            Self::Queue(tower) => format!("the {tower} queue"),
        }
    }

    /// "is" or "are", agreeing with [`Pool::describe`].
    fn is(self) -> &'static str {
        match self {
            Self::Requests | Self::RequestBytes => "are",
            Self::Queue(_) => "is",
        }
    }

    /// The `google.rpc.ErrorInfo` reason of this pool being full for everyone.
    fn full_reason(self) -> &'static str {
        match self {
            Self::Requests => "SERVER_BUSY",
            Self::RequestBytes => "INFLIGHT_BYTES_FULL",
            Self::Queue(_) => "QUEUE_FULL",
        }
    }
}

/// The `domain` of every `google.rpc.ErrorInfo` this server sends.
pub(crate) const ERROR_DOMAIN: &str = "reward-server";

/// Why one request failed. Each variant maps to one gRPC code and one or more stable reasons.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ServiceError {
    /// The request itself is wrong (INVALID_ARGUMENT); the message names the item and the problem.
    #[error("{message}")]
    InvalidArgument {
        /// The stable reason, e.g. `TOO_MANY_TEXTS`.
        reason: &'static str,
        /// The field path at fault (`images[3]`), when one is.
        field: Option<String>,
        /// What was wrong, for humans.
        message: String,
        /// More `ErrorInfo` metadata, e.g. the limit and its flag.
        metadata: Vec<(&'static str, String)>,
    },
    /// What the request names does not exist (NOT_FOUND), e.g. an unknown reward head.
    #[error("{message}")]
    NotFound {
        /// The stable reason: `UNKNOWN_HEAD`, `UNKNOWN_PROMPT`.
        reason: &'static str,
        /// What was looked for, for humans.
        message: String,
    },
    /// A bounded pool is full for everyone (RESOURCE_EXHAUSTED); retry after `retry_after`.
    #[error("{} {} full ({capacity} in use, {}); retry later", pool.describe(), pool.is(), pool.flag())]
    Busy {
        /// The pool.
        pool: Pool,
        /// Its capacity.
        capacity: u64,
        /// When a retry is likely to be admitted.
        retry_after: Duration,
    },
    /// A tower's queue is full (RESOURCE_EXHAUSTED); the caller should back off and retry.
    #[error("{tower} queue is full ({capacity} jobs waiting, --queue-size); retry later")]
    Overloaded {
        /// Which tower refused the job.
        tower: &'static str,
        /// The queue's capacity.
        capacity: usize,
        /// When a retry is likely to be admitted.
        retry_after: Duration,
    },
    /// The tenant holds more than its fair share of a pool while others use it
    /// (RESOURCE_EXHAUSTED, `TENANT_OVER_SHARE`).
    #[error(
        "{} {} full for tenant {tenant:?}: it holds {held} of {capacity} ({}), more than its fair share of {share}; retry later",
        pool.describe(),
        pool.is(),
        pool.flag()
    )]
    OverShare {
        /// The pool.
        pool: Pool,
        /// The tenant refused.
        tenant: String,
        /// Units it holds.
        held: u64,
        /// Its fair share now.
        share: u64,
        /// The pool's capacity.
        capacity: u64,
        /// When a retry is likely to be admitted.
        retry_after: Duration,
    },
    /// The tenant is over a quota of the API key file (RESOURCE_EXHAUSTED, `QUOTA_EXCEEDED`).
    #[error("tenant {tenant:?} is over its quota of {limit} {quota} (the API key file); retry in {} ms", retry_after.as_millis())]
    QuotaExceeded {
        /// The tenant refused.
        tenant: String,
        /// The key file's name of the quota: `images-per-second` or `max-concurrent`.
        quota: &'static str,
        /// The quota.
        limit: u64,
        /// When the quota allows the request.
        retry_after: Duration,
    },
    /// The caller's deadline is shorter than the estimated wait (DEADLINE_EXCEEDED,
    /// `DEADLINE_TOO_SHORT`): refused before any work.
    #[error(
        "the deadline leaves {} ms but the {tower} queue's estimated wait is {} ms; refused before any work",
        left.as_millis(),
        wait.as_millis()
    )]
    DeadlineTooShort {
        /// The tower whose queue was estimated.
        tower: &'static str,
        /// Time left before the deadline.
        left: Duration,
        /// The estimated wait.
        wait: Duration,
    },
    /// The server cannot serve now (UNAVAILABLE), e.g. while shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// The model failed on valid input (INTERNAL).
    #[error("{tower} inference failed: {message}")]
    Inference {
        /// Which tower failed.
        tower: &'static str,
        /// ONNX Runtime's message.
        message: String,
    },
}

/// The top-level request fields a message may start with; such a message names its field.
const FIELDS: [&str; 15] = [
    "images",
    "texts",
    "text",
    "prompt",
    "goal_embedding",
    "trajectories",
    "custom_templates",
    "templates",
    "alpha",
    "baseline",
    "low",
    "high",
    "num_frames",
    "head",
    "frames",
];

/// The field path a validation message starts with (`images[3]`, `trajectories[0].frames`),
/// if it starts with one of the request's fields: every message of [`crate::api::validate`]
/// names its item first.
fn leading_field(message: &str) -> Option<String> {
    let path: String = message
        .chars()
        .take_while(|c| c.is_ascii_alphanumeric() || "_[].".contains(*c))
        .collect();
    let path = path.trim_end_matches('.');
    let top = path.split(['[', '.']).next()?;
    FIELDS.contains(&top).then(|| path.to_string())
}

impl ServiceError {
    /// An INVALID_ARGUMENT error with `message` (reason `INVALID_REQUEST`), naming the field
    /// the message starts with.
    pub fn invalid(message: impl Into<String>) -> Self {
        let message = message.into();
        Self::InvalidArgument {
            reason: "INVALID_REQUEST",
            field: leading_field(&message),
            message,
            metadata: Vec::new(),
        }
    }

    /// An INVALID_ARGUMENT error with a stable `reason` and the `field` at fault (or the field
    /// the message starts with).
    pub fn invalid_field(
        reason: &'static str,
        field: Option<String>,
        message: impl Into<String>,
    ) -> Self {
        let message = message.into();
        Self::InvalidArgument {
            reason,
            field: field.or_else(|| leading_field(&message)),
            message,
            metadata: Vec::new(),
        }
    }

    /// This error with more `ErrorInfo` metadata (INVALID_ARGUMENT only; others keep theirs).
    pub fn with_metadata(mut self, entries: &[(&'static str, String)]) -> Self {
        if let Self::InvalidArgument { metadata, .. } = &mut self {
            metadata.extend(entries.iter().cloned());
        }
        self
    }

    /// A NOT_FOUND error with a stable `reason`.
    pub fn not_found(reason: &'static str, message: impl Into<String>) -> Self {
        Self::NotFound {
            reason,
            message: message.into(),
        }
    }

    /// The gRPC code of this error.
    pub fn code(&self) -> tonic::Code {
        use tonic::Code;
        match self {
            Self::InvalidArgument { .. } => Code::InvalidArgument,
            Self::NotFound { .. } => Code::NotFound,
            Self::Busy { .. }
            | Self::Overloaded { .. }
            | Self::OverShare { .. }
            | Self::QuotaExceeded { .. } => Code::ResourceExhausted,
            Self::DeadlineTooShort { .. } => Code::DeadlineExceeded,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Inference { .. } => Code::Internal,
        }
    }

    /// The stable `google.rpc.ErrorInfo` reason of this error.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::InvalidArgument { reason, .. } | Self::NotFound { reason, .. } => reason,
            Self::Busy { pool, .. } => pool.full_reason(),
            Self::Overloaded { .. } => "QUEUE_FULL",
            Self::OverShare { .. } => "TENANT_OVER_SHARE",
            Self::QuotaExceeded { .. } => "QUOTA_EXCEEDED",
            Self::DeadlineTooShort { .. } => "DEADLINE_TOO_SHORT",
            Self::Unavailable(_) => "UNAVAILABLE",
            Self::Inference { .. } => "INFERENCE_FAILED",
        }
    }

    /// The `google.rpc` details of this error: `ErrorInfo` always, `RetryInfo` on every
    /// RESOURCE_EXHAUSTED and on `DEADLINE_TOO_SHORT`, `BadRequest` naming the field,
    /// `QuotaFailure` for quotas.
    pub fn details(&self) -> ErrorDetails {
        let mut metadata: HashMap<String, String> = HashMap::new();
        let mut details = ErrorDetails::new();
        let mut put = |k: &str, v: String| {
            metadata.insert(k.to_string(), v);
        };
        match self {
            Self::InvalidArgument {
                field,
                message,
                metadata: more,
                ..
            } => {
                for (k, v) in more {
                    put(k, v.clone());
                }
                if let Some(field) = field {
                    put("field", field.clone());
                    details.add_bad_request_violation(field.clone(), message.clone());
                }
            }
            Self::NotFound { .. } | Self::Unavailable(_) => {}
            Self::Busy {
                pool,
                capacity,
                retry_after,
            } => {
                put("flag", pool.flag().into());
                put("limit", capacity.to_string());
                if let Pool::Queue(tower) = pool {
                    put("tower", (*tower).into());
                }
                details.set_retry_info(Some(*retry_after));
            }
            Self::Overloaded {
                tower,
                capacity,
                retry_after,
            } => {
                put("flag", "--queue-size".into());
                put("limit", capacity.to_string());
                put("tower", (*tower).into());
                details.set_retry_info(Some(*retry_after));
            }
            Self::OverShare {
                pool,
                tenant,
                held,
                share,
                capacity,
                retry_after,
            } => {
                put("flag", pool.flag().into());
                put("limit", capacity.to_string());
                put("tenant", tenant.clone());
                put("held", held.to_string());
                put("share", share.to_string());
                if let Pool::Queue(tower) = pool {
                    put("tower", (*tower).into());
                }
                details.set_retry_info(Some(*retry_after));
            }
            Self::QuotaExceeded {
                tenant,
                quota,
                limit,
                retry_after,
            } => {
                put("tenant", tenant.clone());
                put("quota", (*quota).into());
                put("limit", limit.to_string());
                details.add_quota_failure_violation(
                    format!("tenant:{tenant}"),
                    format!("over its quota of {limit} {quota}"),
                );
                details.set_retry_info(Some(*retry_after));
            }
            Self::DeadlineTooShort { tower, left, wait } => {
                put("tower", (*tower).into());
                put("left_ms", left.as_millis().to_string());
                put("estimated_wait_ms", wait.as_millis().to_string());
                // By then the work ahead has shrunk by what the deadline lacked: a caller that
                // retries with the same deadline at once would only be refused again.
                details.set_retry_info(Some(
                    wait.saturating_sub(*left).max(Duration::from_millis(10)),
                ));
            }
            Self::Inference { tower, .. } => put("tower", (*tower).into()),
        }
        details.set_error_info(self.reason(), ERROR_DOMAIN, metadata);
        details
    }
}

/// A status of `code` with `message` and `details` in `grpc-status-details-bin`.
pub(crate) fn status_with(
    code: tonic::Code,
    message: String,
    details: &ErrorDetails,
) -> tonic::Status {
    tonic::Status::with_error_details(code, message, details.clone())
}

/// A status with only an `ErrorInfo` of `reason` (for refusals made outside [`ServiceError`],
/// such as authentication and tonic's own).
pub(crate) fn status_for(
    code: tonic::Code,
    reason: &'static str,
    message: String,
    metadata: &[(&str, String)],
) -> tonic::Status {
    let mut details = ErrorDetails::new();
    let metadata: HashMap<String, String> = metadata
        .iter()
        .map(|(k, v)| ((*k).to_string(), v.clone()))
        .collect();
    details.set_error_info(reason, ERROR_DOMAIN, metadata);
    status_with(code, message, &details)
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        status_with(e.code(), e.to_string(), &e.details())
    }
}

/// For a relative path, where it was looked for: a server started from another folder than the
/// repository's would otherwise only say "models/snake-clip does not exist".
fn relative_hint(path: &std::path::Path) -> String {
    if path.is_absolute() {
        return String::new();
    }
    match std::env::current_dir() {
        Ok(cwd) => format!(" (relative to the working directory {})", cwd.display()),
        Err(_) => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoted_strings_are_escaped_and_cut() {
        assert_eq!(quoted("synth"), "\"synth\"");
        assert_eq!(
            quoted("a\nfake log line\u{1b}[31m"),
            "\"a\\nfake log line\\u{1b}[31m\""
        );
        let long = "x".repeat(65_536);
        let q = quoted(&long);
        assert!(q.len() < 100 && q.ends_with("... (65536 bytes)"), "{q}");
        // Cut on a character boundary.
        assert!(quoted(&"é".repeat(100)).starts_with("\"é"));
    }

    #[test]
    fn a_deadline_too_short_says_when_the_same_deadline_would_fit() {
        let e = ServiceError::DeadlineTooShort {
            tower: "vision",
            left: Duration::from_millis(150),
            wait: Duration::from_millis(400),
        };
        let details = e.details();
        let info = details.error_info().expect("ErrorInfo");
        assert_eq!(info.reason, "DEADLINE_TOO_SHORT");
        assert_eq!(info.metadata["estimated_wait_ms"], "400");
        assert_eq!(
            details.retry_info().and_then(|r| r.retry_delay),
            Some(Duration::from_millis(250))
        );
    }
}
