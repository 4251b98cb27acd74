//! Wiring: metrics, engine, gRPC services (reward, health, reflection) and graceful shutdown.
//!
//! Start-up is strict and loud: every problem is a [`StartupError`] that names its cause, and
//! nothing listens until both towers have loaded and run once, at which point health reports
//! SERVING. SIGTERM or Ctrl-C stop accepting, let in-flight requests finish, and return `Ok`.

use std::net::SocketAddr;
use std::sync::Arc;

use http::HeaderValue;
use tokio::sync::watch;
use tonic::codec::CompressionEncoding;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;

use crate::engine::{Engine, EngineConfig};
use crate::error::StartupError;
use crate::proto::reward_service_server::RewardServiceServer;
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
    /// The model and batching settings.
    pub engine: EngineConfig,
}

/// Loads the model and serves until SIGTERM or Ctrl-C.
pub async fn run(config: ServerConfig) -> Result<(), StartupError> {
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

    // Small replies must not wait for Nagle's algorithm (40 ms stalls otherwise).
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    println!("reward-server listening on {local}");
    tracing::info!(%local, "serving");

    let shutdown = async move {
        shutdown_signal().await;
        tracing::info!("shutdown requested; draining in-flight requests");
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
    let served = builder
        .layer(tower::util::MapResponseLayer::new(
            oversize_is_invalid_argument,
        ))
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reward)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await;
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

/// tonic answers a request over the size limit with OUT_OF_RANGE before any handler runs; the
/// request is the caller's mistake, so report it as INVALID_ARGUMENT (no handler of ours answers
/// OUT_OF_RANGE, so the rewrite touches nothing else).
fn oversize_is_invalid_argument<B>(mut response: http::Response<B>) -> http::Response<B> {
    let out_of_range = (tonic::Code::OutOfRange as i32).to_string();
    if response
        .headers()
        .get("grpc-status")
        .is_some_and(|v| v.as_bytes() == out_of_range.as_bytes())
    {
        let code = (tonic::Code::InvalidArgument as i32).to_string();
        response.headers_mut().insert(
            "grpc-status",
            HeaderValue::from_str(&code).expect("a number is a valid header"),
        );
    }
    response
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
