//! Dynamic batching: many callers, one ONNX run.
//!
//! ONNX Runtime on a CPU does far more work per second on a batch than on single items, and a
//! `Session::run` takes `&mut self`. So each tower gets one OS thread that owns its model and a
//! bounded queue in front of it. The thread takes whatever is queued (up to `max_batch`), waits at
//! most `max_delay` for company, drops jobs whose caller has gone away (cancelled or past its
//! deadline: tonic drops the request future, and with it the reply channel), runs the model once
//! and hands each caller its own row.
//!
//! It only waits for company that is known to be coming: callers announce work they are still
//! preparing (decoding an image) with [`Batcher::announce`]. A lone caller therefore never pays
//! the delay, while a crowd of callers fills big batches. A full queue refuses at once
//! ([`ServiceError::Overloaded`]); submitting never blocks the async runtime.
//!
//! This module knows nothing of gRPC or ONNX: the model is any [`BatchModel`].

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError, TrySendError};
use tokio::sync::oneshot;

use crate::error::ServiceError;

/// A model that maps a batch of inputs to one output row each.
pub trait BatchModel: Send + 'static {
    /// One item of work, e.g. a preprocessed image tensor or a token sequence.
    type Input: Send + 'static;
    /// Runs one batch; must return exactly one row per input, in input order.
    fn run(&mut self, inputs: &[Self::Input]) -> Result<Vec<Vec<f32>>, String>;
}

/// Limits of one batcher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatcherConfig {
    /// Most items in one model run.
    pub max_batch: usize,
    /// Longest the first job of a batch waits for company that is known to be coming.
    pub max_delay: Duration,
    /// Most jobs waiting in the queue; more are refused with RESOURCE_EXHAUSTED.
    pub queue_size: usize,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        Self {
            max_batch: 32,
            max_delay: Duration::from_millis(5),
            queue_size: 1024,
        }
    }
}

/// What a job's caller receives: its row or why there is none.
pub type Reply = Result<Vec<f32>, ServiceError>;

struct Job<I> {
    input: I,
    reply: oneshot::Sender<Reply>,
    enqueued: Instant,
}

/// A cheap, cloneable handle to one tower's batching thread.
pub struct Batcher<I> {
    /// Groups of jobs: one request's items travel together.
    tx: Sender<Vec<Job<I>>>,
    shared: Arc<Shared>,
    name: &'static str,
    config: BatcherConfig,
}

/// Counters shared by the handles and the thread.
struct Shared {
    /// Items announced (reserved) and not yet queued: a forming batch waits for them.
    incoming: AtomicUsize,
    /// Queue slots in use: reserved plus queued. Never above `queue_size`.
    occupied: AtomicUsize,
    /// Jobs submitted and not yet in a batch.
    queued: AtomicUsize,
}

impl<I> Clone for Batcher<I> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            shared: self.shared.clone(),
            name: self.name,
            config: self.config,
        }
    }
}

/// Work a caller has announced and not yet submitted; dropping it withdraws the announcement.
pub struct Announcement {
    shared: Arc<Shared>,
    count: usize,
}

impl Drop for Announcement {
    fn drop(&mut self) {
        self.shared.incoming.fetch_sub(self.count, Ordering::SeqCst);
    }
}

/// Queue slots held for one request's items, taken before any of them is prepared.
///
/// Each [`Reservation::submit`] turns one slot into a queued job; slots never used go back to
/// the queue when the reservation is dropped. While held, the slots are announced work, so a
/// forming batch waits (at most `max_delay`) for the items still being prepared.
pub struct Reservation<I> {
    batcher: Batcher<I>,
    remaining: usize,
}

impl<I> Reservation<I> {
    /// Slots not yet used.
    pub fn remaining(&self) -> usize {
        self.remaining
    }
}

impl<I> Drop for Reservation<I> {
    fn drop(&mut self) {
        let shared = &self.batcher.shared;
        shared.incoming.fetch_sub(self.remaining, Ordering::SeqCst);
        shared.occupied.fetch_sub(self.remaining, Ordering::SeqCst);
    }
}

