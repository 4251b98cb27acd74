//! Prometheus metrics: the recorder, the histogram buckets and the `/metrics` endpoint.
//!
//! Metrics are recorded inline with the `metrics` macros where things happen (batcher, engine,
//! service); this file only installs the recorder once per process, describes each series, and
//! serves the text exposition on its own listener. Buckets are explicit so that histograms come
//! out as Prometheus histograms (not summaries) that dashboards can aggregate across replicas.

use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::Duration;

use metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use tokio::net::TcpListener;

use crate::error::StartupError;

/// Buckets for every `*_seconds` histogram: 0.5 ms to 10 s.
pub(crate) const SECONDS_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Buckets for the batch-size histogram.
pub(crate) const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();

/// Installs the process-wide Prometheus recorder (once) and returns its handle.
pub(crate) fn install() -> Result<PrometheusHandle, StartupError> {
    if let Some(h) = HANDLE.get() {
        return Ok(h.clone());
    }
    let fail =
        |e: &dyn std::fmt::Display| StartupError::Serve(format!("cannot set up metrics: {e}"));
    let handle = PrometheusBuilder::new()
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS_BUCKETS)
        .map_err(|e| fail(&e))?
        .set_buckets_for_metric(Matcher::Full("reward_batch_size".into()), BATCH_BUCKETS)
        .map_err(|e| fail(&e))?
        .install_recorder()
        .map_err(|e| fail(&e))?;
    describe();
    Ok(HANDLE.get_or_init(|| handle).clone())
}

