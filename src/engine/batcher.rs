//! Dynamic batching: many callers, one ONNX run, shared fairly between tenants.
//!
//! ONNX Runtime on a CPU does far more work per second on a batch than on single items, and a
//! `Session::run` takes `&mut self`. So each tower gets one OS thread that owns its model and a
//! bounded queue in front of it. The thread takes what is queued (up to `max_batch`) in weighted
//! fair order across tenants ([`crate::engine::fair_queue`]), waits at most `max_delay` for
//! company, drops jobs whose caller has gone away (cancelled or past its deadline: tonic drops
//! the request future, and with it the reply channel), runs the model once and hands each caller
//! its own row.
//!
//! It only waits for company that is known to be coming: a [`Reservation`] announces work its
//! caller is still preparing (decoding an image). A lone caller therefore never pays the delay,
//! while a crowd of callers fills big batches. Queue slots are a [`FairPool`]: a full queue, or a
//! tenant over its fair share of it, is refused at once ([`ServiceError::Overloaded`],
//! [`ServiceError::OverShare`]) with a retry delay estimated from the recent batch time; a
//! request whose deadline is shorter than its estimated wait is refused before it is queued
//! ([`ServiceError::DeadlineTooShort`]). Submitting never blocks the async runtime.
//!
//! This module knows nothing of gRPC or ONNX: the model is any [`BatchModel`].

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::engine::fair_queue::FairQueue;
use crate::error::ServiceError;
use crate::tenancy::Caller;
use crate::tenancy::fair_pool::{FairPool, PoolPermit, PoolRefusal};

/// A model that maps a batch of inputs to one output row each.
pub trait BatchModel: Send + 'static {
    /// One item of work, e.g. a preprocessed image tensor or a token sequence.
    type Input: Send + 'static;
    /// Runs one batch; must return exactly one row per input, in input order.
    fn run(&mut self, inputs: &[Self::Input]) -> Result<Vec<Vec<f32>>, String>;
}

/// Limits of one batcher.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatcherConfig {
    /// Most items in one model run.
    pub max_batch: usize,
    /// Longest the first job of a batch waits for company that is known to be coming.
    pub max_delay: Duration,
    /// Most jobs waiting in the queue; more are refused with RESOURCE_EXHAUSTED.
    pub queue_size: usize,
    /// The part of the queue (0 to 1) kept for tenants within their fair share.
    pub fair_reserve: f64,
}

impl BatcherConfig {
    /// A batcher of `max_batch` items under the server's `limits`.
    pub fn new(limits: &crate::limits::Limits, max_batch: usize) -> Self {
        Self {
            max_batch,
            max_delay: limits.max_delay,
            queue_size: limits.queue_size,
            fair_reserve: limits.fair_reserve,
        }
    }
}

/// What a job's caller receives: its row or why there is none.
pub(crate) type Reply = Result<Vec<f32>, ServiceError>;

struct Job<I> {
    input: I,
    reply: oneshot::Sender<Reply>,
    enqueued: Instant,
    /// The tenant's metric label.
    label: Arc<str>,
    /// The job's queue slot, given back when it leaves the queue.
    _slot: PoolPermit,
}

/// A cheap, cloneable handle to one tower's batching thread.
pub(crate) struct Batcher<I> {
    shared: Arc<Shared<I>>,
    /// Counts the handles: the thread stops when the last one is gone.
    _handle: Arc<HandleCount<I>>,
    name: &'static str,
    config: BatcherConfig,
}

/// Ends the thread when the last handle is dropped.
struct HandleCount<I>(Arc<Shared<I>>);

impl<I> Drop for HandleCount<I> {
    fn drop(&mut self) {
        self.0.lock().closed = true;
        self.0.ready.notify_all();
    }
}

struct Queue<I> {
    jobs: FairQueue<Job<I>>,
    closed: bool,
}

