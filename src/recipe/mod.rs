//! The two studies' reward math, shared with the `reward-train` crate so training and serving
//! compute the same thing: CLIP Snake's similarity and RoboReward's trajectory pooling and head,
//! the named files a server serves (heads, learned prompts) and the helpers that write them.

pub mod atomic_file;
pub mod f32_tensors;
pub mod head;
pub mod head_registry;
pub mod prompts;
pub mod registry;
pub mod similarity;
pub mod trajectory;