fn describe() {
    describe_counter!(
        "reward_requests_total",
        "gRPC requests by rpc and status code"
    );
    describe_histogram!(
        "reward_request_duration_seconds",
        Unit::Seconds,
        "gRPC request latency by rpc and status code"
    );
    describe_gauge!(
        "reward_queue_depth",
        "jobs waiting in a tower's batcher queue"
    );
    describe_gauge!(
        "reward_requests_in_flight",
        "gRPC requests (all services, health streams included) whose response is not yet fully sent"
    );
    describe_histogram!("reward_batch_size", "items per ONNX run by tower");
    describe_histogram!(
        "reward_queue_time_seconds",
        Unit::Seconds,
        "time a job waited in its tower's queue"
    );
    describe_histogram!(
        "reward_inference_duration_seconds",
        Unit::Seconds,
        "time of one ONNX run by tower"
    );
    describe_histogram!(
        "reward_preprocess_duration_seconds",
        Unit::Seconds,
        "decode, resize and normalise time of one image"
    );
    describe_counter!(
        "reward_memory_trims_total",
        "times the allocator handed free pages back to the kernel (--memory-trim-interval)"
    );
    describe_counter!(
        "reward_preprocess_inline_total",
        "raw frames preprocessed on the async runtime (small requests, --inline-preprocess-bytes) instead of the decode pool"
    );
    describe_counter!(
        "reward_text_cache_hits_total",
        "prompts served from the text-embedding cache"
    );
    describe_counter!(
        "reward_text_cache_misses_total",
        "prompts that needed the text tower"
    );
    describe_counter!(
        "reward_queue_rejected_total",
        "jobs refused because a tower's queue was full"
    );
    describe_counter!(
        "reward_jobs_dropped_total",
        "queued jobs skipped because their caller went away"
    );
    describe_counter!(
        "reward_head_reloads_total",
        "changed reward-head files swapped in (ok) or refused (error) by head"
    );
    describe_gauge!(
        "reward_text_cache_bytes",
        Unit::Bytes,
        "bytes the text-embedding cache holds"
    );
    describe_counter!(
        "reward_accept_errors_total",
        "connections that could not be accepted (e.g. out of file descriptors)"
    );
    describe_gauge!(
        "reward_build_info",
        "1, labelled with the server's version and the served model's fingerprint"
    );
    describe_gauge!(
        "reward_device_info",
        "1, labelled with the execution provider the towers run on (cpu, cuda:0, ...)"
    );
    describe_counter!(
        "reward_stalled_requests_total",
        "reward RPCs failed because their request body stopped arriving for --header-timeout before it ended"
    );
    describe_gauge!(
        "reward_fidelity",
        "lowest cosine between the served path's embeddings of the start-up probes and the fp32 CPU provider's, by tower (1 on the CPU provider)"
    );
    describe_counter!(
        "reward_connections_closed_total",
        "connections the server closed by reason (handshake: no HTTP/2 preface or TLS handshake in time; idle: no request within --idle-timeout)"
    );
    describe_counter!(
        "reward_tls_handshake_failures_total",
        "TLS handshakes that failed (bad certificate, wrong protocol, plaintext on the TLS port)"
    );
    describe_counter!(
        "reward_tls_reloads_total",
        "changed TLS certificate files swapped in (ok) or refused (error)"
    );
    describe_counter!(
        "reward_api_key_reloads_total",
        "changed API-key files swapped in (ok) or refused (error)"
    );
    describe_counter!(
        "reward_auth_refused_total",
        "RPCs refused UNAUTHENTICATED by reason (missing or invalid key)"
    );
    describe_gauge!(
        "process_cpu_seconds_total",
        Unit::Seconds,
        "user and system CPU time of the process"
    );
    describe_gauge!("process_open_fds", "open file descriptors");
    describe_gauge!(
        "process_max_fds",
        "the process's limit of open file descriptors"
    );
    describe_gauge!(
        "process_virtual_memory_bytes",
        Unit::Bytes,
        "virtual memory size"
    );
    describe_gauge!(
        "process_resident_memory_bytes",
        Unit::Bytes,
        "resident memory size"
    );
    describe_gauge!(
        "process_start_time_seconds",
        Unit::Seconds,
        "start time since the Unix epoch"
    );
    describe_gauge!("process_threads", "OS threads of the process");
    record_process();
    // Exported from the start, so dashboards see 0 rather than no data.
    metrics::gauge!("reward_text_cache_bytes").set(0.0);
    metrics::gauge!("reward_requests_in_flight").set(0.0);
    metrics::counter!("reward_accept_errors_total").increment(0);
    metrics::counter!("reward_stalled_requests_total").increment(0);
    for reason in ["handshake", "idle", "header"] {
        metrics::counter!("reward_connections_closed_total", "reason" => reason).increment(0);
    }
    // The security series too, TLS and keys on or not: one dashboard for every deployment.
    metrics::counter!("reward_tls_handshake_failures_total").increment(0);
    for result in ["ok", "error"] {
        metrics::counter!("reward_tls_reloads_total", "result" => result).increment(0);
        metrics::counter!("reward_api_key_reloads_total", "result" => result).increment(0);
    }
    for reason in ["missing", "invalid"] {
        metrics::counter!("reward_auth_refused_total", "reason" => reason).increment(0);
    }
    describe_counter!(
        "reward_tenant_requests_total",
        "reward RPCs by tenant, rpc and status code"
    );
    describe_counter!(
        "reward_tenant_refused_total",
        "refused reward RPCs by tenant and google.rpc.ErrorInfo reason"
    );
    describe_counter!("reward_tenant_images_total", "images embedded per tenant");
    describe_counter!("reward_tenant_texts_total", "texts embedded per tenant");
    describe_histogram!(
        "reward_tenant_queue_wait_seconds",
        Unit::Seconds,
        "time a tenant's jobs waited in a batcher queue"
    );
    describe_gauge!(
        "reward_tenant_share",
        "a tenant's weighted fair share (0 to 1) of the vision queue, at its last request"
    );
    describe_counter!(
        "reward_deadline_estimate_misses_total",
        "admitted requests whose deadline passed although the estimated wait fit it"
    );
    metrics::counter!("reward_deadline_estimate_misses_total").increment(0);
    metrics::counter!("reward_text_cache_hits_total").increment(0);
    // Zero from the start, so the dashboard's pool series (all preprocessed images minus these)
    // has data on a model whose frames never fit the inline bound.
    metrics::counter!("reward_preprocess_inline_total").increment(0);
    metrics::counter!("reward_memory_trims_total").increment(0);
    describe_gauge!(
        "reward_admission_waiting",
        "reward RPCs waiting for a request slot (--max-waiting-requests)"
    );
    describe_histogram!(
        "reward_admission_wait_seconds",
        Unit::Seconds,
        "time an admitted reward RPC waited for its request slot (0 when one was free)"
    );
    metrics::gauge!("reward_admission_waiting").set(0.0);
}

/// The refusal reasons a tenant's series start with, so dashboards see 0 rather than no data.
const TENANT_REASONS: [&str; 6] = [
    "SERVER_BUSY",
    "QUEUE_FULL",
    "INFLIGHT_BYTES_FULL",
    "TENANT_OVER_SHARE",
    "QUOTA_EXCEEDED",
    "DEADLINE_TOO_SHORT",
];

