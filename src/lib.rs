//! `reward_server`: a gRPC reward server for robot learning.
//!
//! Training workers send camera frames and instructions; the server runs a frozen CLIP (ONNX,
//! through `ort`) behind one dynamic batcher per tower and answers with embeddings, image-text
//! similarities and scaled rewards. The transport-free core ([`engine`]) is what tests call
//! in-process; [`service`] is the thin gRPC layer over it and [`server::run`] wires everything.
//!
//! The layers, one folder each, from the wire inwards:
//! - [`server`] wires it all and owns shutdown; [`metrics`] serves Prometheus.
//! - `transport/`: [`connection`] accepts sockets and puts deadlines on them; [`tls`] serves TLS
//!   with reloadable certificates; `requests` accounts for every request (admission, deadlines,
//!   status metrics) and `auth` checks API keys.
//! - `api/`: `service` turns proto messages into engine calls after `validate` has checked each
//!   request once; `codec` explains undecodable messages; `error` (at the root) maps failures to gRPC codes.
//! - `engine/`: [`Engine`] is the request pipeline; [`batcher`] batches jobs for one model
//!   thread; `decode_pool` preprocesses images under the memory budget; `text_cache` remembers
//!   text embeddings.
//! - `input/`: [`preprocess`] and [`resize`] are OpenAI's image transform; [`tokenize`] and
//!   [`templates`] turn text into prompts and tokens.
//! - `onnx/`: [`clip_model`] holds the two ONNX sessions; [`device`] picks execution providers;
//!   [`io_binding`] binds a tower's buffers; [`runtime`] finds and loads ONNX Runtime;
//!   [`model_dir`] reads a model directory.
//! - `recipe/`: [`similarity`] is the CLIP Snake reward math; [`trajectory`], [`head`] and
//!   [`head_registry`] are the RoboReward recipe (shared with the `reward-train` crate, with
//!   [`f32_tensors`] and [`atomic_file`] for its files); [`prompts`] serves learned prompts and
//!   [`registry`] reloads named files.
//! - [`client`] is the other side: how the Rust client tools (`reward-server health`,
//!   `snake-ppo`, `reward-head`) dial a server, with TLS and API keys.

#![warn(missing_docs)]

mod api;
pub mod client;
mod engine;
mod error;
mod input;
mod metrics;
mod onnx;
mod recipe;
mod server;
mod tenancy;
mod transport;

pub use engine::batcher;
pub use input::{preprocess, resize, templates, tokenize};
pub use onnx::{clip_model, device, io_binding, model_dir, runtime};
pub use recipe::{
    atomic_file, f32_tensors, head, head_registry, prompts, registry, similarity, trajectory,
};
pub use transport::{connection, tls};

/// Generated gRPC types and stubs of `proto/reward/v1/reward.proto`.
#[allow(missing_docs)]
pub mod proto {
    tonic::include_proto!("reward.v1");

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("reward_descriptor");
}

pub use engine::{Engine, EngineConfig};
pub use server::{ServerConfig, run};
