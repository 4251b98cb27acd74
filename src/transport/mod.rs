//! The wire: sockets, TLS, API keys and the request layers every request passes through before a
//! service sees it. Nothing here knows about CLIP; it would serve any gRPC service.

pub(crate) mod auth;
pub(crate) mod connection;
pub(crate) mod layers;
pub(crate) mod tls;
