//! The transport-free core: model, batchers, cache and the request pipeline.
//!
//! An [`Engine`] is what the gRPC layer calls and what tests call in-process. It validates items
//! before anything is queued, decodes and preprocesses images on tokio's blocking pool, serves
//! repeated prompts from the text cache, sends the rest through the towers' batchers and does the
//! reward math on the rows that come back.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use crate::batcher::{Batcher, BatcherConfig};
use crate::decode_pool::DecodePool;
use crate::error::{ServiceError, StartupError};
use crate::head_registry::{Heads, LoadedHead};
use crate::model_dir::ModelDir;
use crate::preprocess::{ImageData, Preprocessor};
use crate::similarity::{GoalBaseline, dot, ensemble, scaled_reward};
use crate::templates::Templates;
use crate::text_cache::TextCache;
use crate::tokenize::ClipTokenizer;
use crate::tower::{SessionOptions, TextTower, VisionTower};
use crate::trajectory::{distinct_indices, features, sample_indices};

/// Longest text accepted, in bytes (CLIP sees at most 77 tokens of it anyway).
pub const MAX_TEXT_BYTES: usize = 16 * 1024;

/// Most frames a request may ask to sample from one trajectory.
pub const MAX_SAMPLED_FRAMES: usize = 1024;

/// Everything needed to load an engine.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The model directory (Hugging Face ONNX layout).
    pub model_dir: PathBuf,
    /// Use the `_quantized` graphs.
    pub quantized: bool,
    /// The ONNX Runtime library, if not found automatically.
    pub ort_lib: Option<PathBuf>,
    /// How each tower's ONNX session runs (threads, spinning).
    pub session: SessionOptions,
    /// The vision tower's batcher limits.
    pub vision: BatcherConfig,
    /// The text tower's batcher limits.
    pub text: BatcherConfig,
    /// Most images accepted in one request.
    pub max_images_per_request: usize,
    /// Most pixels accepted in one image.
    pub max_pixels_per_image: u64,
    /// Prompts kept in the text-embedding cache (0 disables it).
    pub text_cache_size: usize,
    /// Most bytes the text cache holds (prompts and embeddings).
    pub text_cache_bytes: usize,
    /// Most bytes of preprocessing memory in flight server-wide (decoded pixels and buffers).
    pub max_decode_bytes: u64,
    /// Most images preprocessed at once.
    pub decode_threads: usize,
    /// Most texts in one Embed request.
    pub max_texts_per_request: usize,
    /// Most custom templates in one request.
    pub max_templates: usize,
    /// Longest custom template, in bytes.
    pub max_template_bytes: usize,
    /// Pad every text batch to the full context instead of its longest row.
    pub pad_text_to_context: bool,
    /// Trajectory reward heads to serve, `(name, file)`.
    pub heads: Vec<(String, PathBuf)>,
}

impl EngineConfig {
    /// Defaults for serving `model_dir`.
    pub fn new(model_dir: impl Into<PathBuf>) -> Self {
        Self {
            model_dir: model_dir.into(),
            quantized: false,
            ort_lib: None,
            session: SessionOptions {
                threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
                spinning: true,
            },
            vision: BatcherConfig::default(),
            text: BatcherConfig::default(),
            max_images_per_request: 256,
            max_pixels_per_image: 4096 * 4096,
            text_cache_size: 4096,
            text_cache_bytes: 64 << 20,
            max_decode_bytes: 512 << 20,
            decode_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            max_texts_per_request: 256,
            max_templates: 128,
            max_template_bytes: 1024,
            pad_text_to_context: false,
            heads: Vec::new(),
        }
    }
}

/// What the engine reports about itself (the `Info` RPC).
#[derive(Debug, Clone)]
pub struct EngineInfo {
    /// The model directory in use.
    pub model: ModelDir,
    /// Embedding size measured on the loaded graphs.
    pub embedding_dim: usize,
    /// SHA-256 over the graphs and tokenizer in use.
    pub fingerprint: String,
    /// The vision batcher's limits.
    pub vision: BatcherConfig,
    /// The text batcher's limits.
    pub text: BatcherConfig,
    /// Most images in one request.
    pub max_images_per_request: usize,
    /// Most pixels in one image.
    pub max_pixels_per_image: u64,
    /// Most texts in one Embed request.
    pub max_texts_per_request: usize,
    /// Most custom templates in one request.
    pub max_templates: usize,
    /// Longest custom template, in bytes.
    pub max_template_bytes: usize,
}

