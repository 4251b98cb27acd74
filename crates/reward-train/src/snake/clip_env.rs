//! The Snake as a vector environment whose reward comes from `reward-server`.
//!
//! Every step, the frames of all environments that are due (every `n_eval` steps) go to the
//! server in ONE `Similarity` call over one reused gRPC channel, so the server batches them.
//! The reward is `R = env_weight * r_env + clip_weight * R_clip`, with `r_env = 0` for the Snake
//! and `R_clip` the server's scaled similarity. The pixel-loss baseline instead scores a frame by
//! minus its mean squared pixel error to the closest reference image, computed client-side.

use std::path::Path;

use super::env::{ACTION_DIM, OBS_DIM, SnakeEnv};
use super::ppo::{PpoError, VecEnv, VecStep};
use super::render::FRAME_SIZE;
use super::world::Robot;
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{Image, RawImage, SimilarityRequest, TemplateSet, image::Data};

/// Where rewards come from.
pub enum RewardSource {
    /// The reward server's scaled CLIP similarity to `prompt`.
    Clip {
        /// The server's address, e.g. `http://127.0.0.1:50051`.
        server: String,
        /// The goal text.
        prompt: String,
        /// Prompt templates.
        templates: TemplateSet,
    },
    /// Minus the mean squared pixel error (0..1 scale) to the closest reference frame.
    Pixel {
        /// Reference frames, 64 x 64 RGB.
        references: Vec<Vec<u8>>,
    },
}

/// Loads every PNG/JPEG in `dir` as a 64 x 64 RGB reference frame.
pub fn load_references(dir: &Path) -> Result<Vec<Vec<u8>>, PpoError> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir)
        .map_err(|e| PpoError::Env(format!("cannot read {}: {e}", dir.display())))?;
    let mut paths: Vec<_> = entries.filter_map(Result::ok).map(|e| e.path()).collect();
    paths.sort();
    for p in paths {
        let ext = p
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        if !["png", "jpg", "jpeg"].contains(&ext.as_str()) {
            continue;
        }
        let img = image::open(&p)
            .map_err(|e| PpoError::Env(format!("cannot read reference {}: {e}", p.display())))?;
        let img = img
            .resize_exact(
                FRAME_SIZE,
                FRAME_SIZE,
                image::imageops::FilterType::Triangle,
            )
            .into_rgb8();
        out.push(img.into_raw());
    }
    if out.is_empty() {
        return Err(PpoError::Env(format!(
            "no PNG or JPEG reference images in {}",
            dir.display()
        )));
    }
    Ok(out)
}

/// Minus the mean squared error between two RGB frames, pixels scaled to [0, 1].
pub fn pixel_reward(frame: &[u8], reference: &[u8]) -> f32 {
    let sum: f32 = frame
        .iter()
        .zip(reference)
        .map(|(&a, &b)| {
            let d = (f32::from(a) - f32::from(b)) / 255.0;
            d * d
        })
        .sum();
    -sum / frame.len() as f32
}

/// Counters of what was sent to the server.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct CallStats {
    /// `Similarity` calls made.
    pub calls: u64,
    /// Frames scored in them.
    pub frames: u64,
}

/// Eight (by default) Snakes or Octopuses scored by the server.
pub struct ClipVecEnv {
    envs: Vec<SnakeEnv>,
    source: RewardSource,
    client: Option<RewardServiceClient<tonic::transport::Channel>>,
    runtime: tokio::runtime::Runtime,
    env_weight: f32,
    clip_weight: f32,
    stats: CallStats,
    best: Option<(f32, Vec<u8>)>,
}

