//! `reward_server`: a gRPC reward server for robot learning.
//!
//! Training workers send camera frames and instructions; the server runs a frozen CLIP (ONNX,
//! through `ort`) behind one dynamic batcher per tower and answers with embeddings, image-text
//! similarities and scaled rewards. The transport-free core ([`engine`]) is what tests call
//! in-process; [`service`] is the thin gRPC layer over it and [`server::run`] wires everything.

#![warn(missing_docs)]

pub mod atomic;
pub mod batcher;
pub mod codec;
pub mod decode_pool;
pub mod engine;
pub mod error;
pub mod f32_tensors;
pub mod head;
pub mod head_registry;
pub mod metrics;
pub mod model_dir;
pub mod preprocess;
pub mod requests;
pub mod resize;
pub mod roboreward;
pub mod runtime;
pub mod server;
pub mod service;
pub mod similarity;
pub mod snake;
pub mod templates;
pub mod text_cache;
pub mod tokenize;
pub mod tower;
pub mod trajectory;

/// Generated gRPC types and stubs of `proto/reward/v1/reward.proto`.
#[allow(missing_docs)]
pub mod proto {
    tonic::include_proto!("reward.v1");

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("reward_descriptor");
}

pub use engine::{Engine, EngineConfig};
pub use server::{ServerConfig, run};
