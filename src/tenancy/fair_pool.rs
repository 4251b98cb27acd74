//! Fair admission to a bounded resource (concurrent requests, queue slots, request bytes).
//!
//! First come, first served lets the first greedy job hold a whole pool, so a polite job is
//! refused for a burst that is not its own. A [`FairPool`] keeps the pool's hard bound, and splits
//! it in two:
//! - the first `capacity - reserve` units go to whoever asks (work-conserving: a tenant alone
//!   gets them all, which is far more than it needs to keep the model busy);
//! - the last `reserve` units (`--fair-reserve`, a quarter by default) go only to a tenant that
//!   stays within its weighted fair share, `capacity * weight / sum of weights` over the tenants
//!   holding units now (itself included), and only while another tenant holds units: a tenant
//!   alone never takes the reserve, so one is always there for the next tenant to arrive (but an
//!   empty pool admits any one request it can hold, so no request that fits is refused forever).
//!
//! So a tenant over its share is refused (`TENANT_OVER_SHARE`) before one within its share, and a
//! polite tenant is refused only when the tenants within their shares together need more than
//! the reserve. Kubernetes' API Priority and Fairness does the same job with queues per flow and
//! shuffle sharding; here the pools are small and the tenants few, so exact per-tenant counts
//! take their place. Usage counts are exact: a [`PoolPermit`] gives its units back when dropped.
//!
//! A pool may also have a [`WaitLine`] (the request slots have one): then a request that finds
//! the pool full waits, as in API Priority and Fairness, instead of being refused, and the pool
//! keeps no reserve. Each unit given back goes to the waiter whose tenant holds the least for its
//! weight (`(held + units) / weight`, the earliest first among equals), so a tenant that holds
//! nothing is served at the next release, however many a greedy tenant has waiting, and a tenant
//! alone fills the whole pool. The line is bounded twice: its places are a fair pool of their
//! own, with the reserve (so a greedy tenant cannot fill it), and a waiter gives up after the
//! line's longest wait, refused as for a full pool.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

/// Why a pool refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PoolRefusal {
    /// The pool is full for everyone.
    Full {
        /// The pool's capacity.
        capacity: u64,
    },
    /// The tenant holds more than its fair share while others wait.
    OverShare {
        /// Units the tenant holds.
        held: u64,
        /// Its fair share now.
        share: u64,
    },
    /// More than the tenant's own quota of this pool.
    Quota {
        /// The quota.
        limit: u64,
    },
}

#[derive(Debug, Default)]
struct Usage {
    total: u64,
    /// Per tenant: units held and weight.
    tenants: HashMap<Arc<str>, (u64, u32)>,
    /// Requests waiting for units, in arrival order (with a [`WaitLine`] only).
    waiters: Vec<Waiter>,
    /// The id of the next waiter.
    next_waiter: u64,
}

impl Usage {
    fn held(&self, tenant: &str) -> u64 {
        self.tenants.get(tenant).map_or(0, |t| t.0)
    }
}

/// One request waiting for units of a full pool.
#[derive(Debug)]
struct Waiter {
    id: u64,
    tenant: Arc<str>,
    weight: u32,
    quota: Option<u64>,
    units: u64,
    grant: oneshot::Sender<PoolPermit>,
}

/// How many may wait for a full pool, and for how long (`--max-waiting-requests`,
/// `--admission-wait`).
#[derive(Debug, Clone)]
pub(crate) struct WaitLine {
    /// One unit per waiter, shared fairly (with the reserve) so no tenant fills the line.
    places: FairPool,
    /// The longest a waiter waits before it is refused as for a full pool.
    longest: Duration,
    /// Requests waiting now.
    waiting: metrics::Gauge,
}

impl WaitLine {
    /// At most `places` waiters, the last `fair_reserve` of the places for tenants within their
    /// share, each waiting at most `longest`; `waiting` counts them.
    pub(crate) fn new(
        places: u64,
        fair_reserve: f64,
        longest: Duration,
        waiting: metrics::Gauge,
    ) -> Self {
        Self {
            places: FairPool::new(places, fair_reserve),
            longest,
            waiting,
        }
    }
}

