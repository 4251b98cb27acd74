//! The command line of `reward-server`: every serving flag, with its environment twin.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};
use reward_server::device::{CpuBf16, Device, DeviceRequest, OpenVinoPrecision, Provider};
use reward_server::io_binding::IoBindingMode;
use reward_server::model_dir::Precision;
use reward_server::{DEFAULT_MAX_BATCH, EngineConfig, Limits, ServerConfig};

/// A gRPC reward server for robot learning: frozen CLIP (ONNX) with dynamic batching.
#[derive(Parser, Debug)]
#[command(version, about)]
pub struct Args {
    /// Something other than serving.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Log lines as text (colour only on a terminal) or as JSON objects, one a line.
    #[arg(long, env = "REWARD_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text, global = true)]
    pub log_format: LogFormat,
    /// Model directory in the Hugging Face ONNX layout (onnx/vision_model.onnx, onnx/text_model.onnx,
    /// tokenizer.json, preprocessor_config.json, config.json). Required: the repository ships
    /// models/snake-clip (trained on the Snake world); CLIP ViT-B/32 is exported by
    /// tools/export_clip.py (README, "Serving real CLIP ViT-B/32").
    /// Without it: the shipped models/snake-clip, looked for next to the executable's repository
    /// (target/*/ two levels up), then in the working directory.
    #[arg(long, env = "REWARD_MODEL")]
    model: Option<PathBuf>,
    /// Also serve every heads/NAME/head.safetensors inside the model directory as head NAME
    /// (on when --model is not given, so the default model comes with its head).
    #[arg(long, env = "REWARD_MODEL_HEADS")]
    model_heads: bool,
    /// gRPC listen address; port 0 picks a free port (the bound address is printed).
    #[arg(long, env = "REWARD_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "REWARD_METRICS_LISTEN", default_value = "127.0.0.1:9464")]
    metrics_listen: SocketAddr,
    /// Serve no /metrics endpoint.
    #[arg(long, env = "REWARD_NO_METRICS")]
    no_metrics: bool,
    /// Most items in one ONNX run (both towers; default 32 on the CPU, 128 on a GPU). ONNX
    /// Runtime's arena grows to the largest batch.
    #[arg(long, env = "REWARD_MAX_BATCH", value_parser = positive)]
    max_batch: Option<usize>,
    /// Where the towers run: auto (the fastest path the ONNX Runtime library and the machine
    /// have: CUDA, else OpenVINO on x86-64, in bf16 where the CPU has it, else the CPU provider;
    /// checked against the CPU provider at start), or cpu, cuda[:ID], tensorrt[:ID],
    /// openvino[:CPU|GPU|NPU], or a fallback list such as cuda,cpu. An explicit provider the
    /// library or the machine lacks stops start-up unless a later one in the list runs.
    #[arg(long, env = "REWARD_DEVICE", default_value = "auto")]
    device: DeviceRequest,
    /// Lowest fidelity (cosine with the fp32 CPU provider's embeddings of fixed probe images and
    /// texts, checked at start) a path other than the CPU provider may serve at: below it auto
    /// falls back to the CPU provider, an explicit --device refuses to start.
    #[arg(long, env = "REWARD_MIN_FIDELITY", default_value_t = reward_server::DEFAULT_MIN_FIDELITY, value_parser = fidelity)]
    min_fidelity: f32,
    /// TensorRT: keep built engines and the timing cache in this folder, so restarts skip the build.
    #[arg(long, env = "REWARD_TRT_ENGINE_CACHE")]
    trt_engine_cache: Option<PathBuf>,
    /// TensorRT: allow fp16 kernels.
    #[arg(long, env = "REWARD_TRT_FP16")]
    trt_fp16: bool,
    /// OpenVINO: the arithmetic it runs in: fp32, fp16 (GPUs), bf16 (CPUs with AMX or
    /// AVX-512 BF16) or accuracy (the model's own); default OpenVINO's (fp32 on a CPU).
    #[arg(long, env = "REWARD_OPENVINO_PRECISION")]
    openvino_precision: Option<OpenVinoPrecision>,
    /// OpenVINO: keep compiled models in this folder (created if missing; one .blob per tower),
    /// so restarts can skip compiling (README: on the CPU the onnxruntime-openvino wheel cannot
    /// read them back).
    #[arg(long, env = "REWARD_OPENVINO_CACHE_DIR")]
    openvino_cache_dir: Option<PathBuf>,
    /// Bind the vision tower's input and output buffers (ONNX Runtime I/O binding): auto binds
    /// on CUDA and TensorRT, where page-locked host memory saves a staging copy each way; on
    /// binds on every provider (it saves nothing on the CPU); off never binds.
    #[arg(long, env = "REWARD_IO_BINDING", default_value = "auto")]
    io_binding: IoBindingMode,
    /// Every bound a request can make the server spend (docs/resource-bounds.md).
    #[command(flatten)]
    limits: Limits,
    /// Intra-op threads of each ONNX session (default: all cores).
    #[arg(long, env = "REWARD_THREADS", value_parser = positive)]
    threads: Option<usize>,
    /// Let idle ONNX Runtime threads spin for work (faster on dedicated cores; pass false where
    /// cores are shared with other work).
    #[arg(long, env = "REWARD_ORT_SPINNING", default_value_t = true, action = clap::ArgAction::Set)]
    ort_spinning: bool,
    /// Path of libonnxruntime.so (default: ORT_DYLIB_PATH, ./.venv, then python3's onnxruntime).
    #[arg(long, env = "REWARD_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Which twin of the graphs to serve: fp32 (onnx/*.onnx, the default), fp16
    /// (onnx/*_fp16.onnx, from tools/export_clip.py --fp16 or --fp16-only DIR) or int8
    /// (onnx/*_quantized.onnx, from tools/export_clip.py --quantize). All three take and give
    /// the same tensors.
    #[arg(long, env = "REWARD_PRECISION")]
    precision: Option<Precision>,
    /// The same as --precision int8 (onnx/*_quantized.onnx); refused with another --precision.
    #[arg(long, env = "REWARD_QUANTIZED")]
    quantized: bool,
    /// Close client connections after this long (e.g. "5m") so clients re-resolve DNS and spread
    /// over replicas added since; off by default.
    #[arg(long, env = "REWARD_MAX_CONNECTION_AGE", value_parser = humantime::parse_duration)]
    max_connection_age: Option<Duration>,
    /// Most images preprocessed at once (default: all cores).
    #[arg(long, env = "REWARD_DECODE_THREADS", value_parser = positive)]
    decode_threads: Option<usize>,
    /// Most threads of the blocking pool, which preprocesses, reads image headers, tokenizes and
    /// scores attention heads (default: --decode-threads plus all cores); work beyond waits.
    #[arg(long, env = "REWARD_BLOCKING_THREADS", value_parser = positive)]
    blocking_threads: Option<usize>,
    /// Deadline of every request whose caller sets none or a later one (e.g. "60s"; "0s": only
    /// the caller's). Requests past it end DEADLINE_EXCEEDED and their queued jobs are dropped.
    #[arg(long, env = "REWARD_REQUEST_TIMEOUT", default_value = "60s", value_parser = humantime::parse_duration)]
    request_timeout: Duration,
    /// File of API keys, one a line (`#` comments). Every RPC but grpc.health.v1 must then
    /// carry `authorization: Bearer <key>`; the file is re-read when it changes.
    #[arg(long, env = "REWARD_API_KEY_FILE")]
    api_key_file: Option<PathBuf>,
    /// HTTP/2 streams (concurrent requests) one connection may open (SETTINGS_MAX_CONCURRENT_STREAMS).
    #[arg(long, env = "REWARD_MAX_CONCURRENT_STREAMS", default_value_t = 128)]
    max_concurrent_streams: u32,
    /// HTTP/2 streams a peer may reset before the server accepted them, waiting at once on one
    /// connection; more close the connection with GOAWAY ENHANCE_YOUR_CALM (the rapid-reset
    /// defence; h2's own default, 20, also closes honest clients that cancel a burst of calls).
    #[arg(long, env = "REWARD_HTTP2_MAX_PENDING_RESETS", default_value_t = 128, value_parser = clap::value_parser!(u32).range(1..))]
    http2_max_pending_resets: u32,
    /// Interval of HTTP/2 keepalive pings to clients ("0s": none).
    #[arg(long, env = "REWARD_HTTP2_KEEPALIVE_INTERVAL", default_value = "30s", value_parser = humantime::parse_duration)]
    http2_keepalive_interval: Duration,
    /// How long a keepalive ping may go unanswered before the connection is closed.
    #[arg(long, env = "REWARD_HTTP2_KEEPALIVE_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    http2_keepalive_timeout: Duration,
    /// Longest a new connection may take to send the HTTP/2 preface.
    #[arg(long, env = "REWARD_HANDSHAKE_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    handshake_timeout: Duration,
    /// Longest a request's HEADERS may take to complete (a HEADERS frame whose CONTINUATION
    /// frames never end it); the connection is then closed.
    #[arg(long, env = "REWARD_HEADER_TIMEOUT", default_value = "10s", value_parser = humantime::parse_duration)]
    header_timeout: Duration,
    /// Longest a connection may stay open with no request in flight (slow or silent clients).
    #[arg(long, env = "REWARD_IDLE_TIMEOUT", default_value = "5m", value_parser = humantime::parse_duration)]
    idle_timeout: Duration,
    /// Serve gRPC over TLS with this PEM certificate chain (with --tls-key). Re-read when it
    /// changes; established connections keep their certificate.
    #[arg(long, env = "REWARD_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, env = "REWARD_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Require client certificates signed by this PEM CA (mutual TLS); needs --tls-cert.
    #[arg(long, env = "REWARD_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Name each request's tenant by its client certificate's subject common name (needs
    /// mutual TLS: --tls-client-ca). An API key's tenant still wins.
    #[arg(long, env = "REWARD_TENANT_FROM_CLIENT_CERT")]
    tenant_from_client_cert: bool,
    /// Tenants outside the API key file that get their own `tenant` metric label; later ones
    /// share the label `other`, so a caller inventing names cannot grow the metrics.
    #[arg(long, env = "REWARD_MAX_TENANT_LABELS", default_value_t = 32)]
    max_tenant_labels: usize,
    /// After SIGTERM, how long health reports NOT_SERVING while the server still accepts and
    /// serves, before it drains (GOAWAY): time for balancers that poll health to stop routing
    /// here. Kubernetes' preStop and terminationGracePeriodSeconds must cover it plus
    /// --shutdown-grace.
    #[arg(long, env = "REWARD_DRAIN_DELAY", default_value = "0s", value_parser = humantime::parse_duration)]
    drain_delay: Duration,
    /// Longest SIGTERM waits for in-flight requests (e.g. "10s") before closing what is left.
    #[arg(long, env = "REWARD_SHUTDOWN_GRACE", default_value = "10s", value_parser = humantime::parse_duration)]
    shutdown_grace: Duration,
    /// Pad text batches to the full context length instead of their longest row.
    #[arg(long, env = "REWARD_PAD_TEXT_TO_CONTEXT")]
    pad_text_to_context: bool,
    /// A trajectory reward head to serve as NAME=PATH (a `reward-head train` file); repeatable,
    /// or comma-separated in REWARD_HEADS.
    #[arg(long = "head", env = "REWARD_HEADS", value_delimiter = ',', value_parser = parse_head)]
    heads: Vec<(String, PathBuf)>,
    /// A learned prompt to serve as NAME=PATH (a `tools/tune_prompt.py` file; Similarity's
    /// `prompt` names it); repeatable, or comma-separated in REWARD_PROMPTS.
    #[arg(long = "prompt", env = "REWARD_PROMPTS", value_delimiter = ',', value_parser = parse_prompt)]
    prompts: Vec<(String, PathBuf)>,
    /// How often head and prompt files are checked for changes and reloaded (e.g. "1s"; "0s" never).
    #[arg(long, env = "REWARD_HEAD_RELOAD_INTERVAL", default_value = "1s", value_parser = humantime::parse_duration)]
    head_reload_interval: Duration,
    /// How often the allocator's free pages are handed back to the kernel, which keeps resident
    /// memory flat under churn (glibc's malloc_trim; "0s" never).
    #[arg(long, env = "REWARD_MEMORY_TRIM_INTERVAL", default_value = "30s", value_parser = humantime::parse_duration)]
    memory_trim_interval: Duration,
    /// Heap blocks of at least this many bytes get their own mapping, handed back to the kernel
    /// when freed (glibc's mmap threshold, fixed; at most 32 MiB): per-image buffers below it
    /// stay on the heap, batch tensors and huge decodes above it do not; 0 keeps glibc's
    /// threshold, which rises to the largest block freed so far
    #[arg(long, env = "REWARD_MALLOC_MMAP_THRESHOLD", default_value_t = 4 << 20, value_parser = mmap_threshold)]
    malloc_mmap_threshold: usize,
}

