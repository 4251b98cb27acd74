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

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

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
}

/// A bounded pool shared fairly by tenants. Cheap to clone.
#[derive(Debug, Clone)]
pub(crate) struct FairPool {
    capacity: u64,
    reserve: u64,
    usage: Arc<Mutex<Usage>>,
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
        self.lock().tenants.get(tenant).map_or(0, |t| t.0)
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
        if units == 0 {
            return Ok(PoolPermit {
                pool: self.clone(),
                tenant: tenant.clone(),
                units: 0,
            });
        }
        let mut usage = self.lock();
        let held = usage.tenants.get(tenant).map_or(0, |t| t.0);
        if let Some(limit) = quota
            && held + units > limit
        {
            return Err(PoolRefusal::Quota { limit });
        }
        if usage.total + units > self.capacity {
            return Err(self.refusal(&usage, tenant, weight, held));
        }
        // An empty pool admits any request it can hold, so no request that fits is refused forever.
        if usage.total > 0 && usage.total + units > self.capacity - self.reserve {
            let others = usage.tenants.keys().any(|k| k != tenant);
            let share = self.share(&usage, tenant, weight);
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
        let mut usage = self.lock();
        usage.total = usage.total.saturating_sub(units);
        if let Some(entry) = usage.tenants.get_mut(tenant) {
            entry.0 = entry.0.saturating_sub(units);
            if entry.0 == 0 {
                usage.tenants.remove(tenant);
            }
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
