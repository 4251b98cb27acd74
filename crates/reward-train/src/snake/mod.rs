//! CLIP Snake: a 2D robot that learns, with PPO, to look like a sentence.
//!
//! The robot world ([`world`]), its camera ([`render`]) and the RL environment around them
//! ([`env`](mod@env)) are client-side: the trainer sends rendered frames to `reward-server` and learns
//! from the similarities it answers. In reading order:
//! - [`world`], [`render`], [`env`](mod@env): the robots, their frames, episodes and reward timing;
//! - [`vocab`]: the colours and shapes captions and prompts name;
//! - [`scorer`], [`clip_env`]: frames scored by the server (or the pixel-loss baseline), and the
//!   vector environment that batches them; [`learned`]: whole episodes scored by a trajectory
//!   reward head (`ScoreTrajectory`), the learned reward inside PPO;
//! - [`ppo`]: the trainer; [`pendulum`]: the check that it learns at all;
//! - [`dataset`]: the captioned pictures that trained `models/snake-clip`; [`plot`]: figures.

pub mod clip_env;
pub mod dataset;
pub mod env;
pub mod learned;
pub mod pendulum;
pub mod plot;
pub mod ppo;
pub mod render;
pub mod scorer;
pub mod vocab;
pub mod world;