/// A similarity query in domain terms (the `Similarity` RPC after validation of its fields).
#[derive(Debug, Clone)]
pub struct SimilarityQuery {
    /// The frames to score.
    pub images: Vec<ImageData>,
    /// The goal text.
    pub text: String,
    /// How the goal text becomes prompts.
    pub templates: Templates,
    /// Similarity mapped to reward -1.
    pub low: f32,
    /// Similarity mapped to reward 0.
    pub high: f32,
    /// VLM-RM baseline text and projection strength.
    pub baseline: Option<(String, f32)>,
}

/// Similarities and rewards, one per image.
#[derive(Debug, Clone, PartialEq)]
pub struct SimilarityResult {
    /// Cosine similarity of each image with the goal embedding.
    pub similarities: Vec<f32>,
    /// Scaled similarity, or the goal-baseline reward when a baseline was given.
    pub rewards: Vec<f32>,
}

/// A trajectory-scoring query (the `ScoreTrajectory` RPC after conversion of its fields).
#[derive(Debug, Clone)]
pub struct TrajectoryQuery {
    /// Each trajectory's frames, in time order, and its instruction.
    pub trajectories: Vec<(Vec<ImageData>, String)>,
    /// The head's name; empty picks the only head.
    pub head: String,
    /// Frames sampled per trajectory; `None` uses the head's own number.
    pub num_frames: Option<usize>,
}

/// Trajectory rewards, one per trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryScores {
    /// Rewards on the training data's scale.
    pub rewards: Vec<f32>,
    /// The head's z-scored outputs.
    pub normalized: Vec<f32>,
}

/// The loaded model behind its batchers.
pub struct Engine {
    info: EngineInfo,
    decoder: DecodePool,
    tokenizer: Arc<ClipTokenizer>,
    vision: Batcher<Vec<f32>>,
    text: Batcher<Vec<i64>>,
    cache: TextCache,
    heads: Heads,
}

impl Engine {
    /// Loads the model directory, starts both towers and checks that they run.
    pub fn load(config: &EngineConfig) -> Result<Self, StartupError> {
        let model = ModelDir::open(&config.model_dir, config.quantized)?;
        let env = crate::runtime::environment(config.ort_lib.as_deref())?;
        let tokenizer = Arc::new(ClipTokenizer::from_file(
            &model.tokenizer,
            model.context_length,
        )?);
        let preprocessor = Preprocessor::new(model.image.clone(), config.max_pixels_per_image);
        let threads = config.session;
        let mut vision =
            VisionTower::load(&env, &model.vision_onnx, threads, model.image.crop_size)?;
        let mut text = TextTower::load(
            &env,
            &model.text_onnx,
            threads,
            model.context_length,
            config.pad_text_to_context,
        )?;

        // A first run of each tower proves the graphs work and measures the embedding size.
        use crate::batcher::BatchModel;
        let probe = |r: Result<Vec<Vec<f32>>, String>, path: &std::path::Path| {
            r.map_err(|e| StartupError::malformed(path, format!("test run failed: {e}")))
                .map(|rows| rows[0].len())
        };
        let image_dim = probe(
            vision.run(&[vec![0.0; vision.input_len()]]),
            &model.vision_onnx,
        )?;
        let ids = tokenizer
            .encode("a photo of a robot.")
            .map_err(|e| StartupError::malformed(&model.tokenizer, e))?;
        let text_dim = probe(text.run(&[ids]), &model.text_onnx)?;
        // The longest row the tokenizer can make must run too, or long instructions would fail
        // at request time: config.json's context has to match the graph's position embeddings.
        let longest = tokenizer
            .encode(&"robot ".repeat(model.context_length))
            .map_err(|e| StartupError::malformed(&model.tokenizer, e))?;
        text.run(&[longest]).map_err(|e| {
            StartupError::malformed(
                model.root.join("config.json"),
                format!(
                    "text_config.max_position_embeddings is {} but the text graph fails on a row that long: {}",
                    model.context_length,
                    e.lines().next().unwrap_or_default().trim()
                ),
            )
        })?;
        if image_dim != text_dim {
            return Err(StartupError::malformed(
                &model.text_onnx,
                format!(
                    "text embeddings have {text_dim} values but image embeddings have {image_dim}"
                ),
            ));
        }
        if image_dim != model.projection_dim {
            tracing::warn!(
                measured = image_dim,
                config = model.projection_dim,
                "embedding size differs from config.json's projection_dim; using the measured one"
            );
        }
        let fingerprint = model.fingerprint()?;
        let heads = Heads::load(&config.heads, &fingerprint, image_dim)?;
        let spawn_failed =
            |e: std::io::Error| StartupError::Serve(format!("cannot start batcher thread: {e}"));
        let info = EngineInfo {
            model,
            embedding_dim: image_dim,
            fingerprint,
            vision: config.vision,
            text: config.text,
            max_images_per_request: config.max_images_per_request,
            max_pixels_per_image: config.max_pixels_per_image,
            max_texts_per_request: config.max_texts_per_request,
            max_templates: config.max_templates,
            max_template_bytes: config.max_template_bytes,
        };
        Ok(Self {
            vision: Batcher::spawn("vision", vision, config.vision).map_err(spawn_failed)?,
            text: Batcher::spawn("text", text, config.text).map_err(spawn_failed)?,
            info,
            decoder: DecodePool::new(preprocessor, config.max_decode_bytes, config.decode_threads),
            tokenizer,
            cache: TextCache::new(config.text_cache_size, config.text_cache_bytes),
            heads,
        })
    }

