//! Scoring frames: the reward server's scaled CLIP similarity, or the pixel-loss baseline.
//!
//! Training ([`super::clip_env::ClipVecEnv`]) and evaluation (`snake-ppo eval` and `table`) score
//! frames the same way, so the scorer is its own value rather than an environment with no
//! environments in it. A server scorer holds one connection for its whole life, connected up
//! front so that a missing server, a refused TLS handshake or a bad address fails at once, and
//! sends every batch of frames in ONE `Similarity` call so the server batches them. The
//! pixel-loss baseline scores a frame by minus its mean squared pixel error to the closest
//! reference image, computed here, without a server.
//!
//! A server goal is a text (optionally under prompt templates) or a learned prompt the server
//! holds by name (`reward-server --prompt NAME=PATH`, tuned by `tools/tune_prompt.py`): the
//! study's three ways to write a goal, single prompt, prompt ensembling and prompt tuning.

use std::path::Path;

use reward_server::client::{Client, ConnectArgs};
use reward_server::proto::{
    EmbedRequest, Image, InfoRequest, RawImage, SimilarityRequest, TemplateSet, image::Data,
};

use super::ppo::PpoError;
use super::render::FRAME_SIZE;
use crate::rpc::{self, RpcError};

/// What the server scores frames against.
#[derive(Debug, Clone, PartialEq)]
pub enum Goal {
    /// A goal text, under prompt templates.
    Text {
        /// The goal text.
        text: String,
        /// Prompt templates.
        templates: TemplateSet,
    },
    /// A learned prompt the server serves under this name (`SimilarityRequest.prompt`).
    Learned(String),
}

impl Goal {
    /// The goal text verbatim, no templates.
    pub fn text(text: &str) -> Self {
        Self::Text {
            text: text.into(),
            templates: TemplateSet::None,
        }
    }

    /// The request that scores `images` against this goal.
    fn request(&self, images: Vec<Image>) -> SimilarityRequest {
        match self {
            Self::Text { text, templates } => SimilarityRequest {
                images,
                text: text.clone(),
                templates: *templates as i32,
                ..Default::default()
            },
            Self::Learned(name) => SimilarityRequest {
                images,
                prompt: name.clone(),
                ..Default::default()
            },
        }
    }
}

/// Where rewards come from.
pub enum RewardSource {
    /// The reward server's scaled CLIP similarity to `goal`.
    Clip {
        /// How to reach the server.
        connect: ConnectArgs,
        /// What frames are scored against.
        goal: Goal,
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

/// A connection to the server and the goal it scores against.
struct Remote {
    client: Client,
    runtime: tokio::runtime::Runtime,
    goal: Goal,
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
            RewardSource::Clip { connect, goal } => {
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
                    goal,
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
                let images = raw_images(frames);
                self.stats.calls += 1;
                self.stats.frames += images.len() as u64;
                let request = remote.goal.request(images);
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

/// 64 x 64 RGB frames as the server's raw images.
pub(crate) fn raw_images(frames: Vec<Vec<u8>>) -> Vec<Image> {
    frames
        .into_iter()
        .map(|rgb| Image {
            data: Some(Data::Raw(RawImage {
                width: FRAME_SIZE,
                height: FRAME_SIZE,
                rgb,
            })),
        })
        .collect()
}

impl Scorer {
    /// The server's unit-length image embeddings of 64 x 64 RGB frames, in one `Embed` call.
    pub fn embed(&mut self, frames: Vec<Vec<u8>>) -> Result<Vec<Vec<f32>>, PpoError> {
        let Backend::Remote(remote) = &mut self.backend else {
            return Err(PpoError::Env(
                "embedding frames needs the reward server, not the pixel-loss scorer".into(),
            ));
        };
        let request = EmbedRequest {
            images: raw_images(frames),
            texts: vec![],
        };
        let response = remote
            .runtime
            .block_on(remote.client.embed(request))
            .map_err(|s| RpcError::status("Embed", s))?
            .into_inner();
        // `Embedding` is always L2-normalised by the server.
        Ok(response.images.into_iter().map(|e| e.values).collect())
    }

    /// The names of the learned prompts the server serves (empty for the pixel scorer).
    pub fn learned_prompts(&mut self) -> Result<Vec<String>, PpoError> {
        let Backend::Remote(remote) = &mut self.backend else {
            return Ok(Vec::new());
        };
        let info = remote
            .runtime
            .block_on(remote.client.info(InfoRequest {}))
            .map_err(|s| RpcError::status("Info", s))?
            .into_inner();
        Ok(info.prompts.into_iter().map(|p| p.name).collect())
    }
}

/// Cosine distance `1 - cos(a, b)` of two unit-length vectors.
pub fn cosine_distance(a: &[f32], b: &[f32]) -> f32 {
    1.0 - a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>()
}

/// Mean squared pixel error (0..1 scale) between two RGB frames: minus `pixel_reward`.
pub fn pixel_distance(frame: &[u8], reference: &[u8]) -> f32 {
    -pixel_reward(frame, reference)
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
    fn goals_fill_the_request_field_the_server_reads() {
        let text = Goal::Text {
            text: "a red W".into(),
            templates: TemplateSet::Imagenet80,
        }
        .request(vec![]);
        assert_eq!(text.text, "a red W");
        assert_eq!(text.templates, TemplateSet::Imagenet80 as i32);
        assert!(text.prompt.is_empty());
        let learned = Goal::Learned("a_red_W".into()).request(vec![]);
        assert_eq!(learned.prompt, "a_red_W");
        assert!(learned.text.is_empty() && learned.texts.is_empty());
    }

    #[test]
    fn distances_are_zero_for_a_match() {
        let e = [0.6, 0.8];
        assert!(cosine_distance(&e, &e).abs() < 1e-6);
        assert!((cosine_distance(&[1.0, 0.0], &[0.0, 1.0]) - 1.0).abs() < 1e-6);
        assert!((cosine_distance(&[1.0, 0.0], &[-1.0, 0.0]) - 2.0).abs() < 1e-6);
        let white = vec![255u8; 12];
        assert_eq!(pixel_distance(&white, &white), 0.0);
        assert!((pixel_distance(&white, &[0u8; 12]) - 1.0).abs() < 1e-6);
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
