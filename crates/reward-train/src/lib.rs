//! `reward_train`: the training side of the reward server.
//!
//! Everything here is a client of `reward-server` or of the recipe it shares with it:
//! - [`snake`]: the CLIP Snake study. A 2D robot of five colour-changing segments (rapier2d),
//!   its renderer, a gymnasium-style environment whose reward comes from the server's
//!   `Similarity`, a CleanRL-style PPO (candle), the captioned dataset that trained
//!   `models/snake-clip`, and the plots (learning curves, frames).
//! - [`roboreward`]: the RoboReward study. Manifests of robot videos, the embedding cache built
//!   through the server's `Embed`, the MLP head's trainer and evaluator, and a synthetic
//!   benchmark. The online half (frame sampling, pooling, the head's forward pass) lives in
//!   `reward_server::trajectory` and `reward_server::head`, so training and serving cannot drift.
//! - [`rpc`]: how both tools call the server (address forms, TLS, API keys through
//!   `reward_server::client`) and what a failed call says; [`split`]: train and test.
//!
//! It is its own crate so that the server builds none of the physics, autodiff or plotting it
//! needs.

#![warn(missing_docs)]

pub mod roboreward;
pub mod rpc;
pub mod snake;
pub mod split;