impl ClipVecEnv {
    /// `n` environments of `robot`, seeded from `seed`, scored by `source`.
    pub fn new(
        robot: Robot,
        n: usize,
        n_eval: usize,
        seed: u64,
        source: RewardSource,
        env_weight: f32,
        clip_weight: f32,
    ) -> Result<Self, PpoError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| PpoError::Env(e.to_string()))?;
        let envs = (0..n)
            .map(|i| {
                SnakeEnv::new(
                    robot,
                    n_eval,
                    seed.wrapping_mul(1000).wrapping_add(i as u64),
                )
            })
            .collect();
        // One channel for the whole run, connected up front so a missing server fails at once.
        let client = match &source {
            RewardSource::Clip { server, .. } => {
                let endpoint = tonic::transport::Endpoint::from_shared(server.clone())
                    .map_err(|e| PpoError::Env(format!("bad server address {server:?}: {e}")))?;
                let channel = runtime.block_on(endpoint.connect()).map_err(|e| {
                    PpoError::Env(format!("cannot reach the reward server at {server}: {e}"))
                })?;
                Some(RewardServiceClient::new(channel).max_decoding_message_size(64 << 20))
            }
            RewardSource::Pixel { .. } => None,
        };
        Ok(Self {
            envs,
            source,
            client,
            runtime,
            env_weight,
            clip_weight,
            stats: CallStats::default(),
            best: None,
        })
    }

    /// What has been sent to the server so far.
    pub fn stats(&self) -> CallStats {
        self.stats
    }

    /// The highest-scoring frame seen so far and its score.
    pub fn best(&self) -> Option<&(f32, Vec<u8>)> {
        self.best.as_ref()
    }

    /// The current frame of environment `i`.
    pub fn render(&mut self, i: usize) -> Vec<u8> {
        self.envs[i].render()
    }

    /// Scores frames: the server's rewards (and similarities), or pixel rewards.
    pub fn score(&mut self, frames: Vec<Vec<u8>>) -> Result<(Vec<f32>, Vec<f32>), PpoError> {
        match &mut self.source {
            RewardSource::Clip {
                prompt, templates, ..
            } => {
                let client = self.client.as_mut().expect("connected in new");
                let images = frames
                    .into_iter()
                    .map(|rgb| Image {
                        data: Some(Data::Raw(RawImage {
                            width: FRAME_SIZE,
                            height: FRAME_SIZE,
                            rgb,
                        })),
                    })
                    .collect::<Vec<_>>();
                self.stats.calls += 1;
                self.stats.frames += images.len() as u64;
                let request = SimilarityRequest {
                    images,
                    text: prompt.clone(),
                    templates: *templates as i32,
                    ..Default::default()
                };
                let response = self
                    .runtime
                    .block_on(client.similarity(request))
                    .map_err(|s| {
                        PpoError::Env(format!("reward server: {} ({:?})", s.message(), s.code()))
                    })?
                    .into_inner();
                Ok((response.rewards, response.similarities))
            }
            RewardSource::Pixel { references } => {
                let r: Vec<f32> = frames
                    .iter()
                    .map(|f| {
                        references
                            .iter()
                            .map(|r| pixel_reward(f, r))
                            .fold(f32::MIN, f32::max)
                    })
                    .collect();
                Ok((r.clone(), r))
            }
        }
    }
}

impl VecEnv for ClipVecEnv {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    fn action_dim(&self) -> usize {
        ACTION_DIM
    }
    fn observations(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.obs()).collect()
    }
    fn step(&mut self, actions: &[f32]) -> Result<VecStep, PpoError> {
        let n = self.envs.len();
        let mut out = VecStep {
            rewards: vec![0.0; n],
            dones: vec![false; n],
            truncated_obs: vec![None; n],
        };
        let mut due = Vec::new();
        let mut frames = Vec::new();
        for (i, (env, action)) in self
            .envs
            .iter_mut()
            .zip(actions.chunks(ACTION_DIM))
            .enumerate()
        {
            let step = env.step(action);
            out.dones[i] = step.done;
            if let Some(frame) = step.frame {
                due.push(i);
                frames.push(frame);
            }
        }
        if !frames.is_empty() {
            let (rewards, scores) = self.score(frames.clone())?;
            for ((&i, r), (s, frame)) in due.iter().zip(&rewards).zip(scores.iter().zip(frames)) {
                out.rewards[i] = self.env_weight * 0.0 + self.clip_weight * r;
                if self.best.as_ref().is_none_or(|(b, _)| s > b) {
                    self.best = Some((*s, frame));
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_reward_is_zero_for_a_match_and_minus_one_for_the_opposite() {
        let white = vec![255u8; 12];
        let black = vec![0u8; 12];
        assert_eq!(pixel_reward(&white, &white), 0.0);
        assert!((pixel_reward(&white, &black) + 1.0).abs() < 1e-6);
        let grey = vec![127u8; 12];
        let r = pixel_reward(&grey, &black);
        assert!((r + (127.0f32 / 255.0).powi(2)).abs() < 1e-6);
    }
}
