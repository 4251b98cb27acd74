//! Weighted fair queuing of jobs across tenants: what a batcher takes next.
//!
//! A first-in, first-out queue serves whoever sends most: 128 greedy callers put 128 jobs ahead
//! of a polite caller's one, which then waits four full batches. This queue is self-clocked fair
//! queuing (Golestani's SCFQ), the virtual-finish-time form of weighted fair queuing:
//! - each tenant (a *flow*) keeps its groups in arrival order;
//! - a group of `n` jobs arriving for a tenant of weight `w` gets the finish tag
//!   `max(V, F_last) + n / w`, where `F_last` is the tenant's previous tag and `V` the tag of the
//!   group served last (the virtual clock);
//! - the batcher always takes the group with the smallest tag, splitting a group only when it is
//!   larger than the room left in a batch (the rest keeps its tag and goes first next time).
//!
//! So under saturation each tenant gets items in proportion to its weight, whatever its number of
//! callers; a tenant that was idle starts at `V` and is served within about one batch; and it is
//! work-conserving: a tenant alone gets every batch. A flow is forgotten once it is empty and its
//! last tag has passed the clock, so the map holds only tenants with recent work.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

struct Group<J> {
    finish: f64,
    jobs: VecDeque<J>,
}

struct Flow<J> {
    last_finish: f64,
    groups: VecDeque<Group<J>>,
    /// Jobs queued in this flow.
    len: usize,
    weight: u32,
}

/// Jobs of many tenants, taken in weighted fair order.
pub(super) struct FairQueue<J> {
    clock: f64,
    flows: HashMap<Arc<str>, Flow<J>>,
    len: usize,
}

impl<J> Default for FairQueue<J> {
    fn default() -> Self {
        Self {
            clock: 0.0,
            flows: HashMap::new(),
            len: 0,
        }
    }
}

impl<J> FairQueue<J> {
    /// Jobs queued, all tenants.
    pub(super) fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is queued.
    pub(super) fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Jobs queued for `tenant`.
    pub(super) fn len_of(&self, tenant: &str) -> usize {
        self.flows.get(tenant).map_or(0, |f| f.len)
    }

    /// The sum of the weights of the tenants with queued jobs, counting `weight` for `tenant`
    /// whether or not it has any (the share it would get if it queued now).
    pub(super) fn weights_with(&self, tenant: &str, weight: u32) -> u64 {
        let others: u64 = self
            .flows
            .iter()
            .filter(|(name, f)| f.len > 0 && &***name != tenant)
            .map(|(_, f)| u64::from(f.weight.max(1)))
            .sum();
        others + u64::from(weight.max(1))
    }

    /// Queues `jobs` as one group of `tenant` (of `weight`).
    pub(super) fn push(&mut self, tenant: &Arc<str>, weight: u32, jobs: Vec<J>) {
        if jobs.is_empty() {
            return;
        }
        let n = jobs.len();
        let flow = self.flows.entry(tenant.clone()).or_insert_with(|| Flow {
            last_finish: 0.0,
            groups: VecDeque::new(),
            len: 0,
            weight,
        });
        flow.weight = weight;
        let finish = flow.last_finish.max(self.clock) + n as f64 / f64::from(weight.max(1));
        flow.last_finish = finish;
        flow.groups.push_back(Group {
            finish,
            jobs: jobs.into(),
        });
        flow.len += n;
        self.len += n;
    }

