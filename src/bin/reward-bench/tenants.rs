//! `reward-bench --tenants greedy:64,polite:1`: one server shared by several training jobs.
//!
//! Each tenant is a set of single-image `Similarity` callers with its own API key (so
//! `--weights` can weigh it). In every round the benchmark runs each tenant alone, then all of
//! them together, on one server, and (with `--baseline-binary`) the first tenant alone on both the
//! server under test and the baseline, interleaved. It reports per tenant: throughput, p50/p99 of
//! the calls that succeeded, and the share of calls refused; and the targets of a fair server:
//! no refusal of the smallest tenant, its p50 within its p50 alone plus two full-batch times (a
//! full batch's time is `max_batch` over the largest tenant's throughput alone), the largest
//! tenant's throughput at least 95% of alone, and weighted shares of throughput.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::proto::reward_service_client::RewardServiceClient;
use tonic_types::StatusExt;

use crate::loadgen::{BenchConfig, caller_request, histogram, median, serve_with};

/// One tenant of the benchmark.
#[derive(Debug, Clone)]
pub struct TenantLoad {
    /// Its name (and key-file tenant).
    pub name: String,
    /// Concurrent callers.
    pub callers: usize,
    /// Its weight in the key file.
    pub weight: u32,
}

/// Parses `name:callers,...` and `name:weight,...` into tenants.
pub fn parse(tenants: &str, weights: Option<&str>) -> anyhow::Result<Vec<TenantLoad>> {
    let pairs = |text: &str, what: &str| -> anyhow::Result<Vec<(String, u32)>> {
        text.split(',')
            .map(|item| {
                let (name, n) = item
                    .split_once(':')
                    .ok_or_else(|| anyhow::anyhow!("--{what} item {item:?} is not name:number"))?;
                let n: u32 = n.parse().ok().filter(|&n| n > 0).ok_or_else(|| {
                    anyhow::anyhow!("--{what} item {item:?}: {n:?} is not a whole number from 1")
                })?;
                Ok((name.to_string(), n))
            })
            .collect()
    };
    let mut out: Vec<TenantLoad> = pairs(tenants, "tenants")?
        .into_iter()
        .map(|(name, callers)| TenantLoad {
            name,
            callers: callers as usize,
            weight: 1,
        })
        .collect();
    if let Some(w) = weights {
        for (name, weight) in pairs(w, "weights")? {
            let t = out.iter_mut().find(|t| t.name == name).ok_or_else(|| {
                anyhow::anyhow!("--weights names {name:?}, which --tenants does not")
            })?;
            t.weight = weight;
        }
    }
    Ok(out)
}

/// What one tenant saw in one window.
#[derive(Debug, Clone, Default)]
pub struct TenantRun {
    /// Images per second answered.
    pub items_per_second: f64,
    /// Median latency of the calls that succeeded, ms.
    pub p50_ms: f64,
    /// 99th percentile latency of the calls that succeeded, ms.
    pub p99_ms: f64,
    /// Calls made.
    pub calls: u64,
    /// Calls refused (RESOURCE_EXHAUSTED or DEADLINE_EXCEEDED).
    pub refused: u64,
    /// Of those, refused at once because the deadline was shorter than the estimated wait.
    pub too_short: u64,
    /// Of those, admitted but past their deadline anyway (the estimate was optimistic).
    pub missed: u64,
}

/// Medians over rounds.
#[derive(Debug, Clone)]
pub struct TenantsReport {
    /// The tenants, in order.
    pub tenants: Vec<TenantLoad>,
    /// Per tenant: alone, and together.
    pub alone: Vec<TenantRun>,
    /// Per tenant, all running together.
    pub together: Vec<TenantRun>,
    /// The first tenant alone on the baseline binary and on the server under test, if asked.
    pub baseline: Option<(TenantRun, TenantRun)>,
    /// The server's --max-batch.
    pub max_batch: usize,
    /// Rounds run.
    pub rounds: usize,
    /// Every call's deadline, if one was set.
    pub call_deadline: Option<Duration>,
}