impl<I: Send + 'static> Reservation<I> {
    /// Queues `inputs` in reserved slots as one group, which the thread never splits across
    /// batches unless it is larger than `max_batch`; the receivers yield their rows in order.
    pub fn submit_all(
        &mut self,
        inputs: Vec<I>,
    ) -> Result<Vec<oneshot::Receiver<Reply>>, ServiceError> {
        let n = inputs.len();
        assert!(n <= self.remaining, "more items submitted than reserved");
        if n == 0 {
            return Ok(Vec::new());
        }
        let enqueued = Instant::now();
        let (group, receivers): (Vec<_>, Vec<_>) = inputs
            .into_iter()
            .map(|input| {
                let (reply, rx) = oneshot::channel();
                (
                    Job {
                        input,
                        reply,
                        enqueued,
                    },
                    rx,
                )
            })
            .unzip();
        // The slots stay occupied (the thread frees them when it batches the jobs); only the
        // announcement ends here, and only once the jobs are in the queue, so a forming batch
        // never sees "nothing announced, nothing queued" between the two.
        self.remaining -= n;
        let b = &self.batcher;
        b.shared.queued.fetch_add(n, Ordering::SeqCst);
        let sent = b.tx.try_send(group);
        b.shared.incoming.fetch_sub(n, Ordering::SeqCst);
        match sent {
            Ok(()) => {
                metrics::gauge!("reward_queue_depth", "tower" => b.name)
                    .set(b.shared.queued.load(Ordering::SeqCst) as f64);
                Ok(receivers)
            }
            Err(e) => {
                b.shared.queued.fetch_sub(n, Ordering::SeqCst);
                b.shared.occupied.fetch_sub(n, Ordering::SeqCst);
                Err(match e {
                    // Unreachable while the slot accounting holds; answered as overload anyway.
                    TrySendError::Full(_) => b.overloaded(),
                    TrySendError::Disconnected(_) => {
                        ServiceError::Unavailable(format!("the {} tower has stopped", b.name))
                    }
                })
            }
        }
    }
}