/// The shipped models/snake-clip: above the executable (a cargo build's target/<profile>/, so
/// two levels up is the repository), else in the working directory.
fn default_model() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok();
    let above_exe = exe
        .iter()
        .flat_map(|e| e.ancestors().skip(1).take(4))
        .map(|dir| dir.join("models/snake-clip"));
    above_exe
        .chain(std::iter::once(PathBuf::from("models/snake-clip")))
        .find(|dir| dir.join("config.json").is_file())
}

/// The heads a model directory ships: `heads/NAME/head.safetensors`, by name.
fn model_heads(model: &std::path::Path) -> Vec<(String, PathBuf)> {
    let mut found: Vec<(String, PathBuf)> = std::fs::read_dir(model.join("heads"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let file = entry.path().join("head.safetensors");
            let name = entry.file_name().to_str()?.to_string();
            file.is_file().then_some((name, file))
        })
        .collect();
    found.sort();
    found
}

/// A count of at least 1: 0 is refused with the flag's name rather than silently raised.
fn positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A byte count glibc takes as its mmap threshold: at most its 32 MiB ceiling (0: glibc's own).
fn mmap_threshold(s: &str) -> Result<usize, String> {
    let bytes: usize = s.parse().map_err(|e| format!("{e}"))?;
    match bytes <= reward_server::MAX_MMAP_THRESHOLD {
        true => Ok(bytes),
        false => Err(format!(
            "{bytes} bytes is over glibc's largest mmap threshold, {} bytes (32 MiB)",
            reward_server::MAX_MMAP_THRESHOLD
        )),
    }
}

/// A provider's flags without that provider in `--device` do nothing: said once at start-up (a
/// warning, not a refusal: deployments set these through the environment for every device).
/// `openvino` names the OpenVINO flags given.
fn warn_unused_provider_flags(device: &Device, trt: bool, openvino: &[&str]) {
    let has = |f: fn(&Provider) -> bool| device.chain.iter().any(f);
    if trt && !has(|p| matches!(p, Provider::TensorRt { .. })) {
        tracing::warn!(%device, "--trt-engine-cache and --trt-fp16 only apply to --device tensorrt: ignored");
    }
    if !openvino.is_empty() && !has(|p| matches!(p, Provider::OpenVino { .. })) {
        let verb = if openvino.len() == 1 {
            "applies"
        } else {
            "apply"
        };
        tracing::warn!(%device, "{} only {verb} to --device openvino: ignored", openvino.join(" and "));
    }
}

/// bf16 on a CPU without hardware bf16 is far slower than fp32 (OpenVINO emulates it): said at
/// start-up, with what to use instead.
fn warn_slow_bf16(device: &Device, precision: Option<OpenVinoPrecision>) {
    let on_cpu = device
        .chain
        .iter()
        .any(|p| matches!(p, Provider::OpenVino { device_type } if device_type == "CPU"));
    if on_cpu
        && precision == Some(OpenVinoPrecision::Bf16)
        && reward_server::device::cpu_bf16() == Some(CpuBf16::None)
    {
        tracing::warn!(
            "--openvino-precision bf16 on a CPU without hardware bf16 (neither amx_bf16 nor avx512_bf16 in /proc/cpuinfo): OpenVINO emulates bf16 there, far slower than fp32 (about 1/30 of it); use --openvino-precision fp32"
        );
    }
}

/// A fidelity: a cosine from 0 to 1.
fn fidelity(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not a cosine from 0 to 1"))
    }
}

