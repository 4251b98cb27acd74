//! The RoboReward recipe's offline half: datasets of trajectories, their frozen-CLIP embeddings,
//! training and evaluating a reward head, and a synthetic benchmark from the Snake world.
//!
//! The online half (sampling, pooling, the head's forward pass) lives in [`reward_server::trajectory`]
//! and [`reward_server::head`], which the server and these tools share.

pub mod attention;
pub mod cache;
pub mod evaluate;
pub mod lerobot;
pub mod manifest;
pub mod stats;
pub mod synth;
pub mod train;
pub mod video;
