//! The gRPC layer: proto messages in, engine calls, proto messages out.
//!
//! It knows nothing of ONNX. Each RPC checks its request once ([`crate::api::validate`]), calls the
//! [`Engine`] with the checked value, maps [`ServiceError`] to a status, and logs each request
//! inside a tracing span (counts and latencies are recorded by [`crate::transport::layers`]).

use std::sync::Arc;
use std::time::Instant;

use tonic::{Request, Response, Status};
use tracing::Instrument;

use crate::api::validate;
use crate::engine::Engine;
use crate::error::ServiceError;
use crate::proto::{
    self, EmbedRequest, EmbedResponse, Embedding, HeadInfo, InfoRequest, InfoResponse, PromptInfo,
    ScoreTrajectoryRequest, ScoreTrajectoryResponse, SimilarityRequest, SimilarityResponse,
    TowerInfo,
};
use crate::tenancy::Caller;

/// The `reward.v1.RewardService` implementation over an engine.
#[derive(Clone)]
pub(crate) struct RewardApi {
    engine: Arc<Engine>,
}

impl RewardApi {
    /// Serves `engine`.
    pub(crate) fn new(engine: Arc<Engine>) -> Self {
        Self { engine }
    }
}

/// The caller the request layer resolved; an anonymous one for a request that bypassed it.
fn caller<T>(request: &Request<T>) -> Caller {
    request
        .extensions()
        .get::<Caller>()
        .cloned()
        .unwrap_or_else(Caller::anonymous)
}

fn embedding(values: impl Into<Vec<f32>>) -> Embedding {
    Embedding {
        values: values.into(),
    }
}

/// Runs one RPC body inside a span and logs its outcome (counts and latencies are recorded by
/// [`crate::transport::layers`], which also sees requests that never return from here).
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
        let caller = caller(&request);
        let req = request.into_inner();
        let span = tracing::info_span!("embed", images = req.images.len(), texts = req.texts.len());
        observe("Embed", span, async {
            let request = validate::embed(req, self.engine.bounds())?;
            let (images, texts) = self.engine.embed(&caller, request).await?;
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
        let caller = caller(&request);
        let req = request.into_inner();
        let span = tracing::info_span!(
            "similarity",
            images = req.images.len(),
            templates = req.templates,
            texts = req.texts.len()
        );
        observe("Similarity", span, async {
            let query = validate::similarity(req, self.engine.bounds())?;
            let result = self.engine.similarity(&caller, query).await?;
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
            let tower =
                |c: crate::engine::batcher::BatcherConfig, file: &std::path::Path| TowerInfo {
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
                quantized: info.model.quantized(),
                precision: info.model.precision.to_string(),
                max_images_per_request: info.limits.max_images_per_request as u32,
                max_pixels_per_image: info.limits.max_pixels_per_image,
                model_fingerprint: info.fingerprint.clone(),
                device: info.provider.to_string(),
                device_reason: info.device_reason.clone(),
                fidelity: info.fidelity.lowest(),
                random_weights: info.model.random_weights,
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
                            pooling: loaded.head.pooling.name().to_string(),
                            reward_mean: m.reward_mean,
                            reward_std: m.reward_std,
                            hidden: loaded.head.hidden as u32,
                            sha256: loaded.sha256.clone(),
                            clip_fingerprint: m.clip_fingerprint.clone(),
                        }
                    })
                    .collect(),
                prompts: self
                    .engine
                    .prompts()
                    .list()
                    .into_iter()
                    .map(|(name, path, p)| PromptInfo {
                        name,
                        path: path.display().to_string(),
                        goal: p.goal.clone(),
                        context_vectors: p.context_vectors as u32,
                        references: p.references as u32,
                        sha256: p.sha256.clone(),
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
        let caller = caller(&request);
        let req = request.into_inner();
        let span = tracing::info_span!(
            "score_trajectory",
            trajectories = req.trajectories.len(),
            head = %crate::error::quoted(&req.head)
        );
        observe("ScoreTrajectory", span, async {
            let query = validate::score_trajectory(req)?;
            let scores = self.engine.score_trajectories(&caller, query).await?;
            Ok(ScoreTrajectoryResponse {
                rewards: scores.rewards,
                normalized: scores.normalized,
            })
        })
        .await
    }
}
