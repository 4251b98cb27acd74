//! Wiring: metrics, engine, gRPC services (reward, health, reflection) and graceful shutdown.
//!
//! Start-up is strict and loud: every problem is a [`StartupError`] that names its cause, and
//! nothing listens until both towers have loaded and run once, at which point health reports
//! SERVING. [`run`] takes its stop request as a future (the binary's `main` turns SIGTERM and
//! Ctrl-C into one, as tokio's mini-redis does): it turns health to NOT_SERVING at once, keeps
//! serving for the drain delay (so balancers that poll health stop routing first), then stops
//! accepting and lets in-flight requests finish for at most the shutdown grace; then whatever is
//! left (idle, silent or half-open connections, stuck requests) is closed and `run` returns.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::watch;
use tonic::codec::CompressionEncoding;
use tonic::transport::Server;

use crate::api::service::RewardApi;
use crate::engine::{Engine, EngineConfig};
use crate::error::StartupError;
use crate::proto::reward_service_server::RewardServiceServer;
use crate::tenancy::tenant::TenantBook;
use crate::transport::auth::ApiKeys;
use crate::transport::connection::ConnectionLimits;
use crate::transport::layers::CheckLayer;
use crate::transport::layers::RecentLatency;
use crate::transport::layers::accounting::{AccountingLayer, InFlight};
use crate::transport::layers::admission::AdmissionLayer;
use crate::transport::layers::authentication::Authentication;
use crate::transport::layers::body_budget::BodyBudget;
use crate::transport::layers::deadline::DeadlineLayer;
use crate::transport::tls::{Tls, TlsFiles};

/// Everything `run` needs.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Most threads of the async runtime's blocking pool (preprocessing, image headers,
    /// tokenizing, attention heads): [`runtime`] builds it so.
    pub blocking_threads: usize,
    /// gRPC listen address (port 0 picks a free port; the bound address is printed).
    pub listen: SocketAddr,
    /// Prometheus `/metrics` listen address; `None` serves no metrics endpoint.
    pub metrics_listen: Option<SocketAddr>,
    /// Close each client connection after this long (gracefully), so clients re-resolve DNS and
    /// find replicas added since; `None` keeps connections open indefinitely.
    pub max_connection_age: Option<std::time::Duration>,
    /// How often head files are checked for changes; `None` never reloads them.
    pub head_reload_interval: Option<std::time::Duration>,
    /// How often freed heap memory is handed back to the kernel; `None` never.
    pub memory_trim_interval: Option<Duration>,
    /// The heap block size from which blocks get their own mapping (glibc's mmap threshold,
    /// fixed); `None` keeps glibc's dynamic threshold.
    pub malloc_mmap_threshold: Option<usize>,
    /// Longest SIGTERM waits for in-flight requests before closing what is left.
    pub shutdown_grace: Duration,
    /// How long after SIGTERM the server reports NOT_SERVING but still accepts and serves,
    /// before it drains: time for balancers that poll health to stop routing to it.
    pub drain_delay: Duration,
    /// Deadline of requests whose caller sets none (or a later one); `None`: the caller's only.
    pub request_timeout: Option<Duration>,
    /// File of API keys every RPC but health must carry; `None` serves anyone.
    pub api_key_file: Option<std::path::PathBuf>,
    /// HTTP/2 streams (concurrent requests) one connection may open.
    pub max_concurrent_streams: u32,
    /// Streams a peer may reset before the server accepted them, waiting at once on one
    /// connection; more close the connection (GOAWAY ENHANCE_YOUR_CALM: a rapid-reset flood).
    pub max_pending_reset_streams: usize,
    /// Interval of HTTP/2 keepalive pings; `None` sends none.
    pub http2_keepalive_interval: Option<Duration>,
    /// How long a keepalive ping may go unanswered before the connection is closed.
    pub http2_keepalive_timeout: Duration,
    /// Handshake and idle deadlines of every connection.
    pub connections: ConnectionLimits,
    /// Serve TLS (and mutual TLS) from these files; `None` serves plaintext.
    pub tls: Option<TlsFiles>,
    /// Name tenants by the client certificate's subject common name (needs mutual TLS).
    pub tenant_from_client_cert: bool,
    /// Tenants outside the API key file given their own metric label; later ones are `other`.
    pub max_tenant_labels: usize,
    /// The model, batching settings and every bound ([`crate::Limits`]).
    pub engine: EngineConfig,
}