/// State shared by the handles and the thread.
struct Shared<I> {
    /// Items announced (reserved) and not yet queued: a forming batch waits for them.
    incoming: AtomicUsize,
    /// Queue slots: reserved plus queued, per tenant.
    slots: FairPool,
    queue: Mutex<Queue<I>>,
    ready: Condvar,
    /// Recent model run time per batch (an exponential average), in microseconds; 0 before
    /// the first batch.
    batch_micros: AtomicU64,
    /// When the batch running now began, in microseconds after `epoch` plus one; 0 while none
    /// runs.
    running_since: AtomicU64,
    /// The origin of `running_since`.
    epoch: Instant,
}

impl<I> Shared<I> {
    fn lock(&self) -> std::sync::MutexGuard<'_, Queue<I>> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<I> Clone for Batcher<I> {
    fn clone(&self) -> Self {
        Self {
            shared: self.shared.clone(),
            _handle: self._handle.clone(),
            name: self.name,
            config: self.config,
        }
    }
}

/// Queue slots held for one request's items, taken before any of them is prepared.
///
/// Each [`Reservation::submit_all`] turns slots into queued jobs; slots never used go back to
/// the queue when the reservation is dropped. While held, the slots are announced work, so a
/// forming batch waits (at most `max_delay`) for the items still being prepared.
pub(crate) struct Reservation<I> {
    batcher: Batcher<I>,
    tenant: Arc<str>,
    label: Arc<str>,
    weight: u32,
    slots: PoolPermit,
}

impl<I> Drop for Reservation<I> {
    fn drop(&mut self) {
        let left = self.slots.units() as usize;
        self.batcher
            .shared
            .incoming
            .fetch_sub(left, Ordering::SeqCst);
    }
}

impl<I: Send + 'static> Reservation<I> {
    /// Queues `inputs` in reserved slots as one group, which the thread never splits across
    /// batches unless it is larger than `max_batch`; the receivers yield their rows in order.
    pub(crate) fn submit_all(
        &mut self,
        inputs: Vec<I>,
    ) -> Result<Vec<oneshot::Receiver<Reply>>, ServiceError> {
        let n = inputs.len();
        assert!(
            n as u64 <= self.slots.units(),
            "more items submitted than reserved"
        );
        if n == 0 {
            return Ok(Vec::new());
        }
        let enqueued = Instant::now();
        let (group, receivers): (Vec<_>, Vec<_>) = inputs
            .into_iter()
            .map(|input| {
                let (reply, rx) = oneshot::channel();
                let job = Job {
                    input,
                    reply,
                    enqueued,
                    label: self.label.clone(),
                    _slot: self.slots.split(1),
                };
                (job, rx)
            })
            .unzip();
        // The slots stay taken (each job gives its own back when the thread batches it); the
        // announcement ends only once the jobs are in the queue, so a forming batch never sees
        // "nothing announced, nothing queued" between the two.
        let b = &self.batcher;
        let depth = {
            let mut queue = b.shared.lock();
            if queue.closed {
                drop(queue);
                b.shared.incoming.fetch_sub(n, Ordering::SeqCst);
                return Err(ServiceError::Unavailable(format!(
                    "the {} tower has stopped",
                    b.name
                )));
            }
            queue.jobs.push(&self.tenant, self.weight, group);
            b.shared.incoming.fetch_sub(n, Ordering::SeqCst);
            queue.jobs.len()
        };
        b.shared.ready.notify_one();
        metrics::gauge!("reward_queue_depth", "tower" => b.name).set(depth as f64);
        Ok(receivers)
    }
}

