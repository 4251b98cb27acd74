//! `reward-server`: serve a CLIP model over gRPC as image-text rewards.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use reward_server::batcher::BatcherConfig;
use reward_server::{EngineConfig, ServerConfig};

/// A gRPC reward server for robot learning: frozen CLIP (ONNX) with dynamic batching.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Model directory in the Hugging Face ONNX layout (onnx/vision_model.onnx, onnx/text_model.onnx,
    /// tokenizer.json, preprocessor_config.json, config.json).
    #[arg(long, env = "REWARD_MODEL", default_value = "models/tiny-clip")]
    model: PathBuf,
    /// gRPC listen address; port 0 picks a free port (the bound address is printed).
    #[arg(long, env = "REWARD_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "REWARD_METRICS_LISTEN", default_value = "127.0.0.1:9464")]
    metrics_listen: SocketAddr,
    /// Serve no /metrics endpoint.
    #[arg(long, env = "REWARD_NO_METRICS")]
    no_metrics: bool,
    /// Most items in one ONNX run (both towers). ONNX Runtime's arena grows to the largest batch.
    #[arg(long, env = "REWARD_MAX_BATCH", default_value_t = 32)]
    max_batch: usize,
    /// Longest a job waits for company that is already on its way, e.g. "5ms".
    #[arg(long, env = "REWARD_MAX_DELAY", default_value = "5ms", value_parser = humantime::parse_duration)]
    max_delay: Duration,
    /// Most jobs waiting per tower; more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, env = "REWARD_QUEUE_SIZE", default_value_t = 1024)]
    queue_size: usize,
    /// Intra-op threads of each ONNX session (default: all cores).
    #[arg(long, env = "REWARD_THREADS")]
    threads: Option<usize>,
    /// Let idle ONNX Runtime threads spin for work (faster on dedicated cores; pass false where
    /// cores are shared with other work).
    #[arg(long, env = "REWARD_ORT_SPINNING", default_value_t = true, action = clap::ArgAction::Set)]
    ort_spinning: bool,
    /// Path of libonnxruntime.so (default: ORT_DYLIB_PATH, ./.venv, then python3's onnxruntime).
    #[arg(long, env = "REWARD_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Use onnx/*_quantized.onnx (int8) instead of the fp32 graphs.
    #[arg(long, env = "REWARD_QUANTIZED")]
    quantized: bool,
    /// Most images in one request.
    #[arg(long, env = "REWARD_MAX_IMAGES", default_value_t = 256)]
    max_images_per_request: usize,
    /// Most pixels in one image (width x height).
    #[arg(long, env = "REWARD_MAX_PIXELS", default_value_t = 4096 * 4096)]
    max_pixels_per_image: u64,
    /// Largest request message in bytes (gRPC's usual default is 4 MiB).
    #[arg(long, env = "REWARD_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    max_message_bytes: usize,
    /// Close client connections after this long (e.g. "5m") so clients re-resolve DNS and spread
    /// over replicas added since; off by default.
    #[arg(long, env = "REWARD_MAX_CONNECTION_AGE", value_parser = humantime::parse_duration)]
    max_connection_age: Option<Duration>,
    /// Prompts kept in the text-embedding cache (0 disables it).
    #[arg(long, env = "REWARD_TEXT_CACHE", default_value_t = 4096)]
    text_cache: usize,
    /// Pad text batches to the full context length instead of their longest row.
    #[arg(long, env = "REWARD_PAD_TEXT_TO_CONTEXT")]
    pad_text_to_context: bool,
    /// A trajectory reward head to serve as NAME=PATH (a `reward-head train` file); repeatable,
    /// or comma-separated in REWARD_HEADS.
    #[arg(long = "head", env = "REWARD_HEADS", value_delimiter = ',', value_parser = parse_head)]
    heads: Vec<(String, PathBuf)>,
    /// How often head files are checked for changes and reloaded (e.g. "1s"; "0s" never).
    #[arg(long, env = "REWARD_HEAD_RELOAD_INTERVAL", default_value = "1s", value_parser = humantime::parse_duration)]
    head_reload_interval: Duration,
}

fn parse_head(spec: &str) -> Result<(String, PathBuf), String> {
    reward_server::head_registry::parse_spec(spec)
}

impl Args {
    fn into_config(self) -> ServerConfig {
        let batcher = BatcherConfig {
            max_batch: self.max_batch.max(1),
            max_delay: self.max_delay,
            queue_size: self.queue_size.max(1),
        };
        let mut engine = EngineConfig::new(self.model);
        engine.quantized = self.quantized;
        engine.ort_lib = self.ort_lib;
        if let Some(t) = self.threads {
            engine.session.threads = t.max(1);
        }
        engine.session.spinning = self.ort_spinning;
        engine.vision = batcher;
        engine.text = batcher;
        engine.max_images_per_request = self.max_images_per_request;
        engine.max_pixels_per_image = self.max_pixels_per_image;
        engine.text_cache_size = self.text_cache;
        engine.pad_text_to_context = self.pad_text_to_context;
        engine.heads = self.heads;
        ServerConfig {
            head_reload_interval: (!self.head_reload_interval.is_zero())
                .then_some(self.head_reload_interval),
            listen: self.listen,
            metrics_listen: (!self.no_metrics).then_some(self.metrics_listen),
            max_message_bytes: self.max_message_bytes,
            max_connection_age: self.max_connection_age,
            engine,
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,ort=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let config = Args::parse().into_config();
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("reward-server: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(reward_server::run(config)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reward-server: {e}");
            ExitCode::FAILURE
        }
    }
}
