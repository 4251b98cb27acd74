//! Wiring: metrics, engine, gRPC services (reward, health, reflection) and graceful shutdown.
//!
//! Start-up is strict and loud: every problem is a [`StartupError`] that names its cause, and
//! nothing listens until both towers have loaded and run once, at which point health reports
//! SERVING. SIGTERM or Ctrl-C stop accepting and let in-flight requests finish for at most the shutdown
//! grace; then whatever is left (idle, silent or half-open connections, stuck requests) is
//! closed and `run` returns `Ok`. A second signal exits the process at once.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::Stream;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tonic::codec::CompressionEncoding;
use tonic::transport::Server;

use crate::engine::{Engine, EngineConfig};
use crate::error::StartupError;
use crate::proto::reward_service_server::RewardServiceServer;
use crate::requests::{InFlight, RequestLimits, RequestsLayer};
use crate::service::RewardApi;

/// Everything `run` needs.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// gRPC listen address (port 0 picks a free port; the bound address is printed).
    pub listen: SocketAddr,
    /// Prometheus `/metrics` listen address; `None` serves no metrics endpoint.
    pub metrics_listen: Option<SocketAddr>,
    /// Largest request message accepted, in bytes.
    pub max_message_bytes: usize,
    /// Close each client connection after this long (gracefully), so clients re-resolve DNS and
    /// find replicas added since; `None` keeps connections open indefinitely.
    pub max_connection_age: Option<std::time::Duration>,
    /// How often head files are checked for changes; `None` never reloads them.
    pub head_reload_interval: Option<std::time::Duration>,
    /// Longest SIGTERM waits for in-flight requests before closing what is left.
    pub shutdown_grace: Duration,
    /// Most reward RPCs running at once; more are refused before their body is read.
    pub max_concurrent_requests: usize,
    /// Most bytes of request messages held at once, server-wide (at least `max_message_bytes`).
    pub max_inflight_request_bytes: u64,
    /// The model and batching settings.
    pub engine: EngineConfig,
}

/// Loads the model and serves until SIGTERM or Ctrl-C.
pub async fn run(config: ServerConfig) -> Result<(), StartupError> {
    if config.max_inflight_request_bytes < config.max_message_bytes as u64 {
        return Err(StartupError::Serve(format!(
            "--max-inflight-request-bytes ({}) is below --max-message-bytes ({}): a request of the largest size could never be accepted",
            config.max_inflight_request_bytes, config.max_message_bytes
        )));
    }
    let metrics = crate::metrics::install()?;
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
        quantized = info.model.quantized,
        "model loaded"
    );

    let (stop_tx, stop_rx) = watch::channel(false);
    let stopped = move || {
        let mut rx = stop_rx.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await;
        }
    };

    for (name, path, loaded) in engine.heads().list() {
        tracing::info!(head = %name, path = %path.display(), sha256 = %loaded.sha256,
            num_frames = loaded.head.meta.num_frames, "reward head loaded");
    }
    let reload_task = match config.head_reload_interval {
        Some(every) if !engine.heads().is_empty() => {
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
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| StartupError::Serve(format!("cannot build reflection service: {e}")))?;
    let reward = RewardServiceServer::new(RewardApi::new(engine.clone()))
        .max_decoding_message_size(config.max_message_bytes)
        .accept_compressed(CompressionEncoding::Gzip)
        .accept_compressed(CompressionEncoding::Deflate)
        .send_compressed(CompressionEncoding::Gzip)
        .send_compressed(CompressionEncoding::Deflate);

    println!("reward-server listening on {local}");
    tracing::info!(%local, "serving");

    let in_flight = Arc::new(InFlight::default());
    let (draining_tx, mut draining_rx) = watch::channel(false);
    let shutdown = async move {
        shutdown_signal().await;
        tracing::info!("shutdown requested; draining in-flight requests");
        let _ = draining_tx.send(true);
        health
            .set_not_serving::<RewardServiceServer<RewardApi>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
    };
    let mut builder = Server::builder();
    if let Some(age) = config.max_connection_age {
        builder = builder.max_connection_age(age);
    }
    let limits = RequestLimits {
        max_concurrent: config.max_concurrent_requests.max(1),
        max_request_bytes: config.max_inflight_request_bytes,
    };
    let served = builder
        .layer(RequestsLayer::new(limits, in_flight.clone()))
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reward)
        .serve_with_incoming_shutdown(accept_with_backoff(listener), shutdown);
    tokio::pin!(served);
    let grace = config.shutdown_grace;
    let drain = async {
        let _ = draining_rx.wait_for(|d| *d).await;
        // A second SIGTERM or Ctrl-C means "now".
        tokio::spawn(async {
            shutdown_signal().await;
            eprintln!("reward-server: second stop signal; exiting at once");
            std::process::exit(130);
        });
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
    if let Some(task) = metrics_task {
        let _ = task.await;
    }
    served.map_err(|e| StartupError::Serve(format!("gRPC server failed: {e}")))?;
    tracing::info!("stopped");
    Ok(())
}

/// How long shutdown waits, after the last answer is sent, for connections to close by themselves.
const LINGER: Duration = Duration::from_millis(300);

/// How long accepting pauses after an error such as running out of file descriptors.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Accepted TCP connections with `TCP_NODELAY` set. An accept error that is not about one
/// connection (out of file descriptors or memory) pauses accepting for [`ACCEPT_BACKOFF`] and is
/// logged at most once a second, instead of being retried in a hot loop.
fn accept_with_backoff(
    listener: TcpListener,
) -> impl Stream<Item = Result<TcpStream, std::io::Error>> {
    futures_util::stream::unfold(
        (listener, None::<Instant>),
        |(listener, mut logged)| async move {
            loop {
                match listener.accept().await {
                    Ok((stream, _)) => {
                        // Small replies must not wait for Nagle's algorithm (40 ms stalls).
                        let _ = stream.set_nodelay(true);
                        return Some((Ok(stream), (listener, logged)));
                    }
                    Err(e) if is_per_connection(&e) => continue,
                    Err(e) => {
                        metrics::counter!("reward_accept_errors_total").increment(1);
                        if logged.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                            tracing::warn!(error = %e, "cannot accept connections; backing off");
                            logged = Some(Instant::now());
                        }
                        tokio::time::sleep(ACCEPT_BACKOFF).await;
                    }
                }
            }
        },
    )
}

/// Accept errors that concern one connection only (it was reset before it was accepted).
fn is_per_connection(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionAborted | ConnectionReset | ConnectionRefused | Interrupted
    )
}

/// Reloads changed head files every `every` until `stop` completes.
async fn watch_heads(
    engine: Arc<Engine>,
    every: std::time::Duration,
    stop: impl Future<Output = ()>,
) {
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => return,
            _ = ticks.tick() => {
                let engine = engine.clone();
                let _ = tokio::task::spawn_blocking(move || engine.heads().reload_changed()).await;
            }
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