impl<I: Send + 'static> Batcher<I> {
    /// Starts the batching thread for `model`, named `name` in metrics and errors.
    pub(crate) fn spawn<M>(
        name: &'static str,
        model: M,
        config: BatcherConfig,
    ) -> std::io::Result<Self>
    where
        M: BatchModel<Input = I>,
    {
        assert!(config.max_batch > 0 && config.queue_size > 0);
        // Exported from the start, so dashboards see 0 rather than no data.
        metrics::counter!("reward_jobs_dropped_total", "tower" => name).increment(0);
        metrics::counter!("reward_queue_rejected_total", "tower" => name).increment(0);
        let shared = Arc::new(Shared {
            incoming: AtomicUsize::new(0),
            slots: FairPool::new(config.queue_size as u64, config.fair_reserve),
            queue: Mutex::new(Queue {
                jobs: FairQueue::default(),
                closed: false,
            }),
            ready: Condvar::new(),
            batch_micros: AtomicU64::new(0),
            running_since: AtomicU64::new(0),
            epoch: Instant::now(),
        });
        let worker = Worker {
            model,
            shared: shared.clone(),
            name,
            config,
        };
        // Detached: the thread ends when the last handle is gone.
        std::thread::Builder::new()
            .name(format!("{name}-batcher"))
            .spawn(move || worker.run())?;
        Ok(Self {
            _handle: Arc::new(HandleCount(shared.clone())),
            shared,
            name,
            config,
        })
    }

    /// The recent model time of one batch, once a batch has run.
    pub(crate) fn batch_time(&self) -> Option<Duration> {
        match self.shared.batch_micros.load(Ordering::Relaxed) {
            0 => None,
            us => Some(Duration::from_micros(us)),
        }
    }

    /// How long until `caller`'s next `count` items have run: what is left of the batch running
    /// now, then the batches ahead of them (its tenant's own backlog scaled by its share, since
    /// fair order serves the others' items in between, at most the whole queue) and the batch
    /// they finish in, each at the recent batch time. Zero while the tower is idle with nothing
    /// queued, so a slow recent batch never refuses a request into an idle tower (and the
    /// estimate always recovers: refusals empty the queue, and the next batch updates the time).
    pub(crate) fn estimated_wait(&self, caller: &Caller, count: usize) -> Option<Duration> {
        let batch = self.batch_time()?;
        let (own, total, weights) = {
            let queue = self.shared.lock();
            let t = &caller.tenant;
            (
                queue.jobs.len_of(t.name()),
                queue.jobs.len(),
                queue.jobs.weights_with(t.name(), t.weight()),
            )
        };
        let scaled = (own as u64 * weights / u64::from(caller.tenant.weight())) as usize;
        let ahead = scaled.min(total);
        let running = self.running_left(batch);
        if ahead == 0 && running.is_none() {
            return Some(Duration::ZERO);
        }
        let batches = (ahead + count.max(1)).div_ceil(self.config.max_batch) as u32;
        Some(running.unwrap_or_default() + batch * batches)
    }

    /// What is left of the batch running now, at the recent batch time; `None` while none runs.
    fn running_left(&self, batch: Duration) -> Option<Duration> {
        match self.shared.running_since.load(Ordering::Relaxed) {
            0 => None,
            since => {
                let began = self.shared.epoch + Duration::from_micros(since - 1);
                Some(batch.saturating_sub(began.elapsed()))
            }
        }
    }

    /// The retry delay to give a refused caller: its estimated wait, at least 10 ms.
    fn retry_after(&self, caller: &Caller) -> Duration {
        self.estimated_wait(caller, 1)
            .unwrap_or(Duration::from_millis(100))
            .max(Duration::from_millis(10))
    }

    /// Announces `count` items that will be submitted soon, so a forming batch waits for them.
    #[cfg(test)]
    fn announce(&self, count: usize) -> impl Drop {
        struct Announced<I>(Arc<Shared<I>>, usize);
        impl<I> Drop for Announced<I> {
            fn drop(&mut self) {
                self.0.incoming.fetch_sub(self.1, Ordering::SeqCst);
            }
        }
        self.shared.incoming.fetch_add(count, Ordering::SeqCst);
        Announced(self.shared.clone(), count)
    }

    /// Takes `count` queue slots for `caller` at once, before the items exist.
    ///
    /// More items than the queue holds can never be served: INVALID_ARGUMENT naming the limit.
    /// A deadline shorter than the estimated wait: DEADLINE_EXCEEDED at once. Too few free
    /// slots now, or the tenant over its share: RESOURCE_EXHAUSTED at once, so overload is shed
    /// before any work.
    pub(crate) fn reserve(
        &self,
        caller: &Caller,
        count: usize,
    ) -> Result<Reservation<I>, ServiceError> {
        let capacity = self.config.queue_size;
        if count > capacity {
            return Err(ServiceError::invalid_field(
                "TOO_MANY_ITEMS",
                None,
                format!(
                    "the request needs {count} {} jobs but the queue holds at most {capacity} (--queue-size); send fewer items per request",
                    self.name
                ),
            ));
        }
        if let Some(deadline) = caller.deadline
            && let Some(wait) = self.estimated_wait(caller, count)
        {
            let left = deadline.saturating_duration_since(Instant::now());
            if left < wait {
                return Err(ServiceError::DeadlineTooShort {
                    tower: self.name,
                    left,
                    wait,
                });
            }
        }
        let tenant = &caller.tenant;
        let slots = self
            .shared
            .slots
            .try_acquire(tenant.key(), tenant.weight(), None, count as u64)
            .map_err(|refusal| {
                metrics::counter!("reward_queue_rejected_total", "tower" => self.name).increment(1);
                let retry_after = self.retry_after(caller);
                match refusal {
                    PoolRefusal::OverShare { held, share } => ServiceError::OverShare {
                        pool: crate::error::Pool::Queue(self.name),
                        tenant: tenant.name().to_string(),
                        held,
                        share,
                        capacity: capacity as u64,
                        retry_after,
                    },
                    PoolRefusal::Full { .. } | PoolRefusal::Quota { .. } => {
                        ServiceError::Overloaded {
                            tower: self.name,
                            capacity,
                            retry_after,
                        }
                    }
                }
            })?;
        self.shared.incoming.fetch_add(count, Ordering::SeqCst);
        Ok(Reservation {
            batcher: self.clone(),
            tenant: tenant.key().clone(),
            label: tenant.label_arc().clone(),
            weight: tenant.weight(),
            slots,
        })
    }

    /// Queues one item; the receiver yields its row. Refuses at once when the queue is full.
    #[cfg(test)]
    pub(crate) fn submit(
        &self,
        caller: &Caller,
        input: I,
    ) -> Result<oneshot::Receiver<Reply>, ServiceError> {
        let mut pending = self.reserve(caller, 1)?.submit_all(vec![input])?;
        Ok(pending.pop().expect("one job, one receiver"))
    }

    /// Queues all `inputs` and waits for their rows, in order.
    ///
    /// The slots for all of them are reserved first, so either every input is queued or none
    /// is (RESOURCE_EXHAUSTED, nothing queued).
    #[cfg(test)]
    pub(crate) async fn run_all(
        &self,
        caller: &Caller,
        inputs: Vec<I>,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        let pending = self.reserve(caller, inputs.len())?.submit_all(inputs)?;
        self.wait_all(pending).await
    }

    /// Waits for the rows of queued jobs, in order.
    pub(crate) async fn wait_all(
        &self,
        pending: Vec<oneshot::Receiver<Reply>>,
    ) -> Result<Vec<Vec<f32>>, ServiceError> {
        let mut rows = Vec::with_capacity(pending.len());
        for rx in pending {
            rows.push(self.wait(rx).await?);
        }
        Ok(rows)
    }

    /// Waits for the row of one queued job.
    pub(crate) async fn wait(
        &self,
        rx: oneshot::Receiver<Reply>,
    ) -> Result<Vec<f32>, ServiceError> {
        rx.await.map_err(|_| {
            ServiceError::Unavailable(format!("the {} tower stopped mid-request", self.name))
        })?
    }
}

