//! A semaphore whose waiters are served in weighted fair order across tenants.
//!
//! The batchers' queues are fair, but a first-in, first-out stage in front of them undoes that
//! whenever it is the bottleneck: with small models, preprocessing costs more than inference, and
//! a greedy tenant's hundred queued images would take every decode worker first. So the decode
//! workers are handed out by the same self-clocked fair queuing as the batchers
//! ([`crate::engine::fair_queue`]): a free permit goes to the waiting tenant with the smallest
//! virtual finish tag.
//!
//! A permit is handed to a waiter by sending it through the waiter's channel. If that waiter has
//! gone away (its request was cancelled), the send fails and the permit goes to the next one, so
//! cancellation never loses a permit.

use std::sync::{Arc, Mutex};

use tokio::sync::oneshot;

use crate::engine::fair_queue::FairQueue;

struct State {
    free: usize,
    waiters: FairQueue<oneshot::Sender<FairPermit>>,
}

/// A counting semaphore with weighted fair waiting.
pub(super) struct FairSemaphore {
    state: Mutex<State>,
}

/// One permit of a [`FairSemaphore`]; handed to the next fair waiter when dropped.
pub(super) struct FairPermit {
    semaphore: Arc<FairSemaphore>,
}

impl FairSemaphore {
    /// A semaphore of `permits` (at least one).
    pub(super) fn new(permits: usize) -> Arc<Self> {
        Arc::new(Self {
            state: Mutex::new(State {
                free: permits.max(1),
                waiters: FairQueue::default(),
            }),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits for a permit as `tenant` of `weight`.
    pub(super) async fn acquire(self: &Arc<Self>, tenant: &Arc<str>, weight: u32) -> FairPermit {
        let rx = {
            let mut state = self.lock();
            if state.free > 0 {
                state.free -= 1;
                return FairPermit {
                    semaphore: self.clone(),
                };
            }
            let (tx, rx) = oneshot::channel();
            state.waiters.push(tenant, weight, vec![tx]);
            rx
        };
        // The sender lives in the queue until a permit is sent, and the semaphore outlives the
        // queue's senders (each permit holds it), so the channel only ends with a permit.
        rx.await.expect("a queued waiter is handed a permit")
    }

    /// Gives a permit to the next fair waiter still waiting, or back to the free count.
    fn release(self: &Arc<Self>) {
        loop {
            let next = {
                let mut state = self.lock();
                let mut out = Vec::with_capacity(1);
                state.waiters.pop(1, &mut out);
                match out.pop() {
                    Some((_, tx)) => tx,
                    None => {
                        state.free += 1;
                        return;
                    }
                }
            };
            let permit = FairPermit {
                semaphore: self.clone(),
            };
            match next.send(permit) {
                Ok(()) => return,
                // That waiter went away: hand the permit on without dropping it (which would
                // release it again, recursively).
                Err(permit) => std::mem::forget(permit),
            }
        }
    }
}

impl Drop for FairPermit {
    fn drop(&mut self) {
        self.semaphore.release();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn waiters_are_served_by_weight_not_by_arrival() {
        let sem = FairSemaphore::new(1);
        let (greedy, polite) = (Arc::<str>::from("greedy"), Arc::<str>::from("polite"));
        let held = sem.acquire(&greedy, 1).await;
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut tasks = Vec::new();
        for (i, tenant) in std::iter::repeat_n(&greedy, 8).chain([&polite]).enumerate() {
            let (sem, tenant, order) = (sem.clone(), tenant.clone(), order.clone());
            tasks.push(tokio::spawn(async move {
                let _p = sem.acquire(&tenant, 1).await;
                order.lock().unwrap().push(tenant.to_string());
            }));
            // Queue them in this order.
            tokio::time::sleep(Duration::from_millis(if i == 0 { 5 } else { 1 })).await;
        }
        drop(held);
        for t in tasks {
            t.await.unwrap();
        }
        let order = order.lock().unwrap();
        let polite_at = order.iter().position(|t| t == "polite").unwrap();
        assert!(
            polite_at <= 1,
            "the polite waiter came {polite_at}th: {order:?}"
        );
    }

    #[tokio::test]
    async fn a_cancelled_waiter_does_not_lose_the_permit() {
        let sem = FairSemaphore::new(1);
        let t = Arc::<str>::from("t");
        let held = sem.acquire(&t, 1).await;
        let gone = tokio::spawn({
            let (sem, t) = (sem.clone(), t.clone());
            async move { sem.acquire(&t, 1).await }
        });
        tokio::time::sleep(Duration::from_millis(10)).await;
        gone.abort();
        let _ = gone.await;
        drop(held);
        let again = tokio::time::timeout(Duration::from_secs(1), sem.acquire(&t, 1)).await;
        assert!(again.is_ok(), "the permit came back");
    }
}
