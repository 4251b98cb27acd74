//! The wire: sockets, TLS, API keys and the accounting every request passes through before a
//! service sees it. Nothing here knows about CLIP; it would serve any gRPC service.

pub mod auth;
pub mod connection;
pub mod requests;
pub mod tls;
