//! The gRPC API: proto messages in, engine calls out. Each request is validated once here into
//! sealed `Valid*` types, so the engine never sees unchecked input.

pub(crate) mod codec;
pub(crate) mod service;
pub(crate) mod validate;
