//! Error types, layered by where they arise, and their one mapping to gRPC status codes.
//!
//! Start-up errors ([`StartupError`]) name the file or library that was wrong and end the process
//! with one line. Request errors ([`ServiceError`]) never end the process: each becomes a gRPC
//! status for its own caller only. The mapping to codes lives in one place, `From<ServiceError>`.

use std::path::PathBuf;

use thiserror::Error;

/// Characters of a client-supplied string quoted in an error message or a log line.
pub const QUOTE_CHARS: usize = 64;

/// A client-supplied string made safe to echo: escaped (Rust's Debug form, so newlines and
/// terminal escape sequences become `\n` and `\u{1b}`) and cut to [`QUOTE_CHARS`] characters,
/// with its full length in bytes when cut.
pub fn quoted(s: &str) -> String {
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

/// Why one request failed. Each variant maps to one gRPC code.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ServiceError {
    /// The request itself is wrong (INVALID_ARGUMENT); the message names the item and the problem.
    #[error("{0}")]
    InvalidArgument(String),
    /// What the request names does not exist (NOT_FOUND), e.g. an unknown reward head.
    #[error("{0}")]
    NotFound(String),
    /// A tower's queue is full (RESOURCE_EXHAUSTED); the caller should back off and retry.
    #[error("{tower} queue is full ({capacity} jobs waiting); retry later")]
    Overloaded {
        /// Which tower refused the job.
        tower: &'static str,
        /// The queue's capacity.
        capacity: usize,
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

impl ServiceError {
    /// An INVALID_ARGUMENT error with `message`.
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::InvalidArgument(message.into())
    }

    /// The short label used for this error's status in metrics.
    pub fn code_label(&self) -> &'static str {
        match self {
            Self::InvalidArgument(_) => "invalid_argument",
            Self::NotFound(_) => "not_found",
            Self::Overloaded { .. } => "resource_exhausted",
            Self::Unavailable(_) => "unavailable",
            Self::Inference { .. } => "internal",
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        let message = e.to_string();
        match e {
            ServiceError::InvalidArgument(_) => tonic::Status::invalid_argument(message),
            ServiceError::NotFound(_) => tonic::Status::not_found(message),
            ServiceError::Overloaded { .. } => tonic::Status::resource_exhausted(message),
            ServiceError::Unavailable(_) => tonic::Status::unavailable(message),
            ServiceError::Inference { .. } => tonic::Status::internal(message),
        }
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
}