/// A bounded pool shared fairly by tenants. Cheap to clone.
#[derive(Debug, Clone)]
pub(crate) struct FairPool {
    capacity: u64,
    reserve: u64,
    usage: Arc<Mutex<Usage>>,
    line: Option<Arc<WaitLine>>,
}

/// Units a request was given by [`FairPool::acquire`], and how long it waited for them.
#[derive(Debug)]
pub(crate) struct Admitted {
    /// The units.
    pub permit: PoolPermit,
    /// Time spent in the pool's wait line (zero when the units were free).
    pub waited: Duration,
}

/// A waiter's stay in the line: it leaves when this drops, served or not (its caller may have
/// gone away mid-wait), and the waiting gauge counts it down.
struct LeaveLine<'a> {
    pool: &'a FairPool,
    line: &'a WaitLine,
    id: u64,
}

impl Drop for LeaveLine<'_> {
    fn drop(&mut self) {
        self.line.waiting.decrement(1.0);
        let mut usage = self.pool.lock();
        usage.waiters.retain(|w| w.id != self.id);
    }
}

/// Units taken from a [`FairPool`] by one tenant; given back when dropped.
#[derive(Debug)]
pub(crate) struct PoolPermit {
    pool: FairPool,
    tenant: Arc<str>,
    units: u64,
}

impl FairPool {
    /// A pool of `capacity` units whose last `reserve_fraction` (0 to 1) is kept for tenants
    /// within their fair share.
    pub(crate) fn new(capacity: u64, reserve_fraction: f64) -> Self {
        let capacity = capacity.max(1);
        let reserve = ((capacity as f64) * reserve_fraction.clamp(0.0, 1.0)).round() as u64;
        Self {
            capacity,
            reserve: reserve.min(capacity),
            usage: Arc::new(Mutex::new(Usage::default())),
            line: None,
        }
    }

    /// A pool of `capacity` units where a request that finds it full waits in `line`, served in
    /// fair order as units come back; it keeps no reserve (the fair order takes its place).
    pub(crate) fn with_line(capacity: u64, line: WaitLine) -> Self {
        Self {
            line: Some(Arc::new(line)),
            ..Self::new(capacity, 0.0)
        }
    }

    /// The pool's capacity.
    pub(crate) fn capacity(&self) -> u64 {
        self.capacity
    }

    /// Units in use.
    #[cfg(test)]
    fn used(&self) -> u64 {
        self.lock().total
    }

    /// Units `tenant` holds.
    #[cfg(test)]
    fn held_by(&self, tenant: &str) -> u64 {
        self.lock().held(tenant)
    }

    /// Requests in the wait line.
    #[cfg(test)]
    fn waiting(&self) -> usize {
        self.lock().waiters.len()
    }

