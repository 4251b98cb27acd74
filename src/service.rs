//! The gRPC layer: proto messages in, engine calls, proto messages out.
//!
//! It knows nothing of ONNX. It converts and validates fields, calls the [`Engine`], maps
//! [`ServiceError`] to a status, and logs each request inside a tracing span (counts and
//! latencies are recorded by [`crate::requests`]).

use std::sync::Arc;
use std::time::Instant;

use tonic::{Request, Response, Status};
use tracing::Instrument;

use crate::engine::{Engine, SimilarityQuery, TrajectoryQuery};
use crate::error::ServiceError;
use crate::preprocess::ImageData;
use crate::proto::{
    self, EmbedRequest, EmbedResponse, Embedding, HeadInfo, InfoRequest, InfoResponse,
    ScoreTrajectoryRequest, ScoreTrajectoryResponse, SimilarityRequest, SimilarityResponse,
    TemplateSet, TowerInfo, image::Data,
};
use crate::similarity::{DEFAULT_HIGH, DEFAULT_LOW};
use crate::templates::Templates;

/// The `reward.v1.RewardService` implementation over an engine.
#[derive(Clone)]
pub struct RewardApi {
    engine: Arc<Engine>,
}

impl RewardApi {
    /// Serves `engine`.
    pub fn new(engine: Arc<Engine>) -> Self {
        Self { engine }
    }
}

/// Converts proto images, naming the first one that carries no data.
pub fn images_from_proto(images: Vec<proto::Image>) -> Result<Vec<ImageData>, ServiceError> {
    images_named(images, "images")
}

/// Converts proto images of the list called `field` in error messages.
fn images_named(images: Vec<proto::Image>, field: &str) -> Result<Vec<ImageData>, ServiceError> {
    images
        .into_iter()
        .enumerate()
        .map(|(i, image)| match image.data {
            Some(Data::Encoded(bytes)) => Ok(ImageData::Encoded(bytes)),
            Some(Data::Raw(raw)) => Ok(ImageData::Raw {
                width: raw.width,
                height: raw.height,
                rgb: raw.rgb,
            }),
            None => Err(ServiceError::invalid(format!(
                "{field}[{i}] has no data: set `encoded` (PNG/JPEG bytes) or `raw` (RGB pixels)"
            ))),
        })
        .collect()
}

fn templates_from_proto(set: i32, custom: Vec<String>) -> Result<Templates, ServiceError> {
    let set = TemplateSet::try_from(set)
        .map_err(|_| ServiceError::invalid(format!("templates has unknown value {set}")))?;
    if set != TemplateSet::Custom && !custom.is_empty() {
        return Err(ServiceError::invalid(
            "custom_templates is set but templates is not TEMPLATE_SET_CUSTOM",
        ));
    }
    Ok(match set {
        TemplateSet::None => Templates::None,
        TemplateSet::Photo => Templates::Photo,
        TemplateSet::Imagenet80 => Templates::ImageNet80,
        TemplateSet::Custom => Templates::custom(custom)?,
    })
}

fn embedding(values: impl Into<Vec<f32>>) -> Embedding {
    Embedding {
        values: values.into(),
    }
}

/// Runs one RPC body inside a span and logs its outcome (counts and latencies are recorded by
/// [`crate::requests`], which also sees requests that never return from here).
async fn observe<T>(
    rpc: &'static str,
    span: tracing::Span,
    body: impl Future<Output = Result<T, ServiceError>>,
) -> Result<Response<T>, Status> {
    let started = Instant::now();
    let result = body.instrument(span.clone()).await;
    let elapsed = started.elapsed();
    span.in_scope(|| match &result {
        Ok(_) => tracing::debug!(elapsed_ms = elapsed.as_secs_f64() * 1e3, "ok"),
        Err(e) => {
            tracing::info!(rpc, elapsed_ms = elapsed.as_secs_f64() * 1e3, error = %e, "failed")
        }
    });
    result.map(Response::new).map_err(Status::from)
}

#[tonic::async_trait]
impl proto::reward_service_server::RewardService for RewardApi {
    async fn embed(
        &self,
        request: Request<EmbedRequest>,
    ) -> Result<Response<EmbedResponse>, Status> {
        let req = request.into_inner();
        let span = tracing::info_span!("embed", images = req.images.len(), texts = req.texts.len());
        observe("Embed", span, async {
            if req.images.is_empty() && req.texts.is_empty() {
                return Err(ServiceError::invalid(
                    "request is empty: send images, texts or both",
                ));
            }
            self.engine.check_texts(&req.texts)?;
            self.engine
                .check_image_count("images", req.images.len(), true)?;
            let images = images_from_proto(req.images)?;
            let (images, texts) = tokio::try_join!(
                self.engine.embed_images(images),
                self.engine.embed_prompts(&req.texts)
            )?;
            Ok(EmbedResponse {
                images: images.into_iter().map(embedding).collect(),
                texts: texts.iter().map(|t| embedding(t.to_vec())).collect(),
            })
        })
        .await
    }