    /// Takes up to `max` jobs in fair order, with the tenant of each.
    pub(super) fn pop(&mut self, max: usize, out: &mut Vec<(Arc<str>, J)>) {
        let mut left = max;
        while left > 0 {
            let Some(name) = self
                .flows
                .iter()
                .filter_map(|(name, f)| f.groups.front().map(|g| (name, g.finish)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(name, _)| name.clone())
            else {
                break;
            };
            let flow = self.flows.get_mut(&name).expect("the flow just found");
            let group = flow.groups.front_mut().expect("a flow with a group");
            self.clock = self.clock.max(group.finish);
            let take = left.min(group.jobs.len());
            out.extend(group.jobs.drain(..take).map(|j| (name.clone(), j)));
            if group.jobs.is_empty() {
                flow.groups.pop_front();
            }
            flow.len -= take;
            self.len -= take;
            left -= take;
        }
        let clock = self.clock;
        self.flows
            .retain(|_, f| !f.groups.is_empty() || f.last_finish > clock);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn name(s: &str) -> Arc<str> {
        Arc::from(s)
    }

    fn served(q: &mut FairQueue<u32>, max: usize) -> Vec<String> {
        let mut out = Vec::new();
        q.pop(max, &mut out);
        out.into_iter().map(|(t, _)| t.to_string()).collect()
    }

    #[test]
    fn a_polite_job_rides_in_the_next_batch_behind_a_greedy_backlog() {
        let mut q = FairQueue::default();
        let (greedy, polite) = (name("greedy"), name("polite"));
        for i in 0..128 {
            q.push(&greedy, 1, vec![i]);
        }
        q.push(&polite, 1, vec![999]);
        let first = served(&mut q, 32);
        assert!(first.iter().any(|t| t == "polite"), "{first:?}");
        assert_eq!(q.len(), 128 + 1 - 32);
        assert_eq!(q.len_of("polite"), 0);
    }

    #[test]
    fn saturating_tenants_share_by_weight_whatever_their_callers() {
        let mut q = FairQueue::default();
        let (a, b) = (name("a"), name("b"));
        // a sends groups of 4 from few callers, b single jobs from many: weight 3 to 1.
        for i in 0..300 {
            q.push(&a, 3, vec![i; 4]);
        }
        for i in 0..1200 {
            q.push(&b, 1, vec![i]);
        }
        let mut counts = HashMap::new();
        for _ in 0..20 {
            for t in served(&mut q, 32) {
                *counts.entry(t).or_insert(0) += 1;
            }
        }
        let (na, nb) = (counts["a"] as f64, counts["b"] as f64);
        let share = na / (na + nb);
        assert!((share - 0.75).abs() < 0.02, "a got {share}");
    }

    #[test]
    fn a_tenant_alone_gets_every_batch_and_its_order_is_kept() {
        let mut q = FairQueue::default();
        let t = name("t");
        q.push(&t, 1, vec![1, 2, 3]);
        q.push(&t, 1, vec![4]);
        let mut out = Vec::new();
        q.pop(2, &mut out);
        q.pop(8, &mut out);
        assert_eq!(
            out.iter().map(|(_, j)| *j).collect::<Vec<_>>(),
            [1, 2, 3, 4]
        );
        assert!(q.is_empty());
        assert!(
            q.flows.len() <= 1,
            "empty flows whose tag passed are forgotten"
        );
    }

    proptest::proptest! {
        /// Whatever is pushed and popped: nothing is lost or duplicated, each tenant's jobs come
        /// out in the order they went in, and no pop returns more than asked.
        #[test]
        fn jobs_are_conserved_and_each_tenant_keeps_its_order(
            ops in proptest::collection::vec((0usize..3, 1u32..4, 0usize..6, 0usize..8), 1..100),
        ) {
            let mut q = FairQueue::default();
            let names: Vec<Arc<str>> = (0..3).map(|i| name(&format!("t{i}"))).collect();
            let mut next = [0u32; 3];
            let mut seen = [0u32; 3];
            let mut pushed = 0usize;
            let mut popped = 0usize;
            for (tenant, weight, n, take) in ops {
                let jobs: Vec<(usize, u32)> = (0..n).map(|_| { next[tenant] += 1; (tenant, next[tenant]) }).collect();
                pushed += jobs.len();
                q.push(&names[tenant], weight, jobs);
                let mut out = Vec::new();
                q.pop(take, &mut out);
                proptest::prop_assert!(out.len() <= take);
                for (t, (owner, seq)) in out {
                    proptest::prop_assert_eq!(&*t, &*names[owner]);
                    seen[owner] += 1;
                    proptest::prop_assert_eq!(seq, seen[owner], "per-tenant FIFO");
                    popped += 1;
                }
                proptest::prop_assert_eq!(q.len(), pushed - popped);
            }
        }
    }
}
