//! The wire: sockets, TLS, API keys and the accounting every request passes through before a
//! service sees it. Nothing here knows about CLIP; it would serve any gRPC service.

pub(crate) mod auth;
pub(crate) mod connection;
pub(crate) mod requests;
pub(crate) mod tls;
