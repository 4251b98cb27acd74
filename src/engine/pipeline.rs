//! The transport-free core: model, batchers, cache and the request pipeline.
//!
//! An [`Engine`] is what the gRPC layer calls and what tests call in-process. It validates items
//! before anything is queued, decodes and preprocesses images on tokio's blocking pool, serves
//! repeated prompts from the text cache, sends the rest through the towers' batchers and does the
//! reward math on the rows that come back.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use crate::api::validate::{Bounds, Goal, Scale, ValidEmbed, ValidSimilarity, ValidTrajectories};
use crate::engine::batcher::{BatchModel, Batcher, BatcherConfig};
use crate::engine::decode_pool::DecodePool;
use crate::engine::text_cache::TextCache;
use crate::error::{ServiceError, StartupError};
use crate::input::preprocess::{ImageData, Preprocessor};
use crate::input::templates::Templates;
use crate::input::tokenize::ClipTokenizer;
use crate::limits::{DEFAULT_MAX_BATCH, Limits};
use crate::onnx::clip_model::{SessionOptions, TextTower, VisionTower};
use crate::onnx::device::{Device, DeviceRequest, Machine, Provider};
use crate::onnx::fidelity::{self, Fidelity, Probes};
use crate::onnx::io_binding::IoBindingMode;
use crate::onnx::model_dir::{ModelDir, Precision};
use crate::recipe::head::Pooling;
use crate::recipe::head_registry::{Heads, LoadedHead};
use crate::recipe::prompts::Prompts;
use crate::recipe::similarity::{GoalBaseline, dot, ensemble, scaled_reward};
use crate::recipe::trajectory::FramePlan;
#[cfg(doc)]
use crate::recipe::trajectory::sample_indices;
use crate::tenancy::Caller;

/// Everything needed to load an engine.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The model directory (Hugging Face ONNX layout).
    pub model_dir: PathBuf,
    /// Which twin of the graphs to serve: fp32, `_fp16` or `_quantized` (int8).
    pub precision: Precision,
    /// The ONNX Runtime library, if not found automatically.
    pub ort_lib: Option<PathBuf>,
    /// How each tower's ONNX session runs (threads, spinning).
    pub session: SessionOptions,
    /// Most items in one model run (both towers).
    pub max_batch: usize,
    /// The server's bounds (per request, per pool), from its flags.
    pub limits: Limits,
    /// Most images preprocessed at once.
    pub decode_threads: usize,
    /// Pad every text batch to the full context instead of its longest row.
    pub pad_text_to_context: bool,
    /// Trajectory reward heads to serve, `(name, file)`.
    pub heads: Vec<(String, PathBuf)>,
    /// Learned prompts to serve, `(name, file)`.
    pub prompts: Vec<(String, PathBuf)>,
    /// Most items in one run when the towers turn out to run on a GPU (`None`: as on the CPU).
    pub gpu_max_batch: Option<usize>,
    /// Where the towers run: `auto` picks the device (and OpenVINO's precision, unless
    /// `session.provider_options` names one) at load; a chain is copied into `session.device`.
    pub device: DeviceRequest,
    /// The lowest fidelity (cosine with the fp32 CPU provider's embeddings of the probes) a path
    /// other than the CPU provider may serve at: below it `auto` falls back to the CPU provider
    /// and an explicit device refuses to start (the probes are in `src/onnx/fidelity.rs`).
    pub min_fidelity: f32,
}

impl EngineConfig {
    /// Defaults for serving `model_dir`.
    pub fn new(model_dir: impl Into<PathBuf>) -> Self {
        Self {
            model_dir: model_dir.into(),
            precision: Precision::Fp32,
            ort_lib: None,
            session: SessionOptions::cpu(
                std::thread::available_parallelism().map_or(1, |n| n.get()),
            ),
            max_batch: DEFAULT_MAX_BATCH,
            limits: Limits::default(),
            decode_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            pad_text_to_context: false,
            heads: Vec::new(),
            prompts: Vec::new(),
            gpu_max_batch: None,
            device: DeviceRequest::Chain(Device::default()),
            min_fidelity: DEFAULT_MIN_FIDELITY,
        }
    }
}

