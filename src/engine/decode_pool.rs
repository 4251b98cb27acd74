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
//! Small raw frames skip the pool: a request whose raw frames hold at most
//! `--inline-preprocess-bytes` of working memory in all is preprocessed where it runs, on the
//! async runtime. That is tens of microseconds of resizing, cheaper than the two thread hops to
//! the blocking pool and back, which a lone RL worker sending one frame a step pays on every call.
//! The bound caps what one request can spend on a runtime thread; encoded images, whose decoding
//! costs more than their size shows, always go to the pool.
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
    inline_bytes: u64,
    workers: Arc<FairSemaphore>,
}

/// An image refused by preprocessing: its index in the request, and why.
type Refused = (usize, PreprocessError);

/// A request's images once their headers are read: each with its working memory in budget
/// units, and whether all are raw frames (the only kind that may be preprocessed inline).
struct Inspected {
    items: Vec<(ImageData, u32)>,
    all_raw: bool,
}

/// Reads each image's header and its working memory, or the first that is refused, by index.
fn inspect_each(
    pre: &Preprocessor,
    images: Vec<ImageData>,
) -> Result<Vec<(ImageData, u64)>, Refused> {
    images
        .into_iter()
        .enumerate()
        .map(|(i, image)| {
            pre.inspect(&image)
                .map(|h| (image, h.working_bytes))
                .map_err(|e| (i, e))
        })
        .collect()
}

/// The error for item `i`, named by `name`, that preprocessing refused.
fn invalid_image(name: &impl Fn(usize) -> String, i: usize, e: PreprocessError) -> ServiceError {
    ServiceError::invalid_field("INVALID_IMAGE", Some(name(i)), format!("{}: {e}", name(i)))
}

/// Preprocesses `image` and records how long it took.
fn timed_preprocess(pre: &Preprocessor, image: &ImageData) -> Result<Vec<f32>, PreprocessError> {
    let started = Instant::now();
    let tensor = pre.preprocess(image);
    metrics::histogram!("reward_preprocess_duration_seconds")
        .record(started.elapsed().as_secs_f64());
    tensor
}

impl DecodePool {
    /// A pool that holds at most `budget_bytes` of preprocessing memory, runs at most `workers`
    /// images at once, and preprocesses a request's raw frames in place when they hold at most
    /// `inline_bytes` in all.
    pub(crate) fn new(
        preprocessor: Preprocessor,
        budget_bytes: u64,
        workers: usize,
        inline_bytes: u64,
    ) -> Self {
        let units = (budget_bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64) as usize;
        Self {
            preprocessor,
            budget: Arc::new(Semaphore::new(units)),
            budget_bytes,
            inline_bytes,
            workers: FairSemaphore::new(workers),
        }
    }

    /// Reads every image's header (encoded ones off the runtime) and checks that each could fit
    /// the budget.
    async fn inspect_all(
        &self,
        images: Vec<ImageData>,
        name: &(impl Fn(usize) -> String + Sync),
    ) -> Result<Inspected, ServiceError> {
        let all_raw = images.iter().all(|i| matches!(i, ImageData::Raw { .. }));
        // A raw frame's header is its width and height: nothing to parse, so no hop.
        let inspected = if all_raw {
            inspect_each(&self.preprocessor, images)
        } else {
            let pre = self.preprocessor.clone();
            tokio::task::spawn_blocking(move || inspect_each(&pre, images))
                .await
                .map_err(|e| ServiceError::Unavailable(format!("preprocessing stopped: {e}")))?
        }
        .map_err(|(i, e)| invalid_image(name, i, e))?;
        let items = inspected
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
            .collect::<Result<_, _>>()?;
        Ok(Inspected { items, all_raw })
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
        let Inspected { items, all_raw } = self.inspect_all(images, &name).await?;
        let mut reservation = vision.reserve(caller, items.len())?;
        if let Some(tensors) = all_raw.then(|| self.try_inline(&items)).flatten() {
            let pending =
                reservation.submit_all(tensors.map_err(|(i, e)| invalid_image(&name, i, e))?)?;
            drop(reservation);
            return vision.wait_all(pending).await;
        }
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
                    timed_preprocess(&pre, &image)
                })
                .await
                .map_err(|e| ServiceError::Unavailable(format!("preprocessing stopped: {e}")))?
                .map_err(|e| invalid_image(name, i, e))
            });
        // The request's tensors go to the batcher as one group, so they share a batch. Until then
        // they sit in reserved queue slots: all tensors waiting anywhere number at most
        // --queue-size per tower, which is what bounds their memory.
        let tensors = try_join_all(jobs).await?;
        let pending = reservation.submit_all(tensors)?;
        drop(reservation);
        vision.wait_all(pending).await
    }

    /// Preprocesses `items`, raw frames, right here if they are within the inline bound and
    /// their memory is free in the budget now; `None` sends them to the pool.
    fn try_inline(&self, items: &[(ImageData, u32)]) -> Option<Result<Vec<Vec<f32>>, Refused>> {
        let units: u64 = items.iter().map(|(_, u)| u64::from(*u)).sum();
        if units * UNIT > self.inline_bytes {
            return None;
        }
        // Held until the tensors exist, as on the pool; a full budget means waiting, on the pool.
        let _memory = self
            .budget
            .try_acquire_many(u32::try_from(units).ok()?)
            .ok()?;
        metrics::counter!("reward_preprocess_inline_total").increment(items.len() as u64);
        Some(
            items
                .iter()
                .enumerate()
                .map(|(i, (image, _))| {
                    timed_preprocess(&self.preprocessor, image).map_err(|e| (i, e))
                })
                .collect(),
        )
    }
}