/// The multi-threaded async runtime [`run`] expects: a worker a core, and a blocking pool of at
/// most `config.blocking_threads` threads.
///
/// Tokio's own bound is 512 blocking threads, each started on demand and kept while it gets work
/// every 10 s. A burst of requests whose images or prompts all wait for the pool at once would
/// start that many, each with its own stack and, once it allocates, its own slice of glibc's
/// arenas, and a steady load keeps them all alive. Work beyond the bound waits in the pool's
/// queue, which the request slots and queue bounds already limit.
///
/// A bound of 0 is refused (`InvalidInput`), not raised silently.
pub fn runtime(config: &ServerConfig) -> std::io::Result<tokio::runtime::Runtime> {
    if config.blocking_threads == 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "a blocking pool of 0 threads (--blocking-threads) could never preprocess an image",
        ));
    }
    tokio::runtime::Builder::new_multi_thread()
        .max_blocking_threads(config.blocking_threads)
        .enable_all()
        .build()
}

/// Loads the model and serves until `shutdown` completes, then drains.
///
/// `shutdown` is the stop request (the binary's SIGTERM or Ctrl-C): health turns NOT_SERVING
/// at once, the server serves on for the drain delay, then drains for at most the grace.
pub async fn run(
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), StartupError> {
    check(&config)?;
    let metrics = crate::metrics::install()?;
    let upkeep_task = tokio::spawn(crate::metrics::upkeep(metrics.clone()));
    if let Some(bytes) = config.malloc_mmap_threshold {
        crate::memory::fix_mmap_threshold(bytes)?;
    }
    let trim_task = config
        .memory_trim_interval
        .map(|every| tokio::spawn(crate::memory::trim_every(every)));
    let engine = load_engine(&config).await?;

    let (stop_tx, stop_rx) = watch::channel(false);
    let stopped = move || {
        let mut rx = stop_rx.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await;
        }
    };
    let mut tasks = Vec::new();
    if let Some(every) = config.head_reload_interval
        && (!engine.heads().is_empty() || !engine.prompts().is_empty())
    {
        tasks.push(tokio::spawn(watch_heads(engine.clone(), every, stopped())));
    }
    if let Some(addr) = config.metrics_listen {
        let (listener, local) = crate::metrics::bind(addr).await?;
        println!("metrics listening on http://{local}/metrics");
        let served = crate::metrics::serve(listener, metrics, stopped());
        tasks.push(tokio::spawn(async move {
            if let Err(e) = served.await {
                tracing::warn!(error = %e, "the metrics endpoint failed");
            }
        }));
    }
    let access = Access::load(&config)?;
    if access.keys.is_some() || access.tls.is_some() {
        tasks.push(tokio::spawn(watch_files(
            access.keys.clone(),
            access.tenants.clone(),
            access.tls.clone(),
            stopped(),
        )));
    }
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .map_err(|e| StartupError::Serve(format!("cannot listen on {}: {e}", config.listen)))?;
    let local = listener
        .local_addr()
        .map_err(|e| StartupError::Serve(e.to_string()))?;
    let served = serve(&config, engine, &access, listener, local, shutdown).await;
    let _ = stop_tx.send(true);
    for task in tasks {
        let _ = task.await;
    }
    upkeep_task.abort();
    if let Some(task) = trim_task {
        task.abort();
    }
    served?;
    tracing::info!("stopped");
    Ok(())
}

/// Refuses settings that cannot work together.
fn check(config: &ServerConfig) -> Result<(), StartupError> {
    let limits = &config.engine.limits;
    if limits.max_inflight_request_bytes < limits.max_message_bytes as u64 {
        return Err(StartupError::Serve(format!(
            "--max-inflight-request-bytes ({}) is below --max-message-bytes ({}): a request of the largest size could never be accepted",
            limits.max_inflight_request_bytes, limits.max_message_bytes
        )));
    }
    Ok(())
}