/// The default of `--min-fidelity`.
pub const DEFAULT_MIN_FIDELITY: f32 = 0.999;

/// Where the towers run, why, and how faithfully.
#[derive(Debug, Clone)]
pub(crate) struct Placement {
    /// The execution provider in use.
    pub provider: Provider,
    /// Why ([`EngineInfo::device_reason`]).
    pub reason: String,
    /// Against the fp32 CPU provider.
    pub fidelity: Fidelity,
}

impl Placement {
    /// The CPU provider, the reference itself.
    #[cfg(test)]
    pub(crate) fn cpu() -> Self {
        Self {
            provider: Provider::Cpu,
            reason: "--device cpu".into(),
            fidelity: Fidelity::EXACT,
        }
    }
}

/// What the engine reports about itself (the `Info` RPC).
#[derive(Debug, Clone)]
pub(crate) struct EngineInfo {
    /// The model directory in use.
    pub model: ModelDir,
    /// Embedding size measured on the loaded graphs.
    pub embedding_dim: usize,
    /// SHA-256 over the graphs and tokenizer in use.
    pub fingerprint: String,
    /// The execution provider the towers run on.
    pub provider: Provider,
    /// Why the towers run there (auto's rule, or the explicit `--device`, and any fallback).
    pub device_reason: String,
    /// How closely the served path follows the fp32 CPU provider on the probes.
    pub fidelity: Fidelity,
    /// The vision batcher's limits.
    pub vision: BatcherConfig,
    /// The text batcher's limits.
    pub text: BatcherConfig,
    /// The server's bounds.
    pub limits: Limits,
}

/// Similarities and rewards, one per image.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SimilarityResult {
    /// Cosine similarity of each image with the goal embedding.
    pub similarities: Vec<f32>,
    /// Scaled similarity, or the goal-baseline reward when a baseline was given.
    pub rewards: Vec<f32>,
}

/// Trajectory rewards, one per trajectory.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrajectoryScores {
    /// Rewards on the training data's scale.
    pub rewards: Vec<f32>,
    /// The head's z-scored outputs.
    pub normalized: Vec<f32>,
}

/// The loaded model behind its batchers.
pub(crate) struct Engine {
    info: EngineInfo,
    bounds: Bounds,
    decoder: DecodePool,
    tokenizer: Arc<ClipTokenizer>,
    vision: Batcher<Vec<f32>>,
    text: Batcher<Vec<i64>>,
    cache: TextCache,
    heads: Heads,
    prompts: Prompts,
}