struct Worker<M: BatchModel> {
    model: M,
    shared: Arc<Shared<M::Input>>,
    name: &'static str,
    config: BatcherConfig,
}

/// The jobs of one batch, with their tenants.
type Batch<I> = Vec<(Arc<str>, Job<I>)>;

/// How often a forming batch re-checks whether announced work is still on its way.
const POLL: Duration = Duration::from_micros(200);

impl<M: BatchModel> Worker<M> {
    fn run(mut self) {
        while let Some(jobs) = self.gather() {
            let depth = self.shared.lock().jobs.len();
            metrics::gauge!("reward_queue_depth", "tower" => self.name).set(depth as f64);
            self.execute(jobs);
        }
        tracing::debug!(tower = self.name, "batcher stopped");
    }

    /// Waits for work, then collects a batch in fair order: all that is queued, plus what
    /// arrives within `max_delay` of the first job's arrival while more work is announced.
    /// `None` once every handle is gone and the queue is empty.
    fn gather(&self) -> Option<Batch<M::Input>> {
        let max = self.config.max_batch;
        let mut queue = self.shared.lock();
        while queue.jobs.is_empty() {
            if queue.closed {
                return None;
            }
            queue = self
                .shared
                .ready
                .wait(queue)
                .unwrap_or_else(|p| p.into_inner());
        }
        let mut jobs = Vec::with_capacity(max.min(queue.jobs.len()));
        queue.jobs.pop(max, &mut jobs);
        let window_end =
            jobs.first().map_or_else(Instant::now, |(_, j)| j.enqueued) + self.config.max_delay;
        while jobs.len() < max && !queue.closed {
            let now = Instant::now();
            if now >= window_end || self.shared.incoming.load(Ordering::SeqCst) == 0 {
                break;
            }
            queue = self
                .shared
                .ready
                .wait_timeout(queue, POLL.min(window_end - now))
                .unwrap_or_else(|p| p.into_inner())
                .0;
            queue.jobs.pop(max - jobs.len(), &mut jobs);
        }
        Some(jobs)
    }