/// Loads the model and its heads and prompts (on the blocking pool), and logs what loaded.
async fn load_engine(config: &ServerConfig) -> Result<Arc<Engine>, StartupError> {
    let engine_config = config.engine.clone();
    let engine = tokio::task::spawn_blocking(move || Engine::load(&engine_config))
        .await
        .map_err(|e| StartupError::Serve(format!("model loading stopped: {e}")))??;
    let engine = Arc::new(engine);
    let info = engine.info();
    tracing::info!(
        model = %info.model.root.display(),
        dim = info.embedding_dim,
        image_size = info.model.image.crop_size,
        precision = %info.model.precision,
        "model loaded"
    );
    metrics::gauge!("reward_device_info", "provider" => info.provider.to_string()).set(1.0);
    metrics::gauge!(
        "reward_build_info",
        "version" => env!("CARGO_PKG_VERSION"),
        "model_fingerprint" => info.fingerprint.clone()
    )
    .set(1.0);
    for (name, path, loaded) in engine.heads().list() {
        tracing::info!(head = %name, path = %path.display(), sha256 = %loaded.sha256,
            num_frames = loaded.head.meta.num_frames, "reward head loaded");
    }
    for (name, path, prompt) in engine.prompts().list() {
        tracing::info!(prompt = %name, path = %path.display(), goal = %prompt.goal,
            context_vectors = prompt.context_vectors, "learned prompt loaded");
    }
    Ok(engine)
}

/// Who may call, and who they are: the tenants, the API keys and the TLS certificates.
struct Access {
    tenants: Arc<TenantBook>,
    keys: Option<Arc<ApiKeys>>,
    tls: Option<Arc<Tls>>,
}

impl Access {
    /// Reads the key file and the TLS files named in `config`.
    fn load(config: &ServerConfig) -> Result<Self, StartupError> {
        let tenants = Arc::new(TenantBook::new(
            config.max_tenant_labels,
            config.engine.limits.max_images_per_request,
        ));
        let keys = match &config.api_key_file {
            Some(path) => {
                let keys = Arc::new(ApiKeys::load(path)?);
                let policies = keys.policies();
                tenants.set_policies(&policies);
                tracing::info!(file = %path.display(), keys = keys.len(), tenants = policies.len(), "API keys required");
                Some(keys)
            }
            None => None,
        };
        let tls = match config.tls.clone() {
            Some(files) => {
                let tls = Arc::new(Tls::load(files)?);
                tracing::info!(mutual = tls.mutual(), "serving TLS");
                Some(tls)
            }
            None => None,
        };
        if config.tenant_from_client_cert && !tls.as_ref().is_some_and(|t| t.mutual()) {
            return Err(StartupError::Serve(
                "--tenant-from-client-cert needs mutual TLS: set --tls-cert, --tls-key and --tls-client-ca".into(),
            ));
        }
        Ok(Self { tenants, keys, tls })
    }
}