impl Engine {
    /// Loads the model directory, starts both towers and checks that they run.
    pub(crate) fn load(config: &EngineConfig) -> Result<Self, StartupError> {
        let model = ModelDir::open(&config.model_dir, config.precision)?;
        let mut config = config.clone();
        let env = match &config.device {
            DeviceRequest::Auto => crate::onnx::runtime::environment_in(
                config.ort_lib.as_deref(),
                &crate::onnx::device::library_venvs(),
            )?,
            DeviceRequest::Chain(_) => {
                crate::onnx::runtime::environment(config.ort_lib.as_deref())?
            }
        };
        let mut device_reason = match &config.device {
            DeviceRequest::Auto => {
                let choice = crate::onnx::device::choose(&Machine::probe());
                config.session.device = choice.device;
                let options = &mut config.session.provider_options;
                options.openvino_precision =
                    options.openvino_precision.or(choice.openvino_precision);
                choice.reason
            }
            DeviceRequest::Chain(device) => {
                config.session.device = device.clone();
                format!("--device {device}")
            }
        };
        let tokenizer = Arc::new(ClipTokenizer::from_file(
            &model.tokenizer,
            model.context_length,
        )?);
        let session = &config.session;
        let mut vision =
            VisionTower::load(&env, &model.vision_onnx, session, model.image.crop_size)?;
        let mut text = TextTower::load(
            &env,
            &model.text_onnx,
            session,
            model.context_length,
            config.pad_text_to_context,
        )?;

        // A first run of each tower proves the graphs work and measures the embedding size.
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
        let provider = vision.provider().clone();
        if *text.provider() != provider {
            tracing::warn!(vision = %provider, text = %text.provider(), "the towers run on different providers");
        }
        // The served path against the fp32 CPU provider: it may fall back to the CPU here, so
        // the GPU batch size and the warm-up follow the decision.
        let (provider, fidelity) = check_fidelity(
            &config,
            &env,
            &model,
            &tokenizer,
            (&mut vision, &mut text, provider),
            &mut device_reason,
        )?;
        if let Some(batch) = config.gpu_max_batch.filter(|_| provider.is_gpu()) {
            config.max_batch = batch;
        }
        if provider != Provider::Cpu {
            warm_up(&mut vision, config.max_batch, &model.vision_onnx)?;
        }
        crate::metrics::fidelity(&fidelity);
        // "off", or where the bound buffers live ("page-locked" on CUDA and TensorRT).
        let io_binding = vision
            .io_binding()
            .map_or_else(|| "off".to_string(), |memory| memory.to_string());
        // OpenVINO's inference precision, when one was asked for (a field left out otherwise).
        let inference = match provider {
            Provider::OpenVino { .. } => config.session.provider_options.openvino_precision,
            _ => None,
        };
        tracing::info!(
            device = %provider,
            precision = %model.precision,
            inference = inference.map(tracing::field::display),
            %io_binding,
            reason = %device_reason,
            "execution provider"
        );
        if model.random_weights {
            tracing::warn!(
                model = %model.root.display(),
                "this model has random weights (config.json random_weights): its similarities and rewards mean nothing; serve models/snake-clip or a real CLIP (README, \"Serving real CLIP ViT-B/32\")"
            );
        }
        let fingerprint = model.fingerprint()?;
        let heads = Heads::load(&config.heads, &fingerprint, image_dim)?;
        let prompts = Prompts::load(&config.prompts, &fingerprint, image_dim)?;
        Self::assemble(
            &config,
            model,
            (
                fingerprint,
                Placement {
                    provider,
                    reason: device_reason,
                    fidelity,
                },
            ),
            image_dim,
            tokenizer,
            (vision, text),
            (heads, prompts),
        )
    }

    /// An engine over any two tower models: what [`Engine::load`] does once the ONNX sessions
    /// run, and what unit tests do with fake towers (no ONNX Runtime needed).
    pub(crate) fn assemble<V, T>(
        config: &EngineConfig,
        model: ModelDir,
        (fingerprint, placement): (String, Placement),
        embedding_dim: usize,
        tokenizer: Arc<ClipTokenizer>,
        (vision, text): (V, T),
        (heads, prompts): (Heads, Prompts),
    ) -> Result<Self, StartupError>
    where
        V: BatchModel<Input = Vec<f32>>,
        T: BatchModel<Input = Vec<i64>>,
    {
        let spawn_failed =
            |e: std::io::Error| StartupError::Serve(format!("cannot start batcher thread: {e}"));
        let preprocessor =
            Preprocessor::new(model.image.clone(), config.limits.max_pixels_per_image);
        let batcher = BatcherConfig::new(&config.limits, config.max_batch);
        let info = EngineInfo {
            model,
            embedding_dim,
            fingerprint,
            provider: placement.provider,
            device_reason: placement.reason,
            fidelity: placement.fidelity,
            vision: batcher,
            text: batcher,
            limits: config.limits,
        };
        Ok(Self {
            vision: Batcher::spawn("vision", vision, batcher).map_err(spawn_failed)?,
            text: Batcher::spawn("text", text, batcher).map_err(spawn_failed)?,
            bounds: Bounds {
                limits: info.limits,
                embedding_dim: info.embedding_dim,
            },
            info,
            decoder: DecodePool::new(
                preprocessor,
                config.limits.max_decode_bytes,
                config.decode_threads,
                config.limits.inline_preprocess_bytes,
            ),
            tokenizer,
            cache: TextCache::new(
                config.limits.text_cache_size,
                config.limits.text_cache_bytes,
            ),
            heads,
            prompts,
        })
    }

