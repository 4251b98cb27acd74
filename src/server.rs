//! Wiring: metrics, engine, gRPC services (reward, health, reflection) and graceful shutdown.
//!
//! Start-up is strict and loud: every problem is a [`StartupError`] that names its cause, and
//! nothing listens until both towers have loaded and run once, at which point health reports
//! SERVING. SIGTERM or Ctrl-C turn health to NOT_SERVING at once, keep serving for the drain delay
//! (so balancers that poll health stop routing first), then stop accepting and let in-flight
//! requests finish for at most the shutdown grace; then whatever is left (idle, silent or half-open connections, stuck requests) is
//! closed and `run` returns `Ok`. A second signal exits the process at once.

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
use crate::transport::requests::{InFlight, RequestLimits, RequestsLayer};
use crate::transport::tls::{Tls, TlsFiles};

/// Everything `run` needs.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// gRPC listen address (port 0 picks a free port; the bound address is printed).
    pub listen: SocketAddr,
    /// Prometheus `/metrics` listen address; `None` serves no metrics endpoint.
    pub metrics_listen: Option<SocketAddr>,
    /// Close each client connection after this long (gracefully), so clients re-resolve DNS and
    /// find replicas added since; `None` keeps connections open indefinitely.
    pub max_connection_age: Option<std::time::Duration>,
    /// How often head files are checked for changes; `None` never reloads them.
    pub head_reload_interval: Option<std::time::Duration>,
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

/// Loads the model and serves until SIGTERM or Ctrl-C.
pub async fn run(config: ServerConfig) -> Result<(), StartupError> {
    if config.engine.limits.max_inflight_request_bytes
        < config.engine.limits.max_message_bytes as u64
    {
        return Err(StartupError::Serve(format!(
            "--max-inflight-request-bytes ({}) is below --max-message-bytes ({}): a request of the largest size could never be accepted",
            config.engine.limits.max_inflight_request_bytes, config.engine.limits.max_message_bytes
        )));
    }
    let metrics = crate::metrics::install()?;
    let upkeep_task = tokio::spawn(crate::metrics::upkeep(metrics.clone()));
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

    let (stop_tx, stop_rx) = watch::channel(false);
    let stopped = move || {
        let mut rx = stop_rx.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await;
        }
    };

    metrics::gauge!("reward_device_info", "provider" => engine.info().provider.to_string())
        .set(1.0);
    metrics::gauge!(
        "reward_build_info",
        "version" => env!("CARGO_PKG_VERSION"),
        "model_fingerprint" => engine.info().fingerprint.clone()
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
    let reload_task = match config.head_reload_interval {
        Some(every) if !engine.heads().is_empty() || !engine.prompts().is_empty() => {
            Some(tokio::spawn(watch_heads(engine.clone(), every, stopped())))
        }
        _ => None,
    };

    let metrics_task = match config.metrics_listen {
        Some(addr) => {
            let (listener, local) = crate::metrics::bind(addr).await?;
            println!("metrics listening on http://{local}/metrics");
            Some(tokio::spawn(crate::metrics::serve(
                listener,
                metrics,
                stopped(),
            )))
        }
        None => None,
    };

    let tenants = Arc::new(TenantBook::new(
        config.max_tenant_labels,
        config.engine.limits.max_images_per_request,
    ));
    let api_keys = match &config.api_key_file {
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
    let key_task = (api_keys.is_some() || tls.is_some()).then(|| {
        tokio::spawn(watch_files(
            api_keys.clone(),
            tenants.clone(),
            tls.clone(),
            stopped(),
        ))
    });
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .map_err(|e| StartupError::Serve(format!("cannot listen on {}: {e}", config.listen)))?;
    let local = listener
        .local_addr()
        .map_err(|e| StartupError::Serve(e.to_string()))?;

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
    let reward = RewardServiceServer::new(RewardApi::new(engine.clone()))
        .max_decoding_message_size(config.engine.limits.max_message_bytes)
        .accept_compressed(CompressionEncoding::Gzip)
        .accept_compressed(CompressionEncoding::Deflate)
        .send_compressed(CompressionEncoding::Gzip)
        .send_compressed(CompressionEncoding::Deflate);

    let scheme = if tls.is_some() { "https" } else { "http" };
    // The SIGTERM handler is installed before the address is announced: a supervisor that
    // stops the server the moment it listens must get a drain, not the default kill.
    let stop = StopSignal::install();
    println!("reward-server listening on {local}");
    tracing::info!(%local, scheme, "serving");

    let in_flight = Arc::new(InFlight::default());
    let (draining_tx, mut draining_rx) = watch::channel(false);
    let drain_delay = config.drain_delay;
    let shutdown = async move {
        stop.wait().await;
        // Health says NOT_SERVING at once, so balancers that poll it stop routing here; the
        // listener and every connection keep serving for --drain-delay (calls already routed
        // here still arrive), and only then does the drain (GOAWAY) begin.
        health
            .set_not_serving::<RewardServiceServer<RewardApi>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        // A second SIGTERM or Ctrl-C means "now".
        tokio::spawn(async {
            shutdown_signal().await;
            eprintln!("reward-server: second stop signal; exiting at once");
            std::process::exit(130);
        });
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
        .http2_keepalive_interval(config.http2_keepalive_interval)
        .http2_keepalive_timeout(Some(config.http2_keepalive_timeout));
    let limits = RequestLimits {
        max_concurrent: config.engine.limits.max_concurrent_requests.max(1),
        max_request_bytes: config.engine.limits.max_inflight_request_bytes,
        request_timeout: config.request_timeout,
        api_keys: api_keys.clone(),
        max_message_bytes: config.engine.limits.max_message_bytes,
        fair_reserve: config.engine.limits.fair_reserve,
        tenant_from_client_cert: config.tenant_from_client_cert,
        tenants: tenants.clone(),
    };
    let served = builder
        .layer(RequestsLayer::new(limits, in_flight.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(reward)
        .serve_with_incoming_shutdown(
            crate::transport::connection::incoming(listener, config.connections, tls.clone()),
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
    let served = tokio::select! {
        result = &mut served => result,
        () = drain => {
            tracing::info!("closing the connections still open");
            Ok(())
        }
    };
    let _ = stop_tx.send(true);
    if let Some(task) = reload_task {
        let _ = task.await;
    }
    if let Some(task) = key_task {
        let _ = task.await;
    }
    if let Some(task) = metrics_task {
        let _ = task.await;
    }
    upkeep_task.abort();
    served.map_err(|e| StartupError::Serve(format!("gRPC server failed: {e}")))?;
    tracing::info!("stopped");
    Ok(())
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

/// SIGTERM, listened for from the moment it is installed (tokio keeps the process's handler
/// from then on, so later waits, like the second-signal one, have no default-kill window).
struct StopSignal {
    #[cfg(unix)]
    term: Option<tokio::signal::unix::Signal>,
}

impl StopSignal {
    fn install() -> Self {
        Self {
            #[cfg(unix)]
            term: tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok(),
        }
    }

    /// Completes on Ctrl-C or SIGTERM.
    async fn wait(mut self) {
        let ctrl_c = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        #[cfg(unix)]
        let term = async {
            match self.term.as_mut() {
                Some(term) => {
                    term.recv().await;
                }
                None => std::future::pending().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        tokio::select! {
            _ = ctrl_c => {},
            _ = term => {},
        }
    }
}

/// Completes on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
