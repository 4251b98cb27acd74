//! `reward_server`: a gRPC reward server for robot learning.
//!
//! Training workers send camera frames and instructions; the server runs a frozen CLIP (ONNX,
//! through `ort`) behind one dynamic batcher per tower and answers with embeddings, image-text
//! similarities and scaled rewards. The transport-free core (`engine`) is what tests call
//! in-process; `service` is the thin gRPC layer over it and [`run`] wires everything.
//!
//! The layers, one folder each, from the wire inwards:
//! - `server` wires it all and owns shutdown; `metrics` serves Prometheus; [`Limits`] holds
//!   every bound and its default.
//! - `transport/`: [`connection`] accepts sockets and puts deadlines on them; [`tls`] serves TLS
//!   with reloadable certificates; `layers` are the request layers, one concern each
//!   (accounting, deadline, authentication, admission, body budget), composed in `server`;
//!   `auth` reads API keys.
//! - `api/`: `service` turns proto messages into engine calls after `validate` has checked each
//!   request once; `codec` explains undecodable messages; `error` (at the root) maps failures to gRPC codes.
//! - `engine/`: `Engine` is the request pipeline; [`batcher`] batches jobs for one model
//!   thread; `decode_pool` preprocesses images under the memory budget; `text_cache` remembers
//!   text embeddings.
//! - `input/`: [`preprocess`] and [`resize`] are OpenAI's image transform; [`tokenize`] and
//!   [`templates`] turn text into prompts and tokens.
//! - `onnx/`: [`clip_model`] holds the two ONNX sessions; [`device`] picks execution providers;
//!   [`io_binding`] binds a tower's buffers; [`runtime`] finds and loads ONNX Runtime;
//!   [`model_dir`] reads a model directory.
//! - `tenancy/`: `tenant` says who a request belongs to (weights, quotas, metric labels);
//!   `fair_pool` admits tenants fairly to each bounded pool. The batchers' `fair_queue` and the
//!   decode workers' `fair_semaphore` (in `engine/`) serve them in weighted fair order.
//! - `recipe/`: [`similarity`] is the CLIP Snake reward math; [`trajectory`], [`head`] and
//!   [`head_registry`] are the RoboReward recipe (shared with the `reward-train` crate, with
//!   [`f32_tensors`] and [`atomic_file`] for its files); [`prompts`] serves learned prompts and
//!   `registry` reloads named files.
//! - [`client`] is the other side: how the Rust client tools (`reward-server health`,
//!   `snake-ppo`, `reward-head`) dial a server, with TLS and API keys.

#![warn(missing_docs)]
#![warn(unreachable_pub)]

mod api;
pub mod client;
mod engine;
mod error;
mod input;
mod limits;
mod memory;
mod metrics;
mod onnx;
mod recipe;
mod server;
mod tenancy;
mod transport;

#[cfg(test)]
mod fuzz;

// The public API: what the `reward-train` crate, the benches and the tests use. Everything else
// is private to its layer.

/// Whole-or-nothing file writes.
pub mod atomic_file {
    pub use crate::recipe::atomic_file::{write, write_with};
}
/// The dynamic batcher's model trait and limits.
pub mod batcher {
    pub use crate::engine::batcher::{BatchModel, BatcherConfig};
}
/// The CLIP towers as ONNX Runtime sessions.
pub mod clip_model {
    pub use crate::onnx::clip_model::{SessionOptions, TextTower, VisionTower};
}
/// Connection deadlines.
pub mod connection {
    pub use crate::transport::connection::ConnectionLimits;
}
/// Execution providers.
pub mod device {
    pub use crate::onnx::device::{
        CpuBf16, Device, DeviceRequest, OpenVinoPrecision, Provider, ProviderOptions, cpu_bf16,
    };
}
/// f32 tensors in safetensors files.
pub mod f32_tensors {
    pub use crate::recipe::f32_tensors::{read, to_le_bytes, view};
}
/// RoboReward's reward head.
pub mod head {
    pub use crate::recipe::head::{HeadMeta, Pooling, RewardHead, hex_sha256};
}
/// Order-aware attention pooling of a trajectory's frames, shared by the server and the trainer.
pub mod attention {
    pub use crate::recipe::attention::{
        AttentionPool, AttentionShape, LAYER_PARAMS, LN_EPS, input, param_specs,
    };
}
/// The served heads.
pub mod head_registry {
    pub use crate::recipe::head_registry::parse_spec;
}
/// I/O binding of a tower's buffers.
pub mod io_binding {
    pub use crate::onnx::io_binding::{HostMemory, IoBindingMode};
}
/// A model directory.
pub mod model_dir {
    pub use crate::onnx::model_dir::{ModelDir, Precision};
}
/// OpenAI's image transform.
pub mod preprocess {
    pub use crate::input::preprocess::{ImageConfig, ImageData, Preprocessor};
}
/// Learned prompts.
pub mod prompts {
    pub use crate::recipe::prompts::{parse_spec, to_bytes};
}
/// The resize plan of the image transform.
pub mod resize {
    pub use crate::input::resize::CropPlan;
}
/// Finding and loading ONNX Runtime.
pub mod runtime {
    pub use crate::onnx::runtime::{environment, in_virtualenv};
}
/// CLIP Snake's reward math.
pub mod similarity {
    pub use crate::recipe::similarity::{GoalBaseline, dot, ensemble};
}
/// Prompt templates.
pub mod templates {
    pub use crate::input::templates::imagenet80;
}
/// TLS files.
pub mod tls {
    pub use crate::transport::tls::TlsFiles;
}
/// OpenAI's CLIP text cleaning and tokenizer.
pub mod tokenize {
    pub use crate::input::tokenize::{ClipTokenizer, clean};
}
/// RoboReward's frame sampling and pooling.
pub mod trajectory {
    pub use crate::recipe::trajectory::{
        DEFAULT_FRAMES, distinct_indices, features, sample_indices, zero_shot,
    };
}

/// Generated gRPC types and stubs of `proto/reward/v1/reward.proto`.
#[allow(missing_docs)]
pub mod proto {
    tonic::include_proto!("reward.v1");

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("reward_descriptor");
}

pub use engine::{DEFAULT_MIN_FIDELITY, EngineConfig};
pub use limits::{DEFAULT_MAX_BATCH, Limits};
pub use memory::MAX_MMAP_THRESHOLD;
pub use server::{ServerConfig, run, runtime};