    async fn similarity(
        &self,
        request: Request<SimilarityRequest>,
    ) -> Result<Response<SimilarityResponse>, Status> {
        let req = request.into_inner();
        let span = tracing::info_span!(
            "similarity",
            images = req.images.len(),
            templates = req.templates
        );
        observe("Similarity", span, async {
            let templates = templates_from_proto(req.templates, req.custom_templates)?;
            let baseline = (!req.baseline.is_empty()).then_some((req.baseline, req.alpha));
            if baseline.is_none() && req.alpha != 0.0 {
                return Err(ServiceError::invalid("alpha is set but baseline is empty"));
            }
            let query = SimilarityQuery {
                images: images_from_proto(req.images)?,
                text: req.text,
                templates,
                low: req.low.unwrap_or(DEFAULT_LOW),
                high: req.high.unwrap_or(DEFAULT_HIGH),
                baseline,
            };
            let result = self.engine.similarity(query).await?;
            Ok(SimilarityResponse {
                similarities: result.similarities,
                rewards: result.rewards,
            })
        })
        .await
    }

    async fn info(&self, _request: Request<InfoRequest>) -> Result<Response<InfoResponse>, Status> {
        observe("Info", tracing::info_span!("info"), async {
            let info = self.engine.info();
            let tower = |c: crate::batcher::BatcherConfig, file: &std::path::Path| TowerInfo {
                max_batch: c.max_batch as u32,
                max_delay_us: c.max_delay.as_micros() as u64,
                queue_size: c.queue_size as u32,
                onnx_file: file.display().to_string(),
            };
            Ok(InfoResponse {
                model_path: info.model.root.display().to_string(),
                embedding_dim: info.embedding_dim as u32,
                image_size: info.model.image.crop_size,
                context_length: info.model.context_length as u32,
                vision: Some(tower(info.vision, &info.model.vision_onnx)),
                text: Some(tower(info.text, &info.model.text_onnx)),
                server_version: env!("CARGO_PKG_VERSION").to_string(),
                quantized: info.model.quantized,
                max_images_per_request: info.max_images_per_request as u32,
                max_pixels_per_image: info.max_pixels_per_image,
                model_fingerprint: info.fingerprint.clone(),
                heads: self
                    .engine
                    .heads()
                    .list()
                    .into_iter()
                    .map(|(name, path, loaded)| {
                        let m = &loaded.head.meta;
                        HeadInfo {
                            name,
                            path: path.display().to_string(),
                            num_frames: m.num_frames as u32,
                            pooling: m.pooling.clone(),
                            reward_mean: m.reward_mean,
                            reward_std: m.reward_std,
                            hidden: loaded.head.hidden as u32,
                            sha256: loaded.sha256.clone(),
                            clip_fingerprint: m.clip_fingerprint.clone(),
                        }
                    })
                    .collect(),
            })
        })
        .await
    }

    async fn score_trajectory(
        &self,
        request: Request<ScoreTrajectoryRequest>,
    ) -> Result<Response<ScoreTrajectoryResponse>, Status> {
        let req = request.into_inner();
        let span = tracing::info_span!(
            "score_trajectory",
            trajectories = req.trajectories.len(),
            head = %crate::error::quoted(&req.head)
        );
        observe("ScoreTrajectory", span, async {
            let trajectories = req
                .trajectories
                .into_iter()
                .enumerate()
                .map(|(t, traj)| {
                    let frames = images_named(traj.frames, &format!("trajectories[{t}].frames"))?;
                    Ok((frames, traj.instruction))
                })
                .collect::<Result<Vec<_>, ServiceError>>()?;
            let query = TrajectoryQuery {
                trajectories,
                head: req.head,
                num_frames: (req.num_frames > 0).then_some(req.num_frames as usize),
            };
            let scores = self.engine.score_trajectories(query).await?;
            Ok(ScoreTrajectoryResponse {
                rewards: scores.rewards,
                normalized: scores.normalized,
            })
        })
        .await
    }
}