    /// `tenant`'s weighted fair share of the pool among the tenants holding units now.
    pub(crate) fn share_of(&self, tenant: &str, weight: u32) -> f64 {
        let usage = self.lock();
        let mut sum = u64::from(weight.max(1));
        for (name, &(_, w)) in &usage.tenants {
            if &**name != tenant {
                sum += u64::from(w.max(1));
            }
        }
        f64::from(weight.max(1)) / sum as f64
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Usage> {
        self.usage.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes `units` for `tenant` (of `weight`, with an optional own `quota` of this pool), or
    /// says why not. Never blocks.
    pub(crate) fn try_acquire(
        &self,
        tenant: &Arc<str>,
        weight: u32,
        quota: Option<u64>,
        units: u64,
    ) -> Result<PoolPermit, PoolRefusal> {
        let mut usage = self.lock();
        self.acquire_locked(&mut usage, tenant, weight, quota, units)
    }

    fn acquire_locked(
        &self,
        usage: &mut Usage,
        tenant: &Arc<str>,
        weight: u32,
        quota: Option<u64>,
        units: u64,
    ) -> Result<PoolPermit, PoolRefusal> {
        if units == 0 {
            return Ok(PoolPermit {
                pool: self.clone(),
                tenant: tenant.clone(),
                units: 0,
            });
        }
        let held = usage.held(tenant);
        if let Some(limit) = quota
            && held + units > limit
        {
            return Err(PoolRefusal::Quota { limit });
        }
        if usage.total + units > self.capacity {
            return Err(self.refusal(usage, tenant, weight, held));
        }
        // An empty pool admits any request it can hold, so no request that fits is refused forever.
        if usage.total > 0 && usage.total + units > self.capacity - self.reserve {
            let others = usage.tenants.keys().any(|k| k != tenant);
            let share = self.share(usage, tenant, weight);
            // Alone, a tenant is refused as for a full pool: nobody else waits on it.
            if !others {
                return Err(PoolRefusal::Full {
                    capacity: self.capacity,
                });
            }
            if held + units > share {
                return Err(PoolRefusal::OverShare { held, share });
            }
        }
        usage.total += units;
        let entry = usage.tenants.entry(tenant.clone()).or_insert((0, weight));
        entry.0 += units;
        entry.1 = weight;
        Ok(PoolPermit {
            pool: self.clone(),
            tenant: tenant.clone(),
            units,
        })
    }

    /// Takes `units` for `tenant` as [`FairPool::try_acquire`] does, but where the pool has a
    /// [`WaitLine`] and is full (or others wait already), waits in it for units to come back.
    /// Refused at once for a quota, for a line with no place for the tenant, or for more units
    /// than the pool holds; refused as for a full pool when the line's longest wait passes.
    pub(crate) async fn acquire(
        &self,
        tenant: &Arc<str>,
        weight: u32,
        quota: Option<u64>,
        units: u64,
    ) -> Result<Admitted, PoolRefusal> {
        let Some(line) = self.line.clone() else {
            let permit = self.try_acquire(tenant, weight, quota, units)?;
            return Ok(Admitted {
                permit,
                waited: Duration::ZERO,
            });
        };
        let (granted, id, _place, grants) = {
            let mut usage = self.lock();
            // Nobody waits ahead: the units may be free now.
            if usage.waiters.is_empty() {
                match self.acquire_locked(&mut usage, tenant, weight, quota, units) {
                    Ok(permit) => {
                        return Ok(Admitted {
                            permit,
                            waited: Duration::ZERO,
                        });
                    }
                    Err(refusal @ PoolRefusal::Quota { .. }) => return Err(refusal),
                    Err(_) => {}
                }
            } else if let Some(limit) = quota
                && usage.held(tenant) + units > limit
            {
                return Err(PoolRefusal::Quota { limit });
            }
            let refusal = self.refusal(&usage, tenant, weight, usage.held(tenant));
            if units > self.capacity {
                return Err(refusal);
            }
            let place = line
                .places
                .try_acquire(tenant, weight, None, 1)
                .map_err(|_| refusal)?;
            let (grant, granted) = oneshot::channel();
            let id = usage.next_waiter;
            usage.next_waiter += 1;
            usage.waiters.push(Waiter {
                id,
                tenant: tenant.clone(),
                weight,
                quota,
                units,
                grant,
            });
            // Units may be free (a waiter ahead needs more than there are): serve in fair order.
            let grants = self.dispatch(&mut usage);
            (granted, id, place, grants)
        };
        for (grant, permit) in grants {
            let _ = grant.send(permit);
        }
        line.waiting.increment(1.0);
        let leave = LeaveLine {
            pool: self,
            line: &line,
            id,
        };
        let started = Instant::now();
        let outcome = tokio::time::timeout(line.longest, granted).await;
        drop(leave);
        match outcome {
            Ok(Ok(permit)) => Ok(Admitted {
                permit,
                waited: started.elapsed(),
            }),
            _ => Err(PoolRefusal::Full {
                capacity: self.capacity,
            }),
        }
    }

    /// Gives free units to waiters, the tenant holding least for its weight first; returns the
    /// grants to send once the lock is let go.
    fn dispatch(&self, usage: &mut Usage) -> Vec<(oneshot::Sender<PoolPermit>, PoolPermit)> {
        let mut grants = Vec::new();
        loop {
            let free = self.capacity - usage.total;
            let best = usage
                .waiters
                .iter()
                .enumerate()
                .filter(|(_, w)| {
                    let held = usage.held(&w.tenant);
                    w.units <= free && w.quota.is_none_or(|q| held + w.units <= q)
                })
                .min_by(|(_, a), (_, b)| {
                    // (held + units) / weight, compared without division; then arrival order.
                    let need = |w: &Waiter| u128::from(usage.held(&w.tenant) + w.units);
                    (need(a) * u128::from(b.weight.max(1)))
                        .cmp(&(need(b) * u128::from(a.weight.max(1))))
                        .then(a.id.cmp(&b.id))
                })
                .map(|(i, _)| i);
            let Some(i) = best else { break };
            let waiter = usage.waiters.remove(i);
            if waiter.grant.is_closed() {
                continue;
            }
            usage.total += waiter.units;
            let entry = usage
                .tenants
                .entry(waiter.tenant.clone())
                .or_insert((0, waiter.weight));
            entry.0 += waiter.units;
            entry.1 = waiter.weight;
            let permit = PoolPermit {
                pool: self.clone(),
                tenant: waiter.tenant,
                units: waiter.units,
            };
            grants.push((waiter.grant, permit));
        }
        grants
    }

    fn share(&self, usage: &Usage, tenant: &Arc<str>, weight: u32) -> u64 {
        let mut sum = u64::from(weight.max(1));
        for (name, &(_, w)) in &usage.tenants {
            if name != tenant {
                sum += u64::from(w.max(1));
            }
        }
        self.capacity * u64::from(weight.max(1)) / sum
    }

    /// A full pool refuses the tenants over their share as over share, the others as full.
    fn refusal(&self, usage: &Usage, tenant: &Arc<str>, weight: u32, held: u64) -> PoolRefusal {
        let share = self.share(usage, tenant, weight);
        let others = usage.tenants.keys().any(|k| k != tenant);
        if others && held > share {
            PoolRefusal::OverShare { held, share }
        } else {
            PoolRefusal::Full {
                capacity: self.capacity,
            }
        }
    }

    fn release(&self, tenant: &Arc<str>, units: u64) {
        if units == 0 {
            return;
        }
        let grants = {
            let mut usage = self.lock();
            usage.total = usage.total.saturating_sub(units);
            if let Some(entry) = usage.tenants.get_mut(tenant) {
                entry.0 = entry.0.saturating_sub(units);
                if entry.0 == 0 {
                    usage.tenants.remove(tenant);
                }
            }
            self.dispatch(&mut usage)
        };
        // A waiter that left just now hands its units straight back (the permit drops here).
        for (grant, permit) in grants {
            let _ = grant.send(permit);
        }
    }
}

impl PoolPermit {
    /// Units held.
    pub(crate) fn units(&self) -> u64 {
        self.units
    }

    /// Splits off `units` into a permit of their own (for a queue job that leaves on its own).
    pub(crate) fn split(&mut self, units: u64) -> PoolPermit {
        let units = units.min(self.units);
        self.units -= units;
        PoolPermit {
            pool: self.pool.clone(),
            tenant: self.tenant.clone(),
            units,
        }
    }

    /// Whether `other` was taken from the same pool by the same tenant (so it can be merged).
    pub(crate) fn same_pool(&self, other: &PoolPermit) -> bool {
        Arc::ptr_eq(&self.pool.usage, &other.pool.usage) && self.tenant == other.tenant
    }

    /// Adds another permit of the same pool and tenant to this one.
    pub(crate) fn merge(&mut self, mut other: PoolPermit) {
        debug_assert!(Arc::ptr_eq(&self.pool.usage, &other.pool.usage));
        self.units += std::mem::take(&mut other.units);
    }
}

impl Drop for PoolPermit {
    fn drop(&mut self) {
        self.pool.release(&self.tenant, self.units);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn name(s: &str) -> Arc<str> {
        Arc::from(s)
    }

    #[test]
    fn a_tenant_alone_gets_all_but_the_reserve_and_everything_comes_back() {
        let pool = FairPool::new(100, 0.25);
        let greedy = name("greedy");
        let held: Vec<_> = (0..75)
            .map(|_| pool.try_acquire(&greedy, 1, None, 1).unwrap())
            .collect();
        assert_eq!(
            pool.try_acquire(&greedy, 1, None, 1).unwrap_err(),
            PoolRefusal::Full { capacity: 100 },
            "alone, the reserve is refused as a full pool"
        );
        assert!(
            pool.try_acquire(&greedy, 1, None, 0).is_ok(),
            "nothing is always free"
        );
        drop(held);
        assert_eq!(pool.used(), 0);
        assert_eq!(pool.held_by("greedy"), 0);
    }

    #[test]
    fn a_polite_tenant_gets_the_reserve_while_the_greedy_one_is_refused() {
        let pool = FairPool::new(100, 0.25);
        let (greedy, polite) = (name("greedy"), name("polite"));
        let _g = pool.try_acquire(&greedy, 1, None, 75).unwrap();
        let p = pool.try_acquire(&polite, 1, None, 10).unwrap();
        assert!(matches!(
            pool.try_acquire(&greedy, 1, None, 1),
            Err(PoolRefusal::OverShare {
                held: 75,
                share: 50
            })
        ));
        assert_eq!(p.units(), 10);
        // Up to its share, and the hard bound, the polite tenant is served.
        let _p2 = pool.try_acquire(&polite, 1, None, 15).unwrap();
        assert_eq!(
            pool.try_acquire(&polite, 1, None, 1).unwrap_err(),
            PoolRefusal::Full { capacity: 100 }
        );
    }

    #[test]
    fn weights_scale_the_share_and_quotas_bind_first() {
        let pool = FairPool::new(100, 0.5);
        let (a, b) = (name("a"), name("b"));
        let _b = pool.try_acquire(&b, 1, None, 10).unwrap();
        // Weight 3 against 1: a's share is 75.
        let _a = pool.try_acquire(&a, 3, None, 75).unwrap();
        assert!(matches!(
            pool.try_acquire(&a, 3, None, 1),
            Err(PoolRefusal::OverShare { share: 75, .. })
        ));
        assert_eq!(
            pool.try_acquire(&b, 1, Some(10), 1).unwrap_err(),
            PoolRefusal::Quota { limit: 10 }
        );
        assert!((pool.share_of("b", 1) - 0.25).abs() < 1e-9);
    }

    #[test]
    fn split_permits_give_back_their_own_units() {
        let pool = FairPool::new(10, 0.0);
        let t = name("t");
        let mut whole = pool.try_acquire(&t, 1, None, 4).unwrap();
        let one = whole.split(1);
        drop(one);
        assert_eq!(pool.used(), 3);
        let more = pool.try_acquire(&t, 1, None, 2).unwrap();
        whole.merge(more);
        assert_eq!(whole.units(), 5);
        drop(whole);
        assert_eq!(pool.used(), 0);
    }

    fn lined(capacity: u64, places: u64, longest_ms: u64) -> FairPool {
        let line = WaitLine::new(
            places,
            0.25,
            Duration::from_millis(longest_ms),
            metrics::gauge!("test_waiting"),
        );
        FairPool::with_line(capacity, line)
    }

    /// Waits until `pool` has `n` waiters (the spawned tasks have queued).
    async fn until_waiting(pool: &FairPool, n: usize) {
        for _ in 0..1000 {
            if pool.waiting() == n {
                return;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        panic!("{} waiting, expected {n}", pool.waiting());
    }

    #[tokio::test]
    async fn with_a_line_a_tenant_alone_fills_the_pool_and_waits_for_a_unit_to_come_back() {
        let pool = lined(4, 8, 5_000);
        let greedy = name("greedy");
        let mut held = Vec::new();
        for _ in 0..4 {
            let a = pool.acquire(&greedy, 1, None, 1).await.unwrap();
            assert_eq!(a.waited, Duration::ZERO, "free units are given at once");
            held.push(a.permit);
        }
        let waiter = tokio::spawn({
            let (pool, greedy) = (pool.clone(), greedy.clone());
            async move { pool.acquire(&greedy, 1, None, 1).await }
        });
        until_waiting(&pool, 1).await;
        held.pop();
        let admitted = waiter.await.unwrap().expect("served when a unit came back");
        assert!(admitted.waited > Duration::ZERO);
        assert_eq!(pool.used(), 4);
        drop(admitted);
        drop(held);
        assert_eq!(pool.used(), 0);
    }

    #[tokio::test]
    async fn the_waiting_tenant_that_holds_least_for_its_weight_is_served_first() {
        let pool = lined(4, 64, 5_000);
        let (greedy, polite) = (name("greedy"), name("polite"));
        let mut held: Vec<_> = Vec::new();
        for _ in 0..4 {
            held.push(pool.acquire(&greedy, 1, None, 1).await.unwrap().permit);
        }
        let spawn = |tenant: &Arc<str>| {
            let (pool, tenant) = (pool.clone(), tenant.clone());
            tokio::spawn(async move { pool.acquire(&tenant, 1, None, 1).await.map(|a| a.permit) })
        };
        let greedy_waiters: Vec<_> = (0..3).map(|_| spawn(&greedy)).collect();
        until_waiting(&pool, 3).await;
        let polite_waiter = spawn(&polite);
        until_waiting(&pool, 4).await;
        held.pop();
        let polite_permit = polite_waiter
            .await
            .unwrap()
            .expect("the polite tenant first");
        assert_eq!(pool.held_by("polite"), 1);
        assert_eq!(pool.waiting(), 3, "the greedy waiters still wait");
        drop(polite_permit);
        let first = greedy_waiters.into_iter().next().unwrap();
        assert!(
            first.await.unwrap().is_ok(),
            "then the earliest greedy waiter"
        );
    }

    #[tokio::test]
    async fn weights_order_the_line() {
        let pool = lined(4, 64, 5_000);
        let (a, b) = (name("a"), name("b"));
        let mut held = vec![
            pool.acquire(&a, 3, None, 3).await.unwrap().permit,
            pool.acquire(&b, 1, None, 1).await.unwrap().permit,
        ];
        let b_waits = tokio::spawn({
            let (pool, b) = (pool.clone(), b.clone());
            async move { pool.acquire(&b, 1, None, 1).await.map(|x| x.permit) }
        });
        until_waiting(&pool, 1).await;
        let a_waits = tokio::spawn({
            let (pool, a) = (pool.clone(), a.clone());
            async move { pool.acquire(&a, 3, None, 1).await.map(|x| x.permit) }
        });
        until_waiting(&pool, 2).await;
        // a would hold 4 for weight 3, b 2 for weight 1: a first although b came first.
        drop(held[0].split(1));
        let a_permit = a_waits.await.unwrap().unwrap();
        assert_eq!(pool.held_by("a"), 3);
        drop((a_permit, held));
        assert!(b_waits.await.unwrap().is_ok());
    }

    #[tokio::test]
    async fn the_line_is_bounded_fairly_and_a_waiter_gives_up_after_the_longest_wait() {
        // 4 places, a quarter kept for tenants within their share: a tenant alone takes 3.
        let pool = lined(1, 4, 200);
        let (greedy, polite) = (name("greedy"), name("polite"));
        let _running = pool.acquire(&greedy, 1, None, 1).await.unwrap();
        let waiters: Vec<_> = (0..3)
            .map(|_| {
                let (pool, greedy) = (pool.clone(), greedy.clone());
                tokio::spawn(async move { pool.acquire(&greedy, 1, None, 1).await.map(|_| ()) })
            })
            .collect();
        until_waiting(&pool, 3).await;
        assert_eq!(
            pool.acquire(&greedy, 1, None, 1).await.unwrap_err(),
            PoolRefusal::Full { capacity: 1 },
            "alone, the greedy tenant is refused the reserved place"
        );
        let polite_waits = {
            let (pool, polite) = (pool.clone(), polite.clone());
            tokio::spawn(async move { pool.acquire(&polite, 1, None, 1).await.map(|_| ()) })
        };
        until_waiting(&pool, 4).await;
        for w in waiters {
            assert_eq!(
                w.await.unwrap().unwrap_err(),
                PoolRefusal::Full { capacity: 1 },
                "refused as for a full pool after the longest wait"
            );
        }
        assert!(polite_waits.await.unwrap().is_err());
        assert_eq!(pool.waiting(), 0);
    }

    #[tokio::test]
    async fn a_waiter_whose_caller_leaves_gives_its_place_and_its_unit_to_the_next() {
        let pool = lined(1, 8, 5_000);
        let t = name("t");
        let running = pool.acquire(&t, 1, None, 1).await.unwrap();
        let gone = {
            let (pool, t) = (pool.clone(), t.clone());
            tokio::spawn(async move { pool.acquire(&t, 1, None, 1).await.map(|_| ()) })
        };
        until_waiting(&pool, 1).await;
        gone.abort();
        until_waiting(&pool, 0).await;
        let next = {
            let (pool, t) = (pool.clone(), t.clone());
            tokio::spawn(async move { pool.acquire(&t, 1, None, 1).await.map(|a| a.permit) })
        };
        until_waiting(&pool, 1).await;
        drop(running);
        let permit = next.await.unwrap().unwrap();
        assert_eq!(pool.used(), 1);
        drop(permit);
        assert_eq!(pool.used(), 0);
    }

    #[tokio::test]
    async fn a_quota_is_refused_at_once_even_with_a_line() {
        let pool = lined(4, 8, 5_000);
        let t = name("t");
        let _one = pool.acquire(&t, 1, Some(1), 1).await.unwrap();
        assert_eq!(
            pool.acquire(&t, 1, Some(1), 1).await.unwrap_err(),
            PoolRefusal::Quota { limit: 1 }
        );
    }

    /// Many callers of several tenants, some leaving while they wait: the pool never holds more
    /// than its capacity, and every unit and place comes back.
    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn units_and_places_are_conserved_under_churn() {
        let pool = lined(8, 32, 2_000);
        let tasks: Vec<_> = (0..400u64)
            .map(|i| {
                let pool = pool.clone();
                let tenant = name(&format!("t{}", i % 5));
                tokio::spawn(async move {
                    let call = async {
                        if let Ok(a) = pool.acquire(&tenant, 1 + (i % 3) as u32, None, 1).await {
                            assert!(pool.used() <= 8);
                            tokio::time::sleep(Duration::from_micros(200 * (i % 7))).await;
                            drop(a);
                        }
                    };
                    // Every third caller gives up early.
                    let _ = tokio::time::timeout(Duration::from_millis(1 + i % 3 * 50), call).await;
                })
            })
            .collect();
        for t in tasks {
            t.await.unwrap();
        }
        assert_eq!(pool.used(), 0);
        assert_eq!(pool.waiting(), 0);
        let line = pool.line.as_ref().unwrap();
        assert_eq!(line.places.used(), 0);
    }

    proptest::proptest! {
        /// Whatever tenants ask and release, in any order: the pool never holds more than its
        /// capacity, a tenant with its own quota never more than the quota, and every unit
        /// comes back.
        #[test]
        fn usage_is_bounded_and_conserved(
            capacity in 1u64..200,
            reserve in 0.0f64..0.9,
            steps in proptest::collection::vec((0usize..4, 1u32..4, 0u64..40, proptest::bool::ANY), 1..200),
        ) {
            let pool = FairPool::new(capacity, reserve);
            let names: Vec<Arc<str>> = (0..4).map(|i| name(&format!("t{i}"))).collect();
            let mut held: Vec<PoolPermit> = Vec::new();
            for (tenant, weight, units, release) in steps {
                if release && !held.is_empty() {
                    held.remove(units as usize % held.len());
                } else if let Ok(p) = pool.try_acquire(&names[tenant], weight, Some(30), units) {
                    held.push(p);
                }
                proptest::prop_assert!(pool.used() <= capacity);
                for n in &names {
                    proptest::prop_assert!(pool.held_by(n) <= 30);
                }
                let sum: u64 = held.iter().map(|p| p.units()).sum();
                proptest::prop_assert_eq!(sum, pool.used());
            }
            drop(held);
            proptest::prop_assert_eq!(pool.used(), 0);
        }
    }
}
