//! The transport-free core: the request pipeline, the dynamic batchers that feed the model
//! threads, the decode pool that preprocesses images under a memory budget, and the text cache.
//! Tests call it in-process; the gRPC layer is a thin skin over it.

pub mod batcher;
pub mod decode_pool;
mod fair_queue;
mod fair_semaphore;
mod pipeline;
pub mod text_cache;

pub use pipeline::{Engine, EngineConfig, EngineInfo};