fn median_runs(runs: &[TenantRun]) -> TenantRun {
    TenantRun {
        items_per_second: median(runs.iter().map(|r| r.items_per_second).collect()),
        p50_ms: median(runs.iter().map(|r| r.p50_ms).collect()),
        p99_ms: median(runs.iter().map(|r| r.p99_ms).collect()),
        calls: runs.iter().map(|r| r.calls).sum::<u64>() / runs.len() as u64,
        refused: runs.iter().map(|r| r.refused).sum::<u64>() / runs.len() as u64,
        too_short: runs.iter().map(|r| r.too_short).sum::<u64>() / runs.len() as u64,
        missed: runs.iter().map(|r| r.missed).sum::<u64>() / runs.len() as u64,
    }
}

/// Runs `active` tenants' callers against `addr` for `seconds` (after a warm-up); one result per
/// active tenant.
async fn window(
    addr: &str,
    tenants: &[(usize, &TenantLoad)],
    keyed: bool,
    seconds: f64,
    call_deadline: Option<Duration>,
) -> anyhow::Result<Vec<TenantRun>> {
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?;
    let warmup = Duration::from_secs(1);
    let started = Instant::now() + warmup;
    let deadline = started + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for &(index, tenant) in tenants {
        for caller in 0..tenant.callers {
            let mut client = RewardServiceClient::new(endpoint.connect().await?);
            let key = format!("bench-key-{index}");
            tasks.push((
                index,
                tokio::spawn(async move {
                    let request = caller_request((index * 1000 + caller) as u32);
                    let mut h = histogram();
                    let (mut share, mut calls, mut refused) = (0.0f64, 0u64, 0u64);
                    let (mut too_short, mut missed) = (0u64, 0u64);
                    loop {
                        let t = Instant::now();
                        if t >= deadline {
                            break;
                        }
                        let mut r = tonic::Request::new(request.clone());
                        if let Some(d) = call_deadline {
                            r.set_timeout(d);
                        }
                        if keyed {
                            r.metadata_mut()
                                .insert("authorization", format!("Bearer {key}").parse()?);
                        }
                        let outcome = client.similarity(r).await;
                        let end = Instant::now();
                        let counted = t >= started;
                        match outcome {
                            Ok(_) => {
                                let inside =
                                    end.min(deadline).saturating_duration_since(t.max(started));
                                share += inside.as_secs_f64()
                                    / end.duration_since(t).as_secs_f64().max(1e-9);
                                if counted {
                                    h.record(end.duration_since(t).as_micros().max(1) as u64)
                                        .ok();
                                }
                            }
                            Err(s)
                                if matches!(
                                    s.code(),
                                    tonic::Code::ResourceExhausted | tonic::Code::DeadlineExceeded
                                ) =>
                            {
                                refused += u64::from(counted);
                                if s.code() == tonic::Code::DeadlineExceeded {
                                    let reason = s
                                        .get_error_details()
                                        .error_info()
                                        .map(|i| i.reason.clone());
                                    if reason.as_deref() == Some("DEADLINE_TOO_SHORT") {
                                        too_short += u64::from(counted);
                                    } else {
                                        missed += u64::from(counted);
                                    }
                                }
                                // A well-behaved sweep honours RetryInfo.
                                let delay = s
                                    .get_error_details()
                                    .retry_info()
                                    .and_then(|r| r.retry_delay)
                                    .unwrap_or(Duration::from_millis(5));
                                tokio::time::sleep(delay.min(Duration::from_millis(200))).await;
                            }
                            // The client's own timer ended the call first: past its deadline.
                            Err(s)
                                if call_deadline.is_some()
                                    && s.code() == tonic::Code::Cancelled =>
                            {
                                refused += u64::from(counted);
                                missed += u64::from(counted);
                            }
                            Err(s) => anyhow::bail!("a call failed: {s}"),
                        }
                        calls += u64::from(counted);
                    }
                    Ok::<_, anyhow::Error>((h, share, calls, refused, too_short, missed))
                }),
            ));
        }
    }
    let mut per: Vec<(Histogram<u64>, f64, u64, u64, u64, u64)> = tenants
        .iter()
        .map(|_| (histogram(), 0.0, 0, 0, 0, 0))
        .collect();
    for (index, task) in tasks {
        let slot = tenants
            .iter()
            .position(|(i, _)| *i == index)
            .expect("an active tenant");
        let (h, share, calls, refused, too_short, missed) = task.await??;
        per[slot].0.add(h).ok();
        per[slot].1 += share;
        per[slot].2 += calls;
        per[slot].3 += refused;
        per[slot].4 += too_short;
        per[slot].5 += missed;
    }
    let elapsed = deadline.saturating_duration_since(started).as_secs_f64();
    Ok(per
        .into_iter()
        .map(|(h, share, calls, refused, too_short, missed)| TenantRun {
            items_per_second: share / elapsed,
            p50_ms: h.value_at_quantile(0.5) as f64 / 1e3,
            p99_ms: h.value_at_quantile(0.99) as f64 / 1e3,
            calls,
            refused,
            too_short,
            missed,
        })
        .collect())
}