    /// What the engine runs and its limits.
    pub fn info(&self) -> &EngineInfo {
        &self.info
    }

    /// The tokenizer in use.
    pub fn tokenizer(&self) -> &ClipTokenizer {
        &self.tokenizer
    }

    /// Checks the image count of a request before anything is read or queued.
    pub fn check_image_count(
        &self,
        field: &str,
        count: usize,
        allow_empty: bool,
    ) -> Result<(), ServiceError> {
        if count == 0 && !allow_empty {
            return Err(ServiceError::invalid(format!(
                "{field} is empty: send at least one image"
            )));
        }
        if count > self.info.max_images_per_request {
            return Err(ServiceError::invalid(format!(
                "{field} has {count} items, more than the limit of {} per request (--max-images-per-request)",
                self.info.max_images_per_request
            )));
        }
        Ok(())
    }

    /// Normalised embeddings of `images`, in order.
    pub async fn embed_images(
        &self,
        images: Vec<ImageData>,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        self.check_image_count("images", images.len(), true)?;
        self.decoder
            .embed(&self.vision, images, |i| format!("images[{i}]"))
            .await
    }

    /// Checks one text field: present, UTF-8 (guaranteed by the type), not too long.
    pub fn check_text(field: &str, text: &str) -> Result<(), ServiceError> {
        if text.trim().is_empty() {
            return Err(ServiceError::invalid(format!("{field} is empty")));
        }
        if text.len() > MAX_TEXT_BYTES {
            return Err(ServiceError::invalid(format!(
                "{field} is {} bytes, more than the limit of {MAX_TEXT_BYTES}",
                text.len()
            )));
        }
        Ok(())
    }

    /// Checks the texts of an Embed request: their number, and each one.
    pub fn check_texts(&self, texts: &[String]) -> Result<(), ServiceError> {
        let limit = self.info.max_texts_per_request;
        if texts.len() > limit {
            return Err(ServiceError::invalid(format!(
                "texts has {} items, more than the limit of {limit} per request (--max-texts-per-request)",
                texts.len()
            )));
        }
        for (i, t) in texts.iter().enumerate() {
            Self::check_text(&format!("texts[{i}]"), t)?;
        }
        Ok(())
    }

    /// Checks a custom template list against the template limits.
    pub fn check_templates(&self, templates: &Templates) -> Result<(), ServiceError> {
        let Templates::Custom(list) = templates else {
            return Ok(());
        };
        let (count, bytes) = (self.info.max_templates, self.info.max_template_bytes);
        if list.len() > count {
            return Err(ServiceError::invalid(format!(
                "custom_templates has {} items, more than the limit of {count} (--max-templates)",
                list.len()
            )));
        }
        if let Some((i, t)) = list.iter().enumerate().find(|(_, t)| t.len() > bytes) {
            return Err(ServiceError::invalid(format!(
                "custom_templates[{i}] is {} bytes, more than the limit of {bytes} (--max-template-bytes)",
                t.len()
            )));
        }
        Ok(())
    }