/// Exports a known tenant's (the API key file's) series at 0.
pub(crate) fn tenant_series_at_zero(label: &str) {
    let tenant = label.to_string();
    metrics::counter!("reward_tenant_images_total", "tenant" => tenant.clone()).increment(0);
    metrics::counter!("reward_tenant_texts_total", "tenant" => tenant.clone()).increment(0);
    for reason in TENANT_REASONS {
        metrics::counter!("reward_tenant_refused_total", "tenant" => tenant.clone(), "reason" => reason)
            .increment(0);
    }
}

/// Records how long one of a tenant's jobs waited in a queue.
pub(crate) fn tenant_queue_wait(label: &str, seconds: f64) {
    metrics::histogram!("reward_tenant_queue_wait_seconds", "tenant" => label.to_string())
        .record(seconds);
}

/// Records one finished reward RPC of a tenant, and its refusal reason if it was refused.
pub(crate) fn tenant_request(
    label: &str,
    rpc: &'static str,
    status: &'static str,
    refused: Option<&str>,
) {
    metrics::counter!("reward_tenant_requests_total", "tenant" => label.to_string(), "rpc" => rpc, "status" => status)
        .increment(1);
    if let Some(reason) = refused {
        metrics::counter!("reward_tenant_refused_total", "tenant" => label.to_string(), "reason" => reason.to_string())
            .increment(1);
    }
}

/// Records the images and texts a tenant had embedded.
pub(crate) fn tenant_items(label: &str, images: usize, texts: usize) {
    if images > 0 {
        metrics::counter!("reward_tenant_images_total", "tenant" => label.to_string())
            .increment(images as u64);
    }
    if texts > 0 {
        metrics::counter!("reward_tenant_texts_total", "tenant" => label.to_string())
            .increment(texts as u64);
    }
}

/// Records the served path's fidelity ([`crate::onnx::fidelity`]), per tower.
pub(crate) fn fidelity(fidelity: &crate::onnx::fidelity::Fidelity) {
    metrics::gauge!("reward_fidelity", "tower" => "vision").set(f64::from(fidelity.vision));
    metrics::gauge!("reward_fidelity", "tower" => "text").set(f64::from(fidelity.text));
}

/// Records a tenant's current fair share.
pub(crate) fn tenant_share(label: &str, share: f64) {
    metrics::gauge!("reward_tenant_share", "tenant" => label.to_string()).set(share);
}

/// Drains the recorder's histogram samples into their buckets every 5 s, forever.
///
/// The exporter buffers every histogram sample until a scrape or an upkeep folds it in. Without
/// this task a server that is never scraped (`--no-metrics`, or Prometheus down) keeps every
/// sample: the 10-minute soak measured that as +6% of RSS, growing linearly.
pub(crate) async fn upkeep(handle: PrometheusHandle) {
    let mut tick = tokio::time::interval(Duration::from_secs(5));
    loop {
        tick.tick().await;
        record_process();
        handle.run_upkeep();
    }
}

/// The standard Prometheus process series (`process_resident_memory_bytes`, ...), from the
/// `metrics-process` crate's snapshot of this process, recorded through this server's recorder
/// (the crate's own recorder integration is built on another `metrics` version).
pub(crate) fn record_process() {
    let m = metrics_process::collector::collect();
    let gauges = [
        ("process_cpu_seconds_total", m.cpu_seconds_total),
        ("process_open_fds", m.open_fds.map(|v| v as f64)),
        ("process_max_fds", m.max_fds.map(|v| v as f64)),
        (
            "process_virtual_memory_bytes",
            m.virtual_memory_bytes.map(|v| v as f64),
        ),
        (
            "process_resident_memory_bytes",
            m.resident_memory_bytes.map(|v| v as f64),
        ),
        (
            "process_start_time_seconds",
            m.start_time_seconds.map(|v| v as f64),
        ),
        ("process_threads", m.threads.map(|v| v as f64)),
    ];
    for (name, value) in gauges {
        if let Some(v) = value {
            metrics::gauge!(name).set(v);
        }
    }
}

/// Binds `addr` for `/metrics`; returns the listener and the address actually bound.
pub(crate) async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), StartupError> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| StartupError::Serve(format!("cannot listen for metrics on {addr}: {e}")))?;
    let local = listener
        .local_addr()
        .map_err(|e| StartupError::Serve(e.to_string()))?;
    Ok((listener, local))
}

/// Serves `/metrics` on `listener` until `shutdown` completes.
pub(crate) async fn serve(
    listener: TcpListener,
    handle: PrometheusHandle,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let handle = handle.clone();
            async move { handle.render() }
        }),
    );
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}