impl<I: Send + 'static> Batcher<I> {
    /// Starts the batching thread for `model`, named `name` in metrics and errors.
    pub fn spawn<M>(name: &'static str, model: M, config: BatcherConfig) -> std::io::Result<Self>
    where
        M: BatchModel<Input = I>,
    {
        assert!(config.max_batch > 0 && config.queue_size > 0);
        // Exported from the start, so dashboards see 0 rather than no data.
        metrics::counter!("reward_jobs_dropped_total", "tower" => name).increment(0);
        metrics::counter!("reward_queue_rejected_total", "tower" => name).increment(0);
        let (tx, rx) = crossbeam_channel::bounded(config.queue_size);
        let shared = Arc::new(Shared {
            incoming: AtomicUsize::new(0),
            occupied: AtomicUsize::new(0),
            queued: AtomicUsize::new(0),
        });
        let worker = Worker {
            model,
            rx,
            shared: shared.clone(),
            name,
            config,
        };
        // Detached: the thread ends when the last handle (and so the last sender) is gone.
        std::thread::Builder::new()
            .name(format!("{name}-batcher"))
            .spawn(move || worker.run())?;
        Ok(Self {
            tx,
            shared,
            name,
            config,
        })
    }

    /// Announces `count` items that will be submitted soon, so a forming batch waits for them.
    pub fn announce(&self, count: usize) -> Announcement {
        self.shared.incoming.fetch_add(count, Ordering::SeqCst);
        Announcement {
            shared: self.shared.clone(),
            count,
        }
    }

    fn overloaded(&self) -> ServiceError {
        metrics::counter!("reward_queue_rejected_total", "tower" => self.name).increment(1);
        ServiceError::Overloaded {
            tower: self.name,
            capacity: self.config.queue_size,
        }
    }

    /// Takes `count` queue slots at once, before the items exist.
    ///
    /// More items than the queue holds can never be served: INVALID_ARGUMENT naming the limit.
    /// Too few free slots now: RESOURCE_EXHAUSTED at once, so overload is shed before any work.
    pub fn reserve(&self, count: usize) -> Result<Reservation<I>, ServiceError> {
        let capacity = self.config.queue_size;
        if count > capacity {
            return Err(ServiceError::invalid(format!(
                "the request needs {count} {} jobs but the queue holds at most {capacity} (--queue-size); send fewer items per request",
                self.name
            )));
        }
        let occupied = &self.shared.occupied;
        let mut now = occupied.load(Ordering::SeqCst);
        loop {
            if now + count > capacity {
                return Err(self.overloaded());
            }
            match occupied.compare_exchange_weak(
                now,
                now + count,
                Ordering::SeqCst,
                Ordering::SeqCst,
            ) {
                Ok(_) => break,
                Err(actual) => now = actual,
            }
        }
        self.shared.incoming.fetch_add(count, Ordering::SeqCst);
        Ok(Reservation {
            batcher: self.clone(),
            remaining: count,
        })
    }

    /// Queues one item; the receiver yields its row. Refuses at once when the queue is full.
    pub fn submit(&self, input: I) -> Result<oneshot::Receiver<Reply>, ServiceError> {
        let mut pending = self.reserve(1)?.submit_all(vec![input])?;
        Ok(pending.pop().expect("one job, one receiver"))
    }

    /// Queues all `inputs` and waits for their rows, in order.
    ///
    /// The slots for all of them are reserved first, so either every input is queued or none
    /// is (RESOURCE_EXHAUSTED, nothing queued).
    pub async fn run_all(&self, inputs: Vec<I>) -> Result<Vec<Vec<f32>>, ServiceError> {
        let pending = self.reserve(inputs.len())?.submit_all(inputs)?;
        self.wait_all(pending).await
    }

    /// Waits for the rows of queued jobs, in order.
    pub async fn wait_all(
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
    pub async fn wait(&self, rx: oneshot::Receiver<Reply>) -> Result<Vec<f32>, ServiceError> {
        rx.await.map_err(|_| {
            ServiceError::Unavailable(format!("the {} tower stopped mid-request", self.name))
        })?
    }
}

struct Worker<M: BatchModel> {
    model: M,
    rx: Receiver<Vec<Job<M::Input>>>,
    shared: Arc<Shared>,
    name: &'static str,
    config: BatcherConfig,
}

/// How often a forming batch re-checks whether announced work is still on its way.
const POLL: Duration = Duration::from_micros(200);

impl<M: BatchModel> Worker<M> {
    fn run(mut self) {
        // Jobs taken from the queue but not yet batched: the rest of a group larger than what
        // the current batch had room for.
        let mut carry: VecDeque<Job<M::Input>> = VecDeque::new();
        loop {
            if carry.is_empty() {
                match self.rx.recv() {
                    Ok(group) => carry.extend(group),
                    Err(_) => break,
                }
            }
            let jobs = self.gather(&mut carry);
            // The batched jobs leave the queue: their slots are free for new requests.
            self.shared.occupied.fetch_sub(jobs.len(), Ordering::SeqCst);
            self.shared.queued.fetch_sub(jobs.len(), Ordering::SeqCst);
            metrics::gauge!("reward_queue_depth", "tower" => self.name)
                .set(self.shared.queued.load(Ordering::SeqCst) as f64);
            self.execute(jobs);
        }
        tracing::debug!(tower = self.name, "batcher stopped");
    }

    /// Collects a batch from `carry` and the queue: all that is queued, plus what arrives
    /// within `max_delay` of the first job's arrival while more work is announced. Groups are
    /// kept whole when they fit; a group that does not fit leaves its rest in `carry`.
    fn gather(&self, carry: &mut VecDeque<Job<M::Input>>) -> Vec<Job<M::Input>> {
        let max = self.config.max_batch;
        let window_end =
            carry.front().map_or_else(Instant::now, |j| j.enqueued) + self.config.max_delay;
        let mut jobs = Vec::with_capacity(max.min(carry.len()));
        loop {
            while jobs.len() < max {
                match carry.pop_front() {
                    Some(job) => jobs.push(job),
                    None => break,
                }
            }
            if jobs.len() >= max {
                break;
            }
            match self.rx.try_recv() {
                Ok(group) => {
                    carry.extend(group);
                    continue;
                }
                Err(TryRecvError::Disconnected) => break,
                Err(TryRecvError::Empty) => {}
            }
            let now = Instant::now();
            if now >= window_end || self.shared.incoming.load(Ordering::SeqCst) == 0 {
                break;
            }
            match self.rx.recv_timeout(POLL.min(window_end - now)) {
                Ok(group) => carry.extend(group),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        jobs
    }

    fn execute(&mut self, jobs: Vec<Job<M::Input>>) {
        let before = jobs.len();
        let jobs: Vec<_> = jobs.into_iter().filter(|j| !j.reply.is_closed()).collect();
        if jobs.len() < before {
            metrics::counter!("reward_jobs_dropped_total", "tower" => self.name)
                .increment((before - jobs.len()) as u64);
        }
        if jobs.is_empty() {
            return;
        }
        let started = Instant::now();
        for j in &jobs {
            metrics::histogram!("reward_queue_time_seconds", "tower" => self.name)
                .record(started.duration_since(j.enqueued).as_secs_f64());
        }
        metrics::histogram!("reward_batch_size", "tower" => self.name).record(jobs.len() as f64);

        let (inputs, replies): (Vec<_>, Vec<_>) =
            jobs.into_iter().map(|j| (j.input, j.reply)).unzip();
        let result = self.run_model(&inputs);
        // Recorded before anyone is answered, so a caller that reads the metrics next sees it.
        metrics::histogram!("reward_inference_duration_seconds", "tower" => self.name)
            .record(started.elapsed().as_secs_f64());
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
        }
    }

    #[tokio::test]
    async fn each_caller_gets_its_own_row_in_order() {
        let (b, _) = spawn(config(4, 1, 100), Duration::ZERO);
        let rows = b.run_all((0..10).collect()).await.unwrap();
        let firsts: Vec<f32> = rows.iter().map(|r| r[0]).collect();
        assert_eq!(firsts, (0..10).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[tokio::test]
    async fn queued_jobs_share_a_batch_up_to_max_batch() {
        // A slow model lets jobs pile up behind the first batch.
        let (b, batches) = spawn(config(8, 0, 100), Duration::from_millis(50));
        let rows = b.run_all((0..20).collect()).await.unwrap();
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
        b.run_all(vec![1]).await.unwrap();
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
        let first = b.submit(1).unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        let second = b.submit(2).unwrap();
        drop(announcement);
        assert_eq!(first.await.unwrap().unwrap(), vec![1.0, 2.0]);
        assert_eq!(second.await.unwrap().unwrap(), vec![2.0, 2.0]);
        assert_eq!(*batches.lock().unwrap(), vec![vec![1, 2]]);

        // An announcement that never arrives costs at most max_delay.
        let (b, _) = spawn(config(32, 100, 100), Duration::ZERO);
        let _never = b.announce(1);
        let t = Instant::now();
        b.run_all(vec![7]).await.unwrap();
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
        let r0 = b.submit(0).unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let r1 = b.submit(1).unwrap();
        let r2 = b.submit(2).unwrap();
        let t = Instant::now();
        let err = b.submit(3).unwrap_err();
        assert!(t.elapsed() < Duration::from_millis(50));
        assert!(
            matches!(
                err,
                ServiceError::Overloaded {
                    tower: "fake",
                    capacity: 2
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
        let keep0 = b.submit(0).unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let gone = b.submit(1).unwrap();
        let keep2 = b.submit(2).unwrap();
        drop(gone);
        keep0.await.unwrap().unwrap();
        keep2.await.unwrap().unwrap();
        let ran: Vec<i32> = batches.lock().unwrap().concat();
        assert_eq!(ran, vec![0, 2]);
    }

    #[tokio::test]
    async fn a_failing_item_does_not_poison_its_batch() {
        let (b, _) = spawn(config(8, 0, 100), Duration::from_millis(30));
        let first = b.submit(10).unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
        let good = b.submit(1).unwrap();
        let bad = b.submit(-1).unwrap();
        let good2 = b.submit(2).unwrap();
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
        let err = b.run_all(vec![999]).await.unwrap_err();
        assert!(err.to_string().contains("panicked"), "{err}");
        assert_eq!(b.run_all(vec![5]).await.unwrap()[0][0], 5.0);
    }

    #[tokio::test]
    async fn admission_is_all_or_nothing_and_never_fits_is_invalid() {
        let (b, batches) = spawn(config(1, 0, 3), Duration::from_millis(100));
        let busy = b.submit(0).unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let queued = b.submit(1).unwrap();
        let queued2 = b.submit(11).unwrap();
        // One slot is free: a request for two is refused whole, with nothing queued.
        let err = b.run_all(vec![2, 3]).await.unwrap_err();
        assert!(matches!(err, ServiceError::Overloaded { .. }), "{err:?}");
        // More items than the queue holds can never fit: the caller must not retry.
        let err = b.run_all(vec![4, 5, 6, 7]).await.unwrap_err();
        assert!(
            matches!(&err, ServiceError::InvalidArgument(m) if m.contains("--queue-size")),
            "{err:?}"
        );
        busy.await.unwrap().unwrap();
        queued.await.unwrap().unwrap();
        queued2.await.unwrap().unwrap();
        // A reservation dropped unused gives its slots back.
        drop(b.reserve(2).unwrap());
        b.run_all(vec![8, 9, 10]).await.unwrap();
        assert_eq!(batches.lock().unwrap().concat(), vec![0, 1, 11, 8, 9, 10]);
    }
}
