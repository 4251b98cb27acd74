//! The two studies' reward math, shared with the `reward-train` crate so training and serving
//! compute the same thing: CLIP Snake's similarity and RoboReward's trajectory pooling and head,
//! the named files a server serves (heads, learned prompts) and the helpers that write them.

pub(crate) mod atomic_file;
pub(crate) mod attention;
pub(crate) mod f32_tensors;
pub(crate) mod head;
pub(crate) mod head_registry;
pub(crate) mod prompts;
pub(crate) mod registry;
pub(crate) mod similarity;
pub(crate) mod trajectory;