    fn execute(&mut self, jobs: Batch<M::Input>) {
        let before = jobs.len();
        let jobs: Vec<_> = jobs
            .into_iter()
            .filter(|(_, j)| !j.reply.is_closed())
            .collect();
        if jobs.len() < before {
            metrics::counter!("reward_jobs_dropped_total", "tower" => self.name)
                .increment((before - jobs.len()) as u64);
        }
        if jobs.is_empty() {
            return;
        }
        let started = Instant::now();
        for (_, j) in &jobs {
            let waited = started.duration_since(j.enqueued).as_secs_f64();
            metrics::histogram!("reward_queue_time_seconds", "tower" => self.name).record(waited);
            crate::metrics::tenant_queue_wait(&j.label, waited);
        }
        metrics::histogram!("reward_batch_size", "tower" => self.name).record(jobs.len() as f64);

        // The batched jobs leave the queue: their slots are free for new requests.
        let (inputs, replies): (Vec<_>, Vec<_>) =
            jobs.into_iter().map(|(_, j)| (j.input, j.reply)).unzip();
        let since = started.duration_since(self.shared.epoch).as_micros() as u64 + 1;
        self.shared.running_since.store(since, Ordering::Relaxed);
        let result = self.run_model(&inputs);
        self.shared.running_since.store(0, Ordering::Relaxed);
        let elapsed = started.elapsed();
        self.note_batch_time(elapsed);
        // Recorded before anyone is answered, so a caller that reads the metrics next sees it.
        metrics::histogram!("reward_inference_duration_seconds", "tower" => self.name)
            .record(elapsed.as_secs_f64());
        match result {
            Ok(rows) => {
                for (reply, row) in replies.into_iter().zip(rows) {
                    let _ = reply.send(Ok(row));
                }
            }
            Err(message) if inputs.len() > 1 => {
                // One item must not poison the others: retry each alone.
                tracing::warn!(tower = self.name, %message, "batch failed; retrying items one by one");
                for (input, reply) in inputs.into_iter().zip(replies) {
                    let result = self
                        .run_model(std::slice::from_ref(&input))
                        .map(|mut rows| rows.remove(0));
                    let _ = reply.send(result.map_err(|message| self.failure(message)));
                }
            }
            Err(message) => {
                for reply in replies {
                    let _ = reply.send(Err(self.failure(message.clone())));
                }
            }
        }
    }