/// Serves the gRPC services on `listener` until `shutdown`, then drains.
async fn serve(
    config: &ServerConfig,
    engine: Arc<Engine>,
    access: &Access,
    listener: tokio::net::TcpListener,
    local: SocketAddr,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), StartupError> {
    let limits = &config.engine.limits;
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<RewardServiceServer<RewardApi>>().await;
    // The empty service name stands for the whole server.
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    // Both reflection versions: v1 for current tools, v1alpha for grpcurl before 1.9, grpcui,
    // Postman and Python's grpcio-reflection, which only ask v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_error = |e: tonic_reflection::server::Error| {
        StartupError::Serve(format!("cannot build reflection service: {e}"))
    };
    let reflection_v1 = reflection().build_v1().map_err(reflection_error)?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(reflection_error)?;
    let reward = RewardServiceServer::new(RewardApi::new(engine))
        .max_decoding_message_size(limits.max_message_bytes)
        .accept_compressed(CompressionEncoding::Gzip)
        .accept_compressed(CompressionEncoding::Deflate);
    // Answers are never compressed. They are a few hundred bytes to a few hundred kB of floats
    // that deflate shrinks by 8% at most (Info by 22%, small answers grow), and grpcio (1.85)
    // sometimes hands a caller whose deadline is about to pass a compressed answer as if it were
    // not: INTERNAL "Exception deserializing response!" (docs/api.md#compression).

    let scheme = if access.tls.is_some() {
        "https"
    } else {
        "http"
    };
    println!("reward-server listening on {local}");
    tracing::info!(%local, scheme, "serving");

    let in_flight = Arc::new(InFlight::default());
    let (draining_tx, mut draining_rx) = watch::channel(false);
    let drain_delay = config.drain_delay;
    let shutdown = async move {
        shutdown.await;
        // Health says NOT_SERVING at once, so balancers that poll it stop routing here; the
        // listener and every connection keep serving for --drain-delay (calls already routed
        // here still arrive), and only then does the drain (GOAWAY) begin.
        health
            .set_not_serving::<RewardServiceServer<RewardApi>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        tracing::info!(
            drain_delay_ms = drain_delay.as_millis() as u64,
            "shutdown requested; health is NOT_SERVING, serving on for --drain-delay"
        );
        tokio::time::sleep(drain_delay).await;
        tracing::info!("draining in-flight requests");
        let _ = draining_tx.send(true);
    };
    let mut builder = Server::builder();
    if let Some(age) = config.max_connection_age {
        builder = builder.max_connection_age(age);
    }
    builder = builder
        .max_concurrent_streams(Some(config.max_concurrent_streams.max(1)))
        // h2's default (20) closes the connection of an honest client that cancels a burst of
        // calls while the server is busy, and every call on it ends UNAVAILABLE.
        .http2_max_pending_accept_reset_streams(Some(config.max_pending_reset_streams.max(1)))
        .http2_keepalive_interval(config.http2_keepalive_interval)
        .http2_keepalive_timeout(Some(config.http2_keepalive_timeout));
    // The request layers, outermost first (their order is explained in transport::layers).
    let recent = Arc::new(RecentLatency::default());
    let layers = tower::ServiceBuilder::new()
        .layer(AccountingLayer::new(
            in_flight.clone(),
            recent.clone(),
            limits.max_message_bytes,
        ))
        .layer(DeadlineLayer::new(config.request_timeout))
        .layer(CheckLayer(Authentication::new(access.keys.clone())))
        .layer(AdmissionLayer::new(
            limits,
            access.tenants.clone(),
            config.tenant_from_client_cert,
            recent.clone(),
        ))
        .layer(CheckLayer(BodyBudget::new(
            limits.max_inflight_request_bytes,
            limits.fair_reserve,
            recent,
            config.connections.header_timeout,
        )));
    let served = builder
        .layer(layers)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(reward)
        .serve_with_incoming_shutdown(
            crate::transport::connection::incoming(
                listener,
                config.connections,
                access.tls.clone(),
            ),
            shutdown,
        );
    tokio::pin!(served);
    let grace = config.shutdown_grace;
    let drain = async {
        let _ = draining_rx.wait_for(|d| *d).await;
        let started = Instant::now();
        if tokio::time::timeout(grace, in_flight.drained())
            .await
            .is_err()
        {
            tracing::warn!(
                in_flight = in_flight.count(),
                grace_ms = grace.as_millis() as u64,
                "shutdown grace passed; abandoning the requests still in flight"
            );
        }
        // Answers are sent; let idle connections take their GOAWAY, but never wait on a
        // silent or half-open connection.
        let linger = grace.saturating_sub(started.elapsed()).min(LINGER);
        tokio::time::sleep(linger).await;
    };
    tokio::select! {
        result = &mut served => result.map_err(|e| StartupError::Serve(format!("gRPC server failed: {e}"))),
        () = drain => {
            tracing::info!("closing the connections still open");
            Ok(())
        }
    }
}

/// How long shutdown waits, after the last answer is sent, for connections to close by themselves.
const LINGER: Duration = Duration::from_millis(300);

/// Runs `work` on the blocking pool every `every` until `stop` completes (file watchers: heads,
/// API keys, TLS certificates).
async fn every_until(
    every: Duration,
    stop: impl Future<Output = ()>,
    work: impl Fn() + Clone + Send + 'static,
) {
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => return,
            _ = ticks.tick() => {
                let _ = tokio::task::spawn_blocking(work.clone()).await;
            }
        }
    }
}

/// Re-reads the API key file and the TLS files once a second until `stop` completes.
async fn watch_files(
    keys: Option<Arc<ApiKeys>>,
    tenants: Arc<TenantBook>,
    tls: Option<Arc<Tls>>,
    stop: impl Future<Output = ()>,
) {
    every_until(Duration::from_secs(1), stop, move || {
        if let Some(keys) = &keys
            && keys.reload_if_changed()
        {
            tenants.set_policies(&keys.policies());
        }
        if let Some(tls) = &tls {
            tls.reload_if_changed();
        }
    })
    .await
}

/// Reloads changed head and prompt files every `every` until `stop` completes.
async fn watch_heads(engine: Arc<Engine>, every: Duration, stop: impl Future<Output = ()>) {
    every_until(every, stop, move || {
        engine.heads().reload_changed();
        engine.prompts().reload_changed();
    })
    .await
}