    /// What the engine runs and its limits.
    pub(crate) fn info(&self) -> &EngineInfo {
        &self.info
    }

    /// The per-request limits requests are validated against ([`crate::api::validate`]).
    pub(crate) fn bounds(&self) -> &Bounds {
        &self.bounds
    }

    /// Normalised embeddings of a checked Embed request's images and texts, in order.
    pub(crate) async fn embed(
        &self,
        caller: &Caller,
        request: ValidEmbed,
    ) -> Result<(Vec<Vec<f32>>, Vec<Arc<[f32]>>), ServiceError> {
        self.take_quota(caller, request.images.len())?;
        let (images, texts) = tokio::try_join!(
            self.embed_images(caller, request.images),
            self.embed_prompts(caller, &request.texts)
        )?;
        crate::metrics::tenant_items(caller.tenant.label(), images.len(), texts.len());
        Ok((images, texts))
    }

    /// Takes `images` from the tenant's images-per-second quota, or refuses with when to retry.
    fn take_quota(&self, caller: &Caller, images: usize) -> Result<(), ServiceError> {
        caller
            .tenant
            .take_images(images)
            .map_err(|refusal| ServiceError::QuotaExceeded {
                tenant: caller.tenant.name().to_string(),
                quota: "images-per-second",
                limit: u64::from(refusal.limit),
                retry_after: refusal.retry_after,
            })
    }

    /// Normalised embeddings of `images` (checked by [`crate::api::validate`]), in order.
    async fn embed_images(
        &self,
        caller: &Caller,
        images: Vec<ImageData>,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        self.decoder
            .embed(&self.vision, caller, images, |i| format!("images[{i}]"))
            .await
    }

