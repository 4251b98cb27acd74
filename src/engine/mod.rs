//! The transport-free core: the request pipeline, the dynamic batchers that feed the model
//! threads, the decode pool that preprocesses images under a memory budget, and the text cache.
//! Tests call it in-process; the gRPC layer is a thin skin over it.

pub(crate) mod batcher;
pub(crate) mod decode_pool;
mod fair_queue;
mod fair_semaphore;
mod pipeline;
pub(crate) mod text_cache;

pub(crate) use pipeline::Engine;
pub use pipeline::{DEFAULT_MIN_FIDELITY, EngineConfig};