    /// Normalised embeddings of `prompts` used verbatim, in order; cached prompts skip the model.
    ///
    /// Each distinct missing prompt is tokenized (on the blocking pool, after its text-queue
    /// slot is reserved) and run once.
    pub async fn embed_prompts(&self, prompts: &[String]) -> Result<Vec<Arc<[f32]>>, ServiceError> {
        let mut out: Vec<Option<Arc<[f32]>>> = Vec::with_capacity(prompts.len());
        let mut missing: Vec<String> = Vec::new();
        let mut slot_of: HashMap<&str, usize> = HashMap::new();
        let mut waiting: Vec<(usize, usize)> = Vec::new();
        for (i, p) in prompts.iter().enumerate() {
            if let Some(&m) = slot_of.get(p.as_str()) {
                waiting.push((i, m));
                out.push(None);
                continue;
            }
            match self.cache.get(p) {
                Some(row) => out.push(Some(row)),
                None => {
                    slot_of.insert(p, missing.len());
                    waiting.push((i, missing.len()));
                    missing.push(p.clone());
                    out.push(None);
                }
            }
        }
        if !missing.is_empty() {
            let mut reservation = self.text.reserve(missing.len())?;
            let tokenizer = self.tokenizer.clone();
            let (missing, ids) = tokio::task::spawn_blocking(move || {
                let ids = missing
                    .iter()
                    .map(|p| tokenizer.encode(p))
                    .collect::<Result<Vec<_>, _>>();
                (missing, ids)
            })
            .await
            .map_err(|e| ServiceError::Unavailable(format!("tokenizing stopped: {e}")))?;
            let pending = reservation.submit_all(ids.map_err(ServiceError::invalid)?)?;
            drop(reservation);
            let rows: Vec<Arc<[f32]>> = self
                .text
                .wait_all(pending)
                .await?
                .into_iter()
                .map(Arc::from)
                .collect();
            for (prompt, row) in missing.into_iter().zip(&rows) {
                self.cache.put(prompt, row.clone());
            }
            for (i, m) in waiting {
                out[i] = Some(rows[m].clone());
            }
        }
        Ok(out
            .into_iter()
            .map(|e| e.expect("every prompt was filled"))
            .collect())
    }

    /// The embedding of `text` under `templates`: one prompt, or the normalised mean of several.
    pub async fn text_embedding(
        &self,
        text: &str,
        templates: &Templates,
    ) -> Result<Vec<f32>, ServiceError> {
        let prompts = templates.prompts(text);
        let rows = self.embed_prompts(&prompts).await?;
        Ok(ensemble(rows.iter().map(|r| &r[..])).expect("templates give at least one prompt"))
    }

    /// Checks a similarity query's own fields (texts, scaling, baseline) before any work.
    pub fn check_similarity(&self, q: &SimilarityQuery) -> Result<(), ServiceError> {
        Self::check_text("text", &q.text)?;
        if !(q.low.is_finite() && q.high.is_finite() && q.high > q.low) {
            return Err(ServiceError::invalid(format!(
                "low ({}) must be below high ({}) and both finite",
                q.low, q.high
            )));
        }
        if !(1.0 / (q.high - q.low)).is_finite() {
            return Err(ServiceError::invalid(format!(
                "low ({}) and high ({}) are too close: 1 / (high - low) overflows f32",
                q.low, q.high
            )));
        }
        if let Some((baseline, alpha)) = &q.baseline {
            Self::check_text("baseline", baseline)?;
            if !(0.0..=1.0).contains(alpha) {
                return Err(ServiceError::invalid(format!(
                    "alpha ({alpha}) must be in [0, 1]"
                )));
            }
        }
        self.check_templates(&q.templates)?;
        self.check_image_count("images", q.images.len(), false)
    }

    /// Cosine similarities and rewards of each image against the query's text.
    pub async fn similarity(&self, q: SimilarityQuery) -> Result<SimilarityResult, ServiceError> {
        self.check_similarity(&q)?;
        let texts = async {
            let goal = self.text_embedding(&q.text, &q.templates).await?;
            let baseline = match &q.baseline {
                Some((b, alpha)) => Some((self.text_embedding(b, &q.templates).await?, *alpha)),
                None => None,
            };
            Ok::<_, ServiceError>((goal, baseline))
        };
        let (images, (goal, baseline)) = tokio::try_join!(self.embed_images(q.images), texts)?;
        let similarities: Vec<f32> = images.iter().map(|x| dot(x, &goal)).collect();
        let rewards: Vec<f32> = match baseline {
            Some((b, alpha)) => {
                let gb = GoalBaseline::new(&goal, &b, alpha);
                images.iter().map(|x| gb.reward(x)).collect()
            }
            None => similarities
                .iter()
                .map(|&s| scaled_reward(s, q.low, q.high))
                .collect(),
        };
        // No inf or NaN ever leaves the server: a scale too narrow for f32 is the caller's.
        if let Some(i) = rewards.iter().position(|r| !r.is_finite()) {
            return Err(ServiceError::invalid(format!(
                "low ({}) and high ({}) are too close: the reward of images[{i}] is {} in f32",
                q.low, q.high, rewards[i]
            )));
        }
        Ok(SimilarityResult {
            similarities,
            rewards,
        })
    }