    /// Normalised embeddings of `prompts` used verbatim, in order; cached prompts skip the model.
    ///
    /// Each distinct missing prompt is tokenized (on the blocking pool, after its text-queue
    /// slot is reserved) and run once.
    async fn embed_prompts(
        &self,
        caller: &Caller,
        prompts: &[String],
    ) -> Result<Vec<Arc<[f32]>>, ServiceError> {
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
            let mut reservation = self.text.reserve(caller, missing.len())?;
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

    /// The embeddings of `texts` under `templates`: one prompt each, or the normalised mean of
    /// several. Texts go to the text tower in groups whose prompts fit its queue, so many
    /// distinct goals under the 80 templates still fit; repeated prompts are embedded once.
    async fn text_embeddings(
        &self,
        caller: &Caller,
        texts: &[&str],
        templates: &Templates,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        let per_text = templates.prompts("").len();
        // What one tenant may hold of the queue while others use it (the fair reserve aside).
        let text = &self.info.text;
        let usable = (text.queue_size as f64 * (1.0 - text.fair_reserve)).floor() as usize;
        let group = (usable.max(1) / per_text.max(1)).max(1);
        let mut out = Vec::with_capacity(texts.len());
        for chunk in texts.chunks(group) {
            let prompts: Vec<String> = chunk.iter().flat_map(|t| templates.prompts(t)).collect();
            let rows = self.embed_prompts(caller, &prompts).await?;
            out.extend(rows.chunks(per_text).map(|rows| {
                ensemble(rows.iter().map(|r| &r[..])).expect("templates give at least one prompt")
            }));
        }
        Ok(out)
    }

    /// Cosine similarities and rewards of each image against its goal.
    pub(crate) async fn similarity(
        &self,
        caller: &Caller,
        q: ValidSimilarity,
    ) -> Result<SimilarityResult, ServiceError> {
        self.take_quota(caller, q.images.len())?;
        let ValidSimilarity {
            images,
            goal,
            templates,
            scale,
            baseline,
            ..
        } = q;
        // Goal texts to embed (each distinct one once), or a goal vector given whole; image i
        // reads goal goal_of[i].
        let n = images.len();
        let mut goal_texts: Vec<&str> = Vec::new();
        let mut given: Option<Vec<f32>> = None;
        let goal_of: Vec<usize> = match &goal {
            Goal::Shared(text) => {
                goal_texts.push(text);
                vec![0; n]
            }
            Goal::PerImage(texts) => {
                let mut position: HashMap<&str, usize> = HashMap::new();
                texts
                    .iter()
                    .map(|t| {
                        *position.entry(t).or_insert_with(|| {
                            goal_texts.push(t);
                            goal_texts.len() - 1
                        })
                    })
                    .collect()
            }
            Goal::Prompt(name) => {
                given = Some(self.prompts.get(name)?.1.embedding.clone());
                vec![0; n]
            }
            Goal::Embedding(vector) => {
                given = Some(vector.clone());
                vec![0; n]
            }
        };
        let texts = async {
            let mut texts = goal_texts.clone();
            texts.extend(baseline.as_ref().map(|b| b.text.as_str()));
            let mut rows = if texts.is_empty() {
                Vec::new()
            } else {
                self.text_embeddings(caller, &texts, &templates).await?
            };
            let baseline = baseline
                .as_ref()
                .map(|b| (rows.pop().expect("baseline row"), b.alpha));
            Ok::<_, ServiceError>((rows, baseline))
        };
        let (images, (rows, baseline)) =
            tokio::try_join!(self.embed_images(caller, images), texts)?;
        crate::metrics::tenant_items(caller.tenant.label(), images.len(), rows.len());
        let goals = match given {
            Some(vector) => vec![vector],
            None => rows,
        };
        let similarities: Vec<f32> = images
            .iter()
            .zip(&goal_of)
            .map(|(x, &g)| dot(x, &goals[g]))
            .collect();
        let Scale { low, high } = scale;
        let rewards: Vec<f32> = match baseline {
            Some((b, alpha)) => {
                let per_goal: Vec<GoalBaseline> = goals
                    .iter()
                    .map(|g| GoalBaseline::new(g, &b, alpha))
                    .collect();
                images
                    .iter()
                    .zip(&goal_of)
                    .map(|(x, &g)| per_goal[g].reward(x))
                    .collect()
            }
            None => similarities
                .iter()
                .map(|&s| scaled_reward(s, low, high))
                .collect(),
        };
        // No inf or NaN ever leaves the server: a scale too narrow for f32 is the caller's.
        if let Some(i) = rewards.iter().position(|r| !r.is_finite()) {
            return Err(ServiceError::invalid(format!(
                "low ({low}) and high ({high}) are too close: the reward of images[{i}] is {} in f32",
                rewards[i]
            )));
        }
        Ok(SimilarityResult {
            similarities,
            rewards,
        })
    }

    /// The trajectory reward heads.
    pub(crate) fn heads(&self) -> &Heads {
        &self.heads
    }

    /// The learned prompts.
    pub(crate) fn prompts(&self) -> &Prompts {
        &self.prompts
    }

    /// Rewards of whole trajectories from a reward head (the RoboReward recipe).
    ///
    /// Each trajectory's frames are sampled with [`sample_indices`] (the [`FramePlan`]); only
    /// the sampled frames are decoded, and those of every trajectory go to the vision batcher
    /// together. Instructions are embedded verbatim (cached). The head's own `score` pools the
    /// frames as it was trained to (mean or attention) and runs its MLP, as in training.
    pub(crate) async fn score_trajectories(
        &self,
        caller: &Caller,
        q: ValidTrajectories,
    ) -> Result<TrajectoryScores, ServiceError> {
        let (_, loaded) = self.heads.get(&q.head)?;
        let n = q.frames.resolve(loaded.head.meta.num_frames);
        let plan = FramePlan::new(q.trajectories.iter().map(|t| t.frames.len()), n);
        if plan.frames.len() > self.info.limits.max_images_per_request {
            return Err(ServiceError::invalid(format!(
                "the trajectories' sampled frames number {}, more than the limit of {} images per request; send fewer trajectories per request",
                plan.frames.len(),
                self.info.limits.max_images_per_request
            )));
        }
        self.take_quota(caller, plan.frames.len())?;
        let mut instructions = Vec::with_capacity(q.trajectories.len());
        let mut frames: Vec<Vec<Option<ImageData>>> = Vec::with_capacity(q.trajectories.len());
        for t in q.trajectories {
            instructions.push(t.instruction);
            frames.push(t.frames.into_iter().map(Some).collect());
        }
        let images: Vec<ImageData> = plan
            .frames
            .iter()
            .map(|&(t, f)| frames[t][f].take().expect("each frame planned once"))
            .collect();
        let (rows, texts) = tokio::try_join!(
            self.decoder.embed(&self.vision, caller, images, |i| {
                let (t, f) = plan.frames[i];
                format!("trajectories[{t}].frames[{f}]")
            }),
            self.embed_prompts(caller, &instructions)
        )?;
        crate::metrics::tenant_items(caller.tenant.label(), rows.len(), texts.len());
        if matches!(loaded.head.pooling, Pooling::Attention(_)) {
            // A transformer pass per trajectory (up to a millisecond each, times the request's
            // trajectories): on the blocking pool, never on the async runtime's threads.
            let picks = plan.picks;
            return tokio::task::spawn_blocking(move || score_with(&loaded, &rows, &picks, &texts))
                .await
                .map_err(|e| ServiceError::Unavailable(format!("scoring stopped: {e}")));
        }
        Ok(score_with(&loaded, &rows, &plan.picks, &texts))
    }
}

/// Compares the towers on `provider` with the fp32 CPU provider's on the probes
/// ([`crate::onnx::fidelity`]); returns the provider served and its fidelity. Below
/// `--min-fidelity`, `auto` swaps in the CPU sessions (noting why in `reason`) and an explicit
/// device is refused. The CPU provider is the reference itself and is not checked.
fn check_fidelity(
    config: &EngineConfig,
    env: &ort::environment::Environment,
    model: &ModelDir,
    tokenizer: &ClipTokenizer,
    (vision, text, provider): (&mut VisionTower, &mut TextTower, Provider),
    reason: &mut String,
) -> Result<(Provider, Fidelity), StartupError> {
    if provider == Provider::Cpu {
        return Ok((provider, Fidelity::EXACT));
    }
    let reference = SessionOptions {
        device: Device::default(),
        provider_options: Default::default(),
        io_binding: IoBindingMode::Off,
        ..config.session.clone()
    };
    let mut reference_vision =
        VisionTower::load(env, &model.vision_onnx, &reference, model.image.crop_size)?;
    let mut reference_text = TextTower::load(
        env,
        &model.text_onnx,
        &reference,
        model.context_length,
        config.pad_text_to_context,
    )?;
    let probes = Probes::new(&model.image, tokenizer)
        .map_err(|e| StartupError::malformed(&model.vision_onnx, e))?;
    let fidelity = fidelity::measure(
        &probes,
        (&mut *vision, &mut *text),
        (&mut reference_vision, &mut reference_text),
    )
    .map_err(|e| {
        StartupError::malformed(&model.vision_onnx, format!("fidelity probe failed: {e}"))
    })?;
    let min = config.min_fidelity;
    tracing::info!(device = %provider, %fidelity, min_fidelity = %min, "fidelity against the fp32 CPU provider");
    if fidelity.lowest() >= min {
        return Ok((provider, fidelity));
    }
    if config.device != DeviceRequest::Auto {
        return Err(StartupError::Runtime(format!(
            "--device {provider} is not faithful to the fp32 CPU provider on this model: fidelity {fidelity} is below --min-fidelity {min} (lower --min-fidelity, pick another --device or --openvino-precision, or use --device auto, which falls back)"
        )));
    }
    tracing::warn!(device = %provider, %fidelity, min_fidelity = %min,
        "the chosen path is not faithful enough; falling back to the CPU provider in fp32");
    *reason = format!("{reason}; fell back to cpu: fidelity {fidelity} below --min-fidelity {min}");
    *vision = reference_vision;
    *text = reference_text;
    Ok((Provider::Cpu, Fidelity::EXACT))
}

/// Runs the vision tower once at every batch size a batch can take (powers of two up to
/// `max_batch`, and `max_batch`), so the first requests on a GPU do not pay for kernel selection
/// or a TensorRT engine build.
fn warm_up(
    vision: &mut VisionTower,
    max_batch: usize,
    path: &std::path::Path,
) -> Result<(), StartupError> {
    let started = std::time::Instant::now();
    let mut sizes: Vec<usize> = std::iter::successors(Some(1usize), |n| n.checked_mul(2))
        .take_while(|&n| n < max_batch)
        .collect();
    sizes.push(max_batch.max(1));
    let tensor = vec![0.0f32; vision.input_len()];
    for &n in &sizes {
        vision.run(&vec![tensor.clone(); n]).map_err(|e| {
            StartupError::malformed(path, format!("warm-up at batch {n} failed: {e}"))
        })?;
    }
    tracing::info!(batches = ?sizes, elapsed_ms = started.elapsed().as_millis() as u64, "vision tower warmed up");
    Ok(())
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
            let frames: Vec<&[f32]> = pick.iter().map(|&i| &rows[i][..]).collect();
            head.head
                .score(&frames, text)
                .expect("every trajectory has a frame")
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

#[cfg(test)]
mod tests {
    //! The engine driven by fake towers: its bookkeeping (goals per image, sampled frames, the
    //! order rows come back in) checked without ONNX Runtime, on tiny-clip's real files.
    use std::sync::Mutex;

    use super::*;
    use crate::api::validate;
    use crate::proto::{self, EmbedRequest, ScoreTrajectoryRequest, SimilarityRequest};
    use crate::recipe::trajectory::features;

    const DIM: usize = 32;

    /// A vision tower whose row is the means of 32 slices of the image tensor.
    struct MeanVision;

    impl BatchModel for MeanVision {
        type Input = Vec<f32>;
        fn run(&mut self, inputs: &[Vec<f32>]) -> Result<Vec<Vec<f32>>, String> {
            Ok(inputs
                .iter()
                .map(|x| {
                    x.chunks(x.len().div_ceil(DIM))
                        .map(|c| c.iter().sum::<f32>() / c.len() as f32 + 0.1)
                        .collect()
                })
                .collect())
        }
    }

    /// A text tower whose row hashes the tokens; records each batch's size.
    struct HashText(Arc<Mutex<Vec<usize>>>);

    impl BatchModel for HashText {
        type Input = Vec<i64>;
        fn run(&mut self, inputs: &[Vec<i64>]) -> Result<Vec<Vec<f32>>, String> {
            self.0.lock().unwrap().push(inputs.len());
            Ok(inputs
                .iter()
                .map(|ids| {
                    (0..DIM as i64)
                        .map(|k| ids.iter().map(|t| (t * (k + 3)) % 101).sum::<i64>() as f32 - 50.0)
                        .collect()
                })
                .collect())
        }
    }

    fn engine(text_queue: usize) -> (Engine, Arc<Mutex<Vec<usize>>>) {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/tiny-clip");
        let mut config = EngineConfig::new(&root);
        config.limits.queue_size = text_queue;
        let model = ModelDir::open(&root, Precision::Fp32).unwrap();
        let fingerprint = model.fingerprint().unwrap();
        let head = root.join("heads/synth/head.safetensors");
        let heads = Heads::load(&[("synth".into(), head)], &fingerprint, DIM).unwrap();
        let tokenizer = ClipTokenizer::from_file(&model.tokenizer, model.context_length).unwrap();
        let batches = Arc::new(Mutex::new(Vec::new()));
        let engine = Engine::assemble(
            &config,
            model,
            (fingerprint, Placement::cpu()),
            DIM,
            Arc::new(tokenizer),
            (MeanVision, HashText(batches.clone())),
            (heads, Prompts::load(&[], "", DIM).unwrap()),
        )
        .unwrap();
        (engine, batches)
    }

    fn frame(seed: u8) -> proto::Image {
        proto::Image {
            data: Some(proto::image::Data::Raw(proto::RawImage {
                width: 8,
                height: 6,
                rgb: (0..8 * 6 * 3)
                    .map(|i| (i as u8).wrapping_mul(seed))
                    .collect(),
            })),
        }
    }

    async fn similarities(engine: &Engine, request: SimilarityRequest) -> Vec<f32> {
        let q = validate::similarity(request, engine.bounds()).unwrap();
        engine
            .similarity(&Caller::anonymous(), q)
            .await
            .unwrap()
            .similarities
    }

    #[tokio::test]
    async fn per_image_goals_score_as_one_request_per_goal_would() {
        let (engine, _) = engine(1024);
        let goals = ["a red snake", "a blue octopus", "a red snake"];
        let images: Vec<_> = (1..=3).map(frame).collect();
        let together = similarities(
            &engine,
            SimilarityRequest {
                images: images.clone(),
                texts: goals.map(String::from).to_vec(),
                ..Default::default()
            },
        )
        .await;
        for (i, goal) in goals.iter().enumerate() {
            let alone = similarities(
                &engine,
                SimilarityRequest {
                    images: vec![images[i].clone()],
                    text: goal.to_string(),
                    ..Default::default()
                },
            )
            .await;
            assert_eq!(together[i], alone[0], "image {i}");
        }
        assert_ne!(together[0], together[1]);
    }

    #[tokio::test]
    async fn many_ensembled_goals_go_in_groups_that_fit_the_text_queue() {
        // 160 slots, a quarter kept as the fair reserve, hold one goal's 80 prompts at a time.
        let (engine, batches) = engine(160);
        let goals: Vec<String> = (0..5).map(|i| format!("goal number {i}")).collect();
        let request = SimilarityRequest {
            images: (1..=5).map(frame).collect(),
            texts: goals.clone(),
            templates: proto::TemplateSet::Imagenet80 as i32,
            ..Default::default()
        };
        let together = similarities(&engine, request).await;
        let ran: usize = batches.lock().unwrap().iter().sum();
        assert_eq!(ran, 5 * 80, "every prompt once");
        assert!(batches.lock().unwrap().iter().all(|&b| b <= 160));
        // The same as one goal per request (now all cached).
        for (i, goal) in goals.iter().enumerate() {
            let alone = similarities(
                &engine,
                SimilarityRequest {
                    images: vec![frame(i as u8 + 1)],
                    text: goal.clone(),
                    templates: proto::TemplateSet::Imagenet80 as i32,
                    ..Default::default()
                },
            )
            .await;
            assert!((together[i] - alone[0]).abs() < 1e-6, "goal {i}");
        }
        assert_eq!(batches.lock().unwrap().iter().sum::<usize>(), 5 * 80);
    }

    #[tokio::test]
    async fn trajectory_scores_read_each_trajectorys_sampled_frames() {
        let (engine, _) = engine(1024);
        // Lengths 3 (frames repeat at N = 8) and 12 (frames skipped).
        let lengths = [3usize, 12];
        let trajectories: Vec<proto::Trajectory> = lengths
            .iter()
            .enumerate()
            .map(|(t, &n)| proto::Trajectory {
                frames: (0..n).map(|f| frame((t * 20 + f + 1) as u8)).collect(),
                instruction: format!("task {t}"),
            })
            .collect();
        let q = validate::score_trajectory(ScoreTrajectoryRequest {
            trajectories: trajectories.clone(),
            head: String::new(),
            num_frames: None,
        })
        .unwrap();
        let scores = engine
            .score_trajectories(&Caller::anonymous(), q)
            .await
            .unwrap();

        // By hand: embed every frame and the instruction, sample, pool, run the head.
        let (_, loaded) = engine.heads().get("synth").unwrap();
        for (t, traj) in trajectories.into_iter().enumerate() {
            let v = validate::embed(
                EmbedRequest {
                    images: traj.frames,
                    texts: vec![traj.instruction],
                },
                engine.bounds(),
            )
            .unwrap();
            let (rows, text) = engine.embed(&Caller::anonymous(), v).await.unwrap();
            let sampled = crate::recipe::trajectory::sample_indices(lengths[t], 8);
            let z = features(sampled.iter().map(|&f| &rows[f][..]), &text[0]).unwrap();
            let expected = loaded.head.forward(&z);
            assert!(
                (scores.normalized[t] - expected).abs() < 1e-5,
                "trajectory {t}"
            );
            assert_eq!(
                scores.rewards[t],
                loaded.head.denormalize(scores.normalized[t])
            );
        }
    }
}
