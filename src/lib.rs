//! `reward_server`: a gRPC reward server for robot learning.
//!
//! Training workers send camera frames and instructions; the server runs a frozen CLIP (ONNX,
//! through `ort`) behind one dynamic batcher per tower and answers with embeddings, image-text
//! similarities and scaled rewards. The transport-free core ([`engine`]) is what tests call
//! in-process; [`service`] is the thin gRPC layer over it and [`server::run`] wires everything.
//!
//! The modules in reading order, from the wire inwards:
//! - [`server`] wires it all and owns shutdown; [`connection`] accepts sockets and puts
//!   deadlines on them; [`tls`] serves TLS with reloadable certificates;
//!   [`requests`] accounts for every request (admission, deadlines, status metrics) and
//!   [`auth`] checks API keys; [`service`] turns proto messages into engine calls after
//!   [`validate`] has checked each request once;
//!   [`codec`] explains undecodable messages; [`error`] maps failures to gRPC codes.
//! - [`engine`] is the request pipeline; [`decode_pool`] preprocesses images under the memory
//!   budget; [`preprocess`] and [`resize`] are OpenAI's image transform; [`tokenize`] and
//!   [`templates`] turn text into prompts and tokens; [`text_cache`] remembers their embeddings.
//! - [`batcher`] batches jobs for one model thread; [`tower`] holds the two ONNX sessions;
//!   [`runtime`] finds and loads ONNX Runtime; [`model_dir`] reads a model directory.
//! - [`similarity`] is the CLIP Snake reward math; [`trajectory`], [`head`] and
//!   [`head_registry`] are the RoboReward recipe (shared with the `reward-train` crate, with
//!   [`f32_tensors`] and [`atomic`] for its files); [`metrics`] serves Prometheus.
//! - [`client`] is the other side: how the Rust client tools (`reward-server health`,
//!   `snake-ppo`, `reward-head`) dial a server, with TLS and API keys.

#![warn(missing_docs)]

pub mod atomic;
mod auth;
pub mod batcher;
pub mod client;
mod codec;
pub mod connection;
mod decode_pool;
pub mod device;
mod engine;
mod error;
pub mod f32_tensors;
pub mod head;
pub mod head_registry;
pub mod io_binding;
mod metrics;
pub mod model_dir;
pub mod preprocess;
pub mod prompts;
pub mod registry;
mod requests;
pub mod resize;
pub mod runtime;
mod server;
mod service;
pub mod similarity;
pub mod templates;
mod text_cache;
pub mod tls;
pub mod tokenize;
pub mod tower;
pub mod trajectory;
mod validate;

/// Generated gRPC types and stubs of `proto/reward/v1/reward.proto`.
#[allow(missing_docs)]
pub mod proto {
    tonic::include_proto!("reward.v1");

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("reward_descriptor");
}

pub use engine::{Engine, EngineConfig};
pub use server::{ServerConfig, run};