    /// The trajectory reward heads.
    pub fn heads(&self) -> &Heads {
        &self.heads
    }

    /// Rewards of whole trajectories from a reward head (the RoboReward recipe).
    ///
    /// Each trajectory's frames are sampled with [`sample_indices`]; only the sampled frames are
    /// decoded, and those of every trajectory go to the vision batcher together. Instructions are
    /// embedded verbatim (cached). [`features`] builds the head's input, as in training.
    pub async fn score_trajectories(
        &self,
        q: TrajectoryQuery,
    ) -> Result<TrajectoryScores, ServiceError> {
        if q.trajectories.is_empty() {
            return Err(ServiceError::invalid(
                "trajectories is empty: send at least one trajectory",
            ));
        }
        if let Some(n) = q.num_frames.filter(|&n| n > MAX_SAMPLED_FRAMES) {
            return Err(ServiceError::invalid(format!(
                "num_frames is {n}, more than the limit of {MAX_SAMPLED_FRAMES}"
            )));
        }
        let (_, loaded) = self.heads.get(&q.head)?;
        let n = q.num_frames.unwrap_or(loaded.head.meta.num_frames);
        // Which frames each trajectory contributes, in sampled order (repeats included), as
        // positions into one list of distinct frames to embed.
        let mut images = Vec::new();
        let mut names = Vec::new();
        let mut picks: Vec<Vec<usize>> = Vec::with_capacity(q.trajectories.len());
        let mut instructions = Vec::with_capacity(q.trajectories.len());
        for (t, (frames, instruction)) in q.trajectories.into_iter().enumerate() {
            if frames.is_empty() {
                return Err(ServiceError::invalid(format!(
                    "trajectories[{t}].frames is empty: send at least one frame"
                )));
            }
            Self::check_text(&format!("trajectories[{t}].instruction"), &instruction)?;
            let sampled = sample_indices(frames.len(), n);
            let distinct = distinct_indices(frames.len(), n);
            let mut frames: Vec<Option<ImageData>> = frames.into_iter().map(Some).collect();
            let base = images.len();
            for &f in &distinct {
                let image = frames[f].take().expect("distinct indices");
                images.push(image);
                names.push(format!("trajectories[{t}].frames[{f}]"));
            }
            picks.push(
                sampled
                    .iter()
                    .map(|f| base + distinct.binary_search(f).expect("sampled frame"))
                    .collect(),
            );
            instructions.push(instruction);
        }
        if images.len() > self.info.max_images_per_request {
            return Err(ServiceError::invalid(format!(
                "the trajectories' sampled frames number {}, more than the limit of {} images per request; send fewer trajectories per request",
                images.len(),
                self.info.max_images_per_request
            )));
        }
        let (rows, texts) = tokio::try_join!(
            self.decoder
                .embed(&self.vision, images, |i| names[i].clone()),
            self.embed_prompts(&instructions)
        )?;
        Ok(score_with(&loaded, &rows, &picks, &texts))
    }

    /// Jobs waiting in the vision and text queues.
    pub fn queue_depths(&self) -> (usize, usize) {
        (self.vision.queue_depth(), self.text.queue_depth())
    }
}

/// Runs `head` over each trajectory's sampled rows (`picks` index into `rows`) and instruction.
fn score_with(
    head: &LoadedHead,
    rows: &[Vec<f32>],
    picks: &[Vec<usize>],
    instructions: &[Arc<[f32]>],
) -> TrajectoryScores {
    let normalized: Vec<f32> = picks
        .iter()
        .zip(instructions)
        .map(|(pick, text)| {
            let z = features(pick.iter().map(|&i| &rows[i][..]), text)
                .expect("every trajectory has a frame");
            head.head.forward(&z)
        })
        .collect();
    TrajectoryScores {
        rewards: normalized
            .iter()
            .map(|&r| head.head.denormalize(r))
            .collect(),
        normalized,
    }
}