/// Runs the tenant benchmark.
pub fn run(
    config: &BenchConfig,
    tenants: Vec<TenantLoad>,
    baseline: Option<PathBuf>,
    call_deadline: Option<Duration>,
) -> anyhow::Result<TenantsReport> {
    let dir = tempfile::tempdir()?;
    let keys = dir.path().join("keys");
    let lines: String = tenants
        .iter()
        .enumerate()
        .map(|(i, t)| format!("bench-key-{i} tenant={} weight={}\n", t.name, t.weight))
        .collect();
    std::fs::write(&keys, lines)?;
    let keyed = vec!["--api-key-file".to_string(), keys.display().to_string()];
    let served = serve_with(config, &config.server_binary, &keyed)?;
    let runtime = tokio::runtime::Runtime::new()?;
    let windows = config.rounds * (tenants.len() + 1 + if baseline.is_some() { 2 } else { 0 });
    let bar = ProgressBar::new(windows as u64).with_style(
        ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} windows, {elapsed}")
            .expect("a valid template"),
    );
    let (mut alone, mut together): (Vec<Vec<TenantRun>>, Vec<Vec<TenantRun>>) = (
        vec![Vec::new(); tenants.len()],
        vec![Vec::new(); tenants.len()],
    );
    let mut base = (Vec::new(), Vec::new());
    for round in 0..config.rounds {
        bar.set_message(format!("round {}", round + 1));
        for (i, t) in tenants.iter().enumerate() {
            let run = runtime.block_on(window(
                &served.addr,
                &[(i, t)],
                true,
                config.seconds,
                call_deadline,
            ))?;
            alone[i].push(run[0].clone());
            bar.inc(1);
        }
        let all: Vec<(usize, &TenantLoad)> = tenants.iter().enumerate().collect();
        let runs = runtime.block_on(window(
            &served.addr,
            &all,
            true,
            config.seconds,
            call_deadline,
        ))?;
        for (i, r) in runs.into_iter().enumerate() {
            together[i].push(r);
        }
        bar.inc(1);
        if let Some(old) = &baseline {
            // The first tenant alone without keys: the old binary's key file knows no tenants.
            let first = [(0, &tenants[0])];
            let old_server = serve_with(config, old, &[])?;
            base.0.push(
                runtime.block_on(window(
                    &old_server.addr,
                    &first,
                    false,
                    config.seconds,
                    call_deadline,
                ))?[0]
                    .clone(),
            );
            drop(old_server);
            bar.inc(1);
            let new_server = serve_with(config, &config.server_binary, &[])?;
            base.1.push(
                runtime.block_on(window(
                    &new_server.addr,
                    &first,
                    false,
                    config.seconds,
                    call_deadline,
                ))?[0]
                    .clone(),
            );
            drop(new_server);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(TenantsReport {
        alone: alone.iter().map(|r| median_runs(r)).collect(),
        together: together.iter().map(|r| median_runs(r)).collect(),
        baseline: baseline.map(|_| (median_runs(&base.0), median_runs(&base.1))),
        tenants,
        max_batch: config.max_batch,
        rounds: config.rounds,
        call_deadline,
    })
}

/// The report as a table, with each target and whether it was met.
pub fn render(r: &TenantsReport) -> String {
    let mut out = format!(
        "tenants, {} rounds (medians), each alone then all together on one server\n\n| tenant | callers | weight | alone img/s | alone p50 ms | together img/s | together p50 ms | together p99 ms | refused |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        r.rounds
    );
    for (i, t) in r.tenants.iter().enumerate() {
        let (a, b) = (&r.alone[i], &r.together[i]);
        out += &format!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1}% ({} of {}) |\n",
            t.name,
            t.callers,
            t.weight,
            a.items_per_second,
            a.p50_ms,
            b.items_per_second,
            b.p50_ms,
            b.p99_ms,
            100.0 * b.refused as f64 / b.calls.max(1) as f64,
            b.refused,
            b.calls
        );
    }
    let verdict = |ok: bool| if ok { "met" } else { "MISSED" };
    // The polite-against-greedy targets need tenants of different sizes.
    let sizes: Vec<usize> = r.tenants.iter().map(|t| t.callers).collect();
    if sizes.iter().min() != sizes.iter().max() {
        let big = (0..r.tenants.len())
            .max_by_key(|&i| r.tenants[i].callers)
            .expect("a tenant");
        let small = (0..r.tenants.len())
            .min_by_key(|&i| r.tenants[i].callers)
            .expect("a tenant");
        let full_batch_ms = 1e3 * r.max_batch as f64 / r.alone[big].items_per_second.max(1e-9);
        let p50_bound = r.alone[small].p50_ms + 2.0 * full_batch_ms;
        out += &format!(
            "\n{} refused {} of {} calls together (target 0: {})\n",
            r.tenants[small].name,
            r.together[small].refused,
            r.together[small].calls,
            verdict(r.together[small].refused == 0)
        );
        out += &format!(
            "{} p50 together {:.1} ms; alone {:.1} ms + 2 full batches of {:.1} ms = {:.1} ms ({})\n",
            r.tenants[small].name,
            r.together[small].p50_ms,
            r.alone[small].p50_ms,
            full_batch_ms,
            p50_bound,
            verdict(r.together[small].p50_ms <= p50_bound)
        );
        let kept = r.together[big].items_per_second / r.alone[big].items_per_second.max(1e-9);
        out += &format!(
            "{} throughput together / alone: {:.3} (target at least 0.95: {})\n",
            r.tenants[big].name,
            kept,
            verdict(kept >= 0.95)
        );
    }
    let total: f64 = r.together.iter().map(|t| t.items_per_second).sum();
    let weights: u32 = r.tenants.iter().map(|t| t.weight).sum();
    if r.tenants.iter().any(|t| t.weight != 1) {
        for (i, t) in r.tenants.iter().enumerate() {
            let share = r.together[i].items_per_second / total.max(1e-9);
            let expect = f64::from(t.weight) / f64::from(weights);
            out += &format!(
                "{} share of throughput {:.1}% (weight share {:.1}%, within 5 points: {})\n",
                t.name,
                100.0 * share,
                100.0 * expect,
                verdict((share - expect).abs() <= 0.05)
            );
        }
    }
    if let Some(d) = r.call_deadline {
        for (i, t) in r.tenants.iter().enumerate() {
            let b = &r.together[i];
            out += &format!(
                "{} with a {} ms deadline, together: {} refused at once as too short (DEADLINE_TOO_SHORT), {} admitted and missed anyway ({:.2}% of {} calls: the estimate was optimistic)\n",
                t.name,
                d.as_millis(),
                b.too_short,
                b.missed,
                100.0 * b.missed as f64 / b.calls.max(1) as f64,
                b.calls
            );
        }
    }
    if let Some((old, new)) = &r.baseline {
        out += &format!(
            "{} alone, baseline binary {:.1} img/s p50 {:.1} ms; this binary {:.1} img/s p50 {:.1} ms (ratio {:.3})\n",
            r.tenants[0].name,
            old.items_per_second,
            old.p50_ms,
            new.items_per_second,
            new.p50_ms,
            new.items_per_second / old.items_per_second.max(1e-9)
        );
    }
    out
}
