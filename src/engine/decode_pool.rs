//! Image preprocessing under a server-wide memory budget, off the async runtime.
//!
//! Decoding is where a small request turns into a lot of memory: 64 black 4096 x 4096 PNGs are
//! 3.5 MB on the wire and 3 GB once decoded. So every image's working memory is read from its
//! header first ([`Preprocessor::inspect`]), and an image may only be decoded while it holds that
//! many bytes of one shared budget (`--max-decode-bytes`). An image that could never fit is
//! refused with INVALID_ARGUMENT; others wait their turn, holding no pixels while they wait.
//! At most `--decode-threads` images are preprocessed at once, on tokio's blocking pool; a free
//! worker goes to the waiting tenant next in weighted fair order ([`FairSemaphore`]), so a greedy
//! tenant's backlog cannot hold every worker when preprocessing is the bottleneck.
//!
//! Admission comes before work: the request's vision queue slots are reserved before any image is
//! decoded, so an overloaded server refuses at the cost of reading headers. The finished tensors
//! of a request are queued together, so they share batches.

use std::sync::Arc;
use std::time::Instant;

use futures_util::future::try_join_all;
use tokio::sync::Semaphore;

use crate::engine::batcher::Batcher;
use crate::engine::fair_semaphore::FairSemaphore;
use crate::error::ServiceError;
use crate::input::preprocess::{ImageData, PreprocessError, Preprocessor};
use crate::tenancy::Caller;

/// Budget accounting unit: permits are KiB, so the budget can exceed `u32` bytes.
const UNIT: u64 = 1024;

/// The bounded decode pool in front of the vision batcher.
#[derive(Clone)]
pub(crate) struct DecodePool {
    preprocessor: Preprocessor,
    budget: Arc<Semaphore>,
    budget_bytes: u64,
    workers: Arc<FairSemaphore>,
}

impl DecodePool {
    /// A pool that holds at most `budget_bytes` of preprocessing memory and runs at most
    /// `workers` images at once.
    pub(crate) fn new(preprocessor: Preprocessor, budget_bytes: u64, workers: usize) -> Self {
        let units = (budget_bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64) as usize;
        Self {
            preprocessor,
            budget: Arc::new(Semaphore::new(units)),
            budget_bytes,
            workers: FairSemaphore::new(workers),
        }
    }

    /// Reads every image's header off the runtime and checks that each could fit the budget.
    /// Returns each image with its working memory in budget units.
    async fn inspect_all(
        &self,
        images: Vec<ImageData>,
        name: &(impl Fn(usize) -> String + Sync),
    ) -> Result<Vec<(ImageData, u32)>, ServiceError> {
        let pre = self.preprocessor.clone();
        let inspected = tokio::task::spawn_blocking(move || {
            images
                .into_iter()
                .enumerate()
                .map(|(i, image)| {
                    pre.inspect(&image)
                        .map(|h| (image, h.working_bytes))
                        .map_err(|e| (i, e))
                })
                .collect::<Result<Vec<_>, (usize, PreprocessError)>>()
        })
        .await
        .map_err(|e| ServiceError::Unavailable(format!("preprocessing stopped: {e}")))?
        .map_err(|(i, e)| {
            ServiceError::invalid_field("INVALID_IMAGE", Some(name(i)), format!("{}: {e}", name(i)))
        })?;
        inspected
            .into_iter()
            .enumerate()
            .map(|(i, (image, bytes))| {
                if bytes > self.budget_bytes {
                    return Err(ServiceError::invalid(format!(
                        "{}: preprocessing it takes {bytes} bytes, more than the server's whole decode budget of {} bytes (--max-decode-bytes); send a smaller image",
                        name(i),
                        self.budget_bytes
                    )));
                }
                Ok((image, bytes.div_ceil(UNIT).max(1) as u32))
            })
            .collect()
    }

    /// Preprocesses `images` under the budget and embeds them through `vision`, in order;
    /// `name(i)` names item `i` in errors.
    pub(crate) async fn embed(
        &self,
        vision: &Batcher<Vec<f32>>,
        caller: &Caller,
        images: Vec<ImageData>,
        name: impl Fn(usize) -> String + Sync,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let items = self.inspect_all(images, &name).await?;
        let mut reservation = vision.reserve(caller, items.len())?;
        let name = &name;
        let (tenant, weight) = (caller.tenant.key(), caller.tenant.weight());
        let jobs = items
            .into_iter()
            .enumerate()
            .map(|(i, (image, units))| async move {
                let closed = |_| ServiceError::Unavailable("the server is stopping".into());
                let memory = self
                    .budget
                    .clone()
                    .acquire_many_owned(units)
                    .await
                    .map_err(closed)?;
                let worker = self.workers.acquire(tenant, weight).await;
                let pre = self.preprocessor.clone();
                // The permits travel with the work, so memory stays counted until it is freed even
                // if the caller goes away meanwhile.
                tokio::task::spawn_blocking(move || {
                    let _held = (memory, worker);
                    let started = Instant::now();
                    let tensor = pre.preprocess(&image);
                    metrics::histogram!("reward_preprocess_duration_seconds")
                        .record(started.elapsed().as_secs_f64());
                    tensor
                })
                .await
                .map_err(|e| ServiceError::Unavailable(format!("preprocessing stopped: {e}")))?
                .map_err(|e| {
                    ServiceError::invalid_field(
                        "INVALID_IMAGE",
                        Some(name(i)),
                        format!("{}: {e}", name(i)),
                    )
                })
            });
        // The request's tensors go to the batcher as one group, so they share a batch. Until then
        // they sit in reserved queue slots: all tensors waiting anywhere number at most
        // --queue-size per tower, which is what bounds their memory.
        let tensors = try_join_all(jobs).await?;
        let pending = reservation.submit_all(tensors)?;
        drop(reservation);
        vision.wait_all(pending).await
    }
}
