//! CLIP Snake: a 2D robot that learns, with PPO, to look like a sentence.
//!
//! The robot world ([`world`]), its camera ([`render`]) and the RL environment around them
//! ([`env`]) are client-side: the trainer sends rendered frames to `reward-server` and learns
//! from the similarities it answers.

pub mod clip_env;
pub mod dataset;
pub mod env;
pub mod pendulum;
pub mod plot;
pub mod ppo;
pub mod render;
pub mod world;
