//! Calls from the training tools to the reward server, and what their failures say.
//!
//! Every tool dials through [`reward_server::client::ConnectArgs`], so `host:port`, `http://`,
//! `https://`, TLS, mutual TLS and API keys work the same in `snake-ppo`, `reward-head` and the
//! server's own `health` check. What a training run adds on top is one error type for a failed
//! call: it names the RPC, and a refused key says which setting to fix. It never prints the key:
//! neither the server's message nor ours contains it.

use reward_server::client::{Client, ConnectArgs, ConnectError};
use tonic::{Code, Status};
use tonic_types::StatusExt;

/// Largest response the training tools accept (an `Embed` of 256 images of 512 floats is
/// 0.5 MiB; this leaves room for big batches and wide models).
const MAX_RESPONSE_BYTES: usize = 256 << 20;

/// Why a call to the reward server failed.
#[derive(Debug, thiserror::Error)]
pub enum RpcError {
    /// The server could not be dialled, or the options are wrong.
    #[error(transparent)]
    Connect(#[from] ConnectError),
    /// The server answered a call with an error.
    #[error("{}", describe(rpc, status))]
    Status {
        /// The RPC that failed, e.g. `Similarity`.
        rpc: &'static str,
        /// The server's answer.
        status: Status,
    },
}

impl RpcError {
    /// The error of a failed `rpc`.
    pub fn status(rpc: &'static str, status: Status) -> Self {
        Self::Status { rpc, status }
    }
}

/// One line for a failed call: the RPC, the gRPC code, the server's stable reason and retry
/// delay (from its `google.rpc` details) and its message; a refused API key also says where the
/// key comes from.
fn describe(rpc: &str, status: &Status) -> String {
    let mut message = status.message().to_string();
    let details = status.get_error_details();
    let reason = details
        .error_info()
        .map(|i| format!(", {}", i.reason))
        .unwrap_or_default();
    if let Some(delay) = details.retry_info().and_then(|r| r.retry_delay) {
        message = format!("{message} (retry in {} ms)", delay.as_millis());
    }
    // A call that failed below gRPC (a refused TLS handshake, a dropped connection) says only
    // "transport error"; its causes say what happened.
    let mut cause = std::error::Error::source(status);
    let below_grpc = cause.is_some();
    while let Some(e) = cause {
        let text = e.to_string();
        if !message.contains(&text) {
            message = format!("{message}: {text}");
        }
        cause = e.source();
    }
    match status.code() {
        Code::Unauthenticated => format!(
            "the reward server refused {rpc} (UNAUTHENTICATED: {message}); give its API key \
             with REWARD_API_KEY or --api-key"
        ),
        Code::PermissionDenied => {
            format!("the reward server refused {rpc} (PERMISSION_DENIED: {message})")
        }
        code if below_grpc => format!(
            "reward server: {rpc} failed ({code:?}): {message} (the connection failed below \
             gRPC; a TLS server needs https:// or --tls-ca, one that asks for client \
             certificates also --tls-client-cert and --tls-client-key)"
        ),
        code => format!("reward server: {rpc} failed ({code:?}{reason}): {message}"),
    }
}

/// Connects to the server `args` name and allows large responses.
pub async fn connect(args: &ConnectArgs) -> Result<Client, ConnectError> {
    Ok(args
        .connect()
        .await?
        .max_decoding_message_size(MAX_RESPONSE_BYTES))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refused_key_names_the_code_and_the_setting() {
        let e = RpcError::status("Embed", Status::unauthenticated("the API key is not valid"));
        let text = e.to_string();
        assert!(text.contains("UNAUTHENTICATED"), "{text}");
        assert!(
            text.contains("Embed") && text.contains("REWARD_API_KEY"),
            "{text}"
        );
        let other = RpcError::status("Similarity", Status::invalid_argument("images[3]: bad"));
        assert_eq!(
            other.to_string(),
            "reward server: Similarity failed (InvalidArgument): images[3]: bad"
        );
    }

    #[test]
    fn the_servers_reason_and_retry_delay_are_printed() {
        let mut details = tonic_types::ErrorDetails::new();
        details.set_error_info(
            "QUEUE_FULL",
            "reward-server",
            std::collections::HashMap::new(),
        );
        details.set_retry_info(Some(std::time::Duration::from_millis(40)));
        let status = Status::with_error_details(
            Code::ResourceExhausted,
            "vision queue is full (1024 jobs waiting, --queue-size); retry later",
            details,
        );
        let text = RpcError::status("Similarity", status).to_string();
        assert_eq!(
            text,
            "reward server: Similarity failed (ResourceExhausted, QUEUE_FULL): vision queue is full (1024 jobs waiting, --queue-size); retry later (retry in 40 ms)"
        );
    }
}