    /// Folds one batch's model time into the recent average (weight 1/8).
    fn note_batch_time(&self, elapsed: Duration) {
        let us = (elapsed.as_micros() as u64).max(1);
        let old = self.shared.batch_micros.load(Ordering::Relaxed);
        let new = if old == 0 { us } else { (old * 7 + us) / 8 };
        self.shared
            .batch_micros
            .store(new.max(1), Ordering::Relaxed);
    }

    /// Runs the model, turning a panic or a wrong row count into an error message.
    fn run_model(&mut self, inputs: &[M::Input]) -> Result<Vec<Vec<f32>>, String> {
        let rows = catch_unwind(AssertUnwindSafe(|| self.model.run(inputs)))
            .map_err(|_| "the model panicked".to_string())??;
        if rows.len() != inputs.len() {
            return Err(format!(
                "the model returned {} rows for {} inputs",
                rows.len(),
                inputs.len()
            ));
        }
        Ok(rows)
    }

    fn failure(&self, message: String) -> ServiceError {
        ServiceError::Inference {
            tower: self.name,
            message,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// A fake tower: row = [input, batch size]; records every batch it ran; fails on input < 0.
    struct Recorder {
        batches: Arc<Mutex<Vec<Vec<i32>>>>,
        delay: Duration,
    }

    impl BatchModel for Recorder {
        type Input = i32;
        fn run(&mut self, inputs: &[i32]) -> Result<Vec<Vec<f32>>, String> {
            std::thread::sleep(self.delay);
            self.batches.lock().unwrap().push(inputs.to_vec());
            if let Some(bad) = inputs.iter().find(|&&i| i < 0) {
                return Err(format!("bad input {bad}"));
            }
            if inputs.contains(&999) {
                panic!("boom");
            }
            Ok(inputs
                .iter()
                .map(|&i| vec![i as f32, inputs.len() as f32])
                .collect())
        }
    }

    type Batches = Arc<Mutex<Vec<Vec<i32>>>>;

    fn spawn(config: BatcherConfig, delay: Duration) -> (Batcher<i32>, Batches) {
        let batches = Arc::new(Mutex::new(Vec::new()));
        let model = Recorder {
            batches: batches.clone(),
            delay,
        };
        (Batcher::spawn("fake", model, config).unwrap(), batches)
    }

    fn config(max_batch: usize, max_delay_ms: u64, queue_size: usize) -> BatcherConfig {
        BatcherConfig {
            max_batch,
            max_delay: Duration::from_millis(max_delay_ms),
            queue_size,
            fair_reserve: 0.0,
        }
    }

    fn c() -> Caller {
        Caller::anonymous()
    }

    #[tokio::test]
    async fn each_caller_gets_its_own_row_in_order() {
        let (b, _) = spawn(config(4, 1, 100), Duration::ZERO);
        let rows = b.run_all(&c(), (0..10).collect()).await.unwrap();
        let firsts: Vec<f32> = rows.iter().map(|r| r[0]).collect();
        assert_eq!(firsts, (0..10).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[tokio::test]
    async fn queued_jobs_share_a_batch_up_to_max_batch() {
        // A slow model lets jobs pile up behind the first batch.
        let (b, batches) = spawn(config(8, 0, 100), Duration::from_millis(50));
        let rows = b.run_all(&c(), (0..20).collect()).await.unwrap();
        assert_eq!(rows.len(), 20);
        let sizes: Vec<usize> = batches.lock().unwrap().iter().map(Vec::len).collect();
        assert!(sizes.iter().all(|&s| s <= 8), "{sizes:?}");
        assert!(sizes.contains(&8), "no full batch: {sizes:?}");
        assert_eq!(sizes.iter().sum::<usize>(), 20);
    }

    #[tokio::test]
    async fn a_lone_caller_does_not_wait_for_company() {
        let (b, _) = spawn(config(32, 2000, 100), Duration::ZERO);
        let t = Instant::now();
        b.run_all(&c(), vec![1]).await.unwrap();
        assert!(
            t.elapsed() < Duration::from_millis(1000),
            "{:?}",
            t.elapsed()
        );
    }

    #[tokio::test]
    async fn announced_work_is_waited_for_within_max_delay() {
        let (b, batches) = spawn(config(32, 2000, 100), Duration::ZERO);
        let announcement = b.announce(1);
        let first = b.submit(&c(), 1).unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        let second = b.submit(&c(), 2).unwrap();
        drop(announcement);
        assert_eq!(first.await.unwrap().unwrap(), vec![1.0, 2.0]);
        assert_eq!(second.await.unwrap().unwrap(), vec![2.0, 2.0]);
        assert_eq!(*batches.lock().unwrap(), vec![vec![1, 2]]);

        // An announcement that never arrives costs at most max_delay.
        let (b, _) = spawn(config(32, 100, 100), Duration::ZERO);
        let _never = b.announce(1);
        let t = Instant::now();
        b.run_all(&c(), vec![7]).await.unwrap();
        let waited = t.elapsed();
        assert!(
            waited >= Duration::from_millis(90) && waited < Duration::from_millis(1000),
            "{waited:?}"
        );
    }

    #[tokio::test]
    async fn full_queue_is_refused_at_once() {
        let (b, _) = spawn(config(1, 0, 2), Duration::from_millis(200));
        // The first job is taken by the thread; two more fill the queue.
        let r0 = b.submit(&c(), 0).unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let r1 = b.submit(&c(), 1).unwrap();
        let r2 = b.submit(&c(), 2).unwrap();
        let t = Instant::now();
        let err = b.submit(&c(), 3).unwrap_err();
        assert!(t.elapsed() < Duration::from_millis(50));
        assert!(
            matches!(
                err,
                ServiceError::Overloaded {
                    tower: "fake",
                    capacity: 2,
                    ..
                }
            ),
            "{err:?}"
        );
        for r in [r0, r1, r2] {
            assert!(r.await.unwrap().is_ok());
        }
    }

    #[tokio::test]
    async fn jobs_of_callers_that_went_away_are_skipped() {
        let (b, batches) = spawn(config(8, 0, 100), Duration::from_millis(100));
        let keep0 = b.submit(&c(), 0).unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let gone = b.submit(&c(), 1).unwrap();
        let keep2 = b.submit(&c(), 2).unwrap();
        drop(gone);
        keep0.await.unwrap().unwrap();
        keep2.await.unwrap().unwrap();
        let ran: Vec<i32> = batches.lock().unwrap().concat();
        assert_eq!(ran, vec![0, 2]);
    }

    #[tokio::test]
    async fn a_failing_item_does_not_poison_its_batch() {
        let (b, _) = spawn(config(8, 0, 100), Duration::from_millis(30));
        let first = b.submit(&c(), 10).unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
        let good = b.submit(&c(), 1).unwrap();
        let bad = b.submit(&c(), -1).unwrap();
        let good2 = b.submit(&c(), 2).unwrap();
        first.await.unwrap().unwrap();
        assert_eq!(good.await.unwrap().unwrap()[0], 1.0);
        assert_eq!(good2.await.unwrap().unwrap()[0], 2.0);
        let err = bad.await.unwrap().unwrap_err();
        assert!(
            matches!(&err, ServiceError::Inference { message, .. } if message.contains("bad input -1")),
            "{err:?}"
        );
    }

    #[tokio::test]
    async fn a_panicking_model_keeps_the_thread_alive() {
        let (b, _) = spawn(config(1, 0, 100), Duration::ZERO);
        let err = b.run_all(&c(), vec![999]).await.unwrap_err();
        assert!(err.to_string().contains("panicked"), "{err}");
        assert_eq!(b.run_all(&c(), vec![5]).await.unwrap()[0][0], 5.0);
    }

    #[tokio::test]
    async fn admission_is_all_or_nothing_and_never_fits_is_invalid() {
        let (b, batches) = spawn(config(1, 0, 3), Duration::from_millis(100));
        let busy = b.submit(&c(), 0).unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let queued = b.submit(&c(), 1).unwrap();
        let queued2 = b.submit(&c(), 11).unwrap();
        // One slot is free: a request for two is refused whole, with nothing queued.
        let err = b.run_all(&c(), vec![2, 3]).await.unwrap_err();
        assert!(matches!(err, ServiceError::Overloaded { .. }), "{err:?}");
        // More items than the queue holds can never fit: the caller must not retry.
        let err = b.run_all(&c(), vec![4, 5, 6, 7]).await.unwrap_err();
        assert!(
            matches!(&err, ServiceError::InvalidArgument { message, .. } if message.contains("--queue-size")),
            "{err:?}"
        );
        busy.await.unwrap().unwrap();
        queued.await.unwrap().unwrap();
        queued2.await.unwrap().unwrap();
        // A reservation dropped unused gives its slots back.
        drop(b.reserve(&c(), 2).unwrap());
        b.run_all(&c(), vec![8, 9, 10]).await.unwrap();
        assert_eq!(batches.lock().unwrap().concat(), vec![0, 1, 11, 8, 9, 10]);
    }

    #[tokio::test]
    async fn a_short_deadline_is_refused_only_behind_a_backlog_and_never_sticks() {
        let (b, _) = spawn(config(1, 0, 100), Duration::from_millis(60));
        // One batch sets the recent batch time (60 ms).
        b.run_all(&c(), vec![0]).await.unwrap();
        let short = |ms| Caller {
            tenant: crate::tenancy::Tenant::anonymous("local"),
            deadline: Some(Instant::now() + Duration::from_millis(ms)),
        };
        // Nothing queued ahead: admitted, whatever the recent batch time.
        let alone = b.submit(&short(10), 1).unwrap();
        // Behind a backlog of the same tenant: 3 batches of 60 ms do not fit 100 ms.
        let backlog: Vec<_> = (0..3).map(|i| b.submit(&c(), 10 + i).unwrap()).collect();
        let err = b.submit(&short(100), 2).unwrap_err();
        assert!(
            matches!(err, ServiceError::DeadlineTooShort { .. }),
            "{err:?}"
        );
        drop(alone);
        for r in backlog {
            r.await.unwrap().unwrap();
        }
        // The queue drained: the same deadline is admitted again.
        assert!(b.submit(&short(100), 3).is_ok());
    }

    #[tokio::test]
    async fn the_batch_running_now_and_the_requests_own_batch_count_in_the_estimate() {
        let (b, _) = spawn(config(4, 0, 100), Duration::from_millis(80));
        b.run_all(&c(), vec![0]).await.unwrap();
        let within = |ms| Caller {
            tenant: crate::tenancy::Tenant::anonymous("local"),
            deadline: Some(Instant::now() + Duration::from_millis(ms)),
        };
        let running = b.submit(&c(), 1).unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
        // Nothing queued, but a batch of 80 ms is running and this one's own batch follows it.
        let wait = b.estimated_wait(&c(), 1).unwrap();
        assert!(
            wait > Duration::from_millis(120) && wait <= Duration::from_millis(160),
            "{wait:?}"
        );
        let err = b.submit(&within(100), 2).unwrap_err();
        assert!(
            matches!(err, ServiceError::DeadlineTooShort { .. }),
            "{err:?}"
        );
        running.await.unwrap().unwrap();
        assert_eq!(
            b.estimated_wait(&c(), 1),
            Some(Duration::ZERO),
            "idle again"
        );
        assert!(b.submit(&within(100), 3).is_ok());
    }
}