fn parse_head(spec: &str) -> Result<(String, PathBuf), String> {
    reward_server::head_registry::parse_spec(spec)
}

fn parse_prompt(spec: &str) -> Result<(String, PathBuf), String> {
    reward_server::prompts::parse_spec(spec)
}

impl Args {
    /// The server configuration these flags describe; an error says what is missing.
    pub fn into_config(self) -> Result<ServerConfig, String> {
        let defaulted = self.model.is_none();
        let model = match self.model {
            Some(model) => model,
            None => default_model().ok_or(
                "no --model given and the shipped models/snake-clip is neither next to this \
                 executable's repository nor in the working directory: pass --model DIR or set \
                 REWARD_MODEL (README, \"Serving real CLIP ViT-B/32\")",
            )?,
        };
        if defaulted {
            tracing::info!(model = %model.display(), "no --model given: serving the shipped snake-clip");
        }
        let mut heads = self.heads;
        if self.model_heads || defaulted {
            for (name, path) in model_heads(&model) {
                if !heads.iter().any(|(given, _)| *given == name) {
                    heads.push((name, path));
                }
            }
        }

        let mut engine = EngineConfig::new(model);
        engine.precision = Precision::from_flags(self.precision, self.quantized)?;
        engine.ort_lib = self.ort_lib;
        if let Some(t) = self.threads {
            engine.session.threads = t;
        }
        engine.session.spinning = self.ort_spinning;
        if let DeviceRequest::Chain(device) = &self.device {
            warn_unused_provider_flags(
                device,
                self.trt_engine_cache.is_some() || self.trt_fp16,
                &[
                    ("--openvino-precision", self.openvino_precision.is_some()),
                    ("--openvino-cache-dir", self.openvino_cache_dir.is_some()),
                ]
                .iter()
                .filter_map(|(flag, given)| given.then_some(*flag))
                .collect::<Vec<_>>(),
            );
            warn_slow_bf16(device, self.openvino_precision);
        }
        engine.device = self.device;
        engine.min_fidelity = self.min_fidelity;
        engine.session.io_binding = self.io_binding;
        // Without --max-batch, a GPU gets bigger batches once it is known to be the one in use.
        engine.gpu_max_batch = self.max_batch.is_none().then_some(128);
        engine.session.provider_options = reward_server::device::ProviderOptions {
            trt_engine_cache: self.trt_engine_cache,
            trt_fp16: self.trt_fp16,
            openvino_precision: self.openvino_precision,
            openvino_cache_dir: self.openvino_cache_dir,
        };
        engine.max_batch = self.max_batch.unwrap_or(DEFAULT_MAX_BATCH);
        engine.limits = self.limits;
        if let Some(t) = self.decode_threads {
            engine.decode_threads = t;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let blocking_threads = self
            .blocking_threads
            .unwrap_or(engine.decode_threads + cores);
        if blocking_threads < engine.decode_threads {
            return Err(format!(
                "--blocking-threads {blocking_threads} is fewer than --decode-threads {}: preprocessing runs on the blocking pool, so it needs at least as many threads",
                engine.decode_threads
            ));
        }
        engine.pad_text_to_context = self.pad_text_to_context;
        engine.heads = heads;
        engine.prompts = self.prompts;
        Ok(ServerConfig {
            blocking_threads,
            head_reload_interval: (!self.head_reload_interval.is_zero())
                .then_some(self.head_reload_interval),
            memory_trim_interval: (!self.memory_trim_interval.is_zero())
                .then_some(self.memory_trim_interval),
            malloc_mmap_threshold: (self.malloc_mmap_threshold != 0)
                .then_some(self.malloc_mmap_threshold),
            listen: self.listen,
            metrics_listen: (!self.no_metrics).then_some(self.metrics_listen),
            max_connection_age: self.max_connection_age,
            shutdown_grace: self.shutdown_grace,
            drain_delay: self.drain_delay,
            request_timeout: (!self.request_timeout.is_zero()).then_some(self.request_timeout),
            api_key_file: self.api_key_file,
            max_concurrent_streams: self.max_concurrent_streams,
            max_pending_reset_streams: self.http2_max_pending_resets as usize,
            http2_keepalive_interval: (!self.http2_keepalive_interval.is_zero())
                .then_some(self.http2_keepalive_interval),
            http2_keepalive_timeout: self.http2_keepalive_timeout,
            tls: self
                .tls_cert
                .zip(self.tls_key)
                .map(|(cert, key)| reward_server::tls::TlsFiles {
                    cert,
                    key,
                    client_ca: self.tls_client_ca,
                }),
            connections: reward_server::connection::ConnectionLimits {
                handshake_timeout: self.handshake_timeout,
                idle_timeout: self.idle_timeout,
                header_timeout: self.header_timeout,
            },
            tenant_from_client_cert: self.tenant_from_client_cert,
            max_tenant_labels: self.max_tenant_labels,
            engine,
        })
    }
}

/// How log lines are written (stderr).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object a line, for log collectors.
    Json,
}

/// What `reward-server` can do besides serving.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Ask a running server's grpc.health.v1 service whether it is SERVING (exit 0) or not
    /// (exit 1): the container health check and the Kubernetes exec probe when TLS is on.
    Health(crate::health::HealthArgs),
}
