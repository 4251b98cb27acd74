//! Scoring frames: the reward server's scaled CLIP similarity, or the pixel-loss baseline.
//!
//! Training ([`super::clip_env::ClipVecEnv`]) and evaluation (`snake-ppo eval` and `table`) score
//! frames the same way, so the scorer is its own value rather than an environment with no
//! environments in it. A server scorer holds one connection for its whole life, connected up
//! front so that a missing server, a refused TLS handshake or a bad address fails at once, and
//! sends every batch of frames in ONE `Similarity` call so the server batches them. The
//! pixel-loss baseline scores a frame by minus its mean squared pixel error to the closest
//! reference image, computed here, without a server.

use std::path::Path;

use reward_server::client::{Client, ConnectArgs};
use reward_server::proto::{Image, RawImage, SimilarityRequest, TemplateSet, image::Data};

use super::ppo::PpoError;
use super::render::FRAME_SIZE;
use crate::rpc::{self, RpcError};

/// Where rewards come from.
pub enum RewardSource {
    /// The reward server's scaled CLIP similarity to `prompt`.
    Clip {
        /// How to reach the server.
        connect: ConnectArgs,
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
fn pixel_reward(frame: &[u8], reference: &[u8]) -> f32 {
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

/// The scores of a batch of frames, in frame order.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// The rewards: the server's scaled similarities, or the pixel rewards.
    pub rewards: Vec<f32>,
    /// What "best frame" is judged by: the raw cosine similarities, or the pixel rewards.
    pub similarities: Vec<f32>,
}

/// A connection to the server and the prompt it scores against.
struct Remote {
    client: Client,
    runtime: tokio::runtime::Runtime,
    prompt: String,
    templates: TemplateSet,
}

enum Backend {
    Remote(Box<Remote>),
    Pixel(Vec<Vec<u8>>),
}

/// Scores frames from one [`RewardSource`].
pub struct Scorer {
    backend: Backend,
    stats: CallStats,
}

impl Scorer {
    /// A scorer for `source`; a server source is connected now.
    pub fn new(source: RewardSource) -> Result<Self, PpoError> {
        let backend = match source {
            RewardSource::Clip {
                connect,
                prompt,
                templates,
            } => {
                let runtime = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| PpoError::Env(format!("cannot start the async runtime: {e}")))?;
                let client = runtime
                    .block_on(rpc::connect(&connect))
                    .map_err(RpcError::from)?;
                Backend::Remote(Box::new(Remote {
                    client,
                    runtime,
                    prompt,
                    templates,
                }))
            }
            RewardSource::Pixel { references } => Backend::Pixel(references),
        };
        Ok(Self {
            backend,
            stats: CallStats::default(),
        })
    }

    /// What has been sent to the server so far.
    pub fn stats(&self) -> CallStats {
        self.stats
    }

    /// Scores 64 x 64 RGB frames: in one `Similarity` call, or against the references.
    pub fn score(&mut self, frames: Vec<Vec<u8>>) -> Result<Scores, PpoError> {
        match &mut self.backend {
            Backend::Remote(remote) => {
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
                    text: remote.prompt.clone(),
                    templates: remote.templates as i32,
                    ..Default::default()
                };
                let response = remote
                    .runtime
                    .block_on(remote.client.similarity(request))
                    .map_err(|s| RpcError::status("Similarity", s))?
                    .into_inner();
                Ok(Scores {
                    rewards: response.rewards,
                    similarities: response.similarities,
                })
            }
            Backend::Pixel(references) => {
                let r: Vec<f32> = frames
                    .iter()
                    .map(|f| {
                        references
                            .iter()
                            .map(|r| pixel_reward(f, r))
                            .fold(f32::MIN, f32::max)
                    })
                    .collect();
                Ok(Scores {
                    rewards: r.clone(),
                    similarities: r,
                })
            }
        }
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

    #[test]
    fn the_pixel_scorer_takes_the_closest_reference() {
        let white = vec![255u8; 12];
        let black = vec![0u8; 12];
        let mut scorer = Scorer::new(RewardSource::Pixel {
            references: vec![black.clone(), white.clone()],
        })
        .unwrap();
        let scores = scorer.score(vec![white, black]).unwrap();
        assert_eq!(scores.rewards, vec![0.0, 0.0]);
        assert_eq!(scores.similarities, scores.rewards);
        assert_eq!(scorer.stats().calls, 0, "no server calls for pixel rewards");
    }
}
