//! The GPU checks: the real binary on an NVIDIA GPU, with the `onnxruntime-gpu` wheel's library
//! (`REWARD_TEST_GPU_LIB`). `--device cuda` serves, says so in `Info` and `reward_device_info`,
//! takes the GPU default batch, logs its warm-up, binds page-locked memory (bound rows equal to
//! plain ones) and gives the CPU provider's embeddings within cosine 0.999; fp16 twins serve on
//! CUDA; `cuda,cpu` picks CUDA; `cuda:99`, `openvino` and `cuda` on a CPU-only library stop
//! start-up in one line; `tensorrt` serves with an engine cache (built, then read back) and with
//! `--trt-fp16`, or, without TensorRT's libraries, stops start-up in one line.
//!
//! Every GPU test is `#[ignore]`d, so a bare `cargo test` lists them as ignored.
//! `scripts/gpu-check.sh` probes the machine and runs them (`cargo test --test gpu -- --ignored`,
//! or the test binary `tools/gpu_check.py stage` carried), with:
//! - `REWARD_TEST_GPU_LIB`: onnxruntime-gpu's `libonnxruntime.so` (required);
//! - `REWARD_TEST_GPU_MODEL`: the model of the CUDA and TensorRT checks (default models/snake-clip;
//!   the script passes the benchmark ViT-B/32);
//! - `REWARD_TEST_SERVER_BIN`: the server binary (default: cargo's);
//! - `REWARD_TEST_CPU_LIB`: a CPU-only library (default `.venv`'s; without one that check is
//!   skipped: `tests/startup.rs` makes it on every `make test`);
//! - `REWARD_TEST_TENSORRT`: `1` TensorRT must serve, `0` it is not tried, otherwise whether its
//!   provider's libraries load (`ldd`) decides;
//! - `REWARD_TEST_GPU_COSINE_MIN` (0.999); `REWARD_TEST_GPU_THREADS` (2);
//!   `REWARD_TEST_GPU_START_S` (420, the longest a start may take: TensorRT builds engines);
//!   `REWARD_TEST_GPU_STRICT` (`1`: a check skipped for want of TensorRT fails);
//! - `REWARD_TEST_GPU_RECORD`: a file each check appends its result to as one JSON line
//!   (`{"check", "status": "pass" | "fail" | "skipped", "detail"}`), which `tools/gpu_check.py`
//!   reports from.
//!
//! The harness is this file's own, not `common::TestServer`: the staged test binary runs on a
//! machine where the paths cargo compiled in do not exist. One test that is not ignored runs it,
//! and the flags the GPU checks pass, on the CPU provider.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock, mpsc};
use std::time::{Duration, Instant};

use common::{cosine, encoded, frame, norm};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{EmbedRequest, Embedding, InfoRequest, InfoResponse};

/// Least cosine of an fp16 row to the fp32 one (the fp16 twins' bound, `tests/precision.rs`).
const MIN_COSINE_FP16: f32 = 0.999;
/// Least cosine of a bound row to the plain one: the same kernels, only the copies differ.
const MIN_COSINE_BOUND: f32 = 0.99999;

// ---------------------------------------------------------------------------------------------
// Settings and records

/// What the GPU checks run with (the environment, read once).
struct Settings {
    /// onnxruntime-gpu's `libonnxruntime.so`.
    lib: PathBuf,
    /// The model of the CUDA and TensorRT checks.
    model: PathBuf,
    cosine_min: f32,
    strict: bool,
    tensorrt: String,
}

fn env(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

fn settings() -> &'static Settings {
    static SETTINGS: OnceLock<Settings> = OnceLock::new();
    SETTINGS.get_or_init(|| {
        let lib = PathBuf::from(env("REWARD_TEST_GPU_LIB").expect(
            "REWARD_TEST_GPU_LIB is not set: point it at the onnxruntime-gpu wheel's libonnxruntime.so (scripts/gpu-check.sh does)",
        ));
        assert!(
            lib.is_file(),
            "REWARD_TEST_GPU_LIB={} is not a file",
            lib.display()
        );
        let model = env("REWARD_TEST_GPU_MODEL");
        let model = root().join(model.as_deref().unwrap_or("models/snake-clip"));
        assert!(
            model.join("onnx/vision_model.onnx").is_file(),
            "REWARD_TEST_GPU_MODEL={} has no onnx/vision_model.onnx",
            model.display()
        );
        Settings {
            lib,
            model,
            cosine_min: env("REWARD_TEST_GPU_COSINE_MIN").map_or(0.999, |v| v.parse().unwrap()),
            strict: env("REWARD_TEST_GPU_STRICT").as_deref() == Some("1"),
            tensorrt: env("REWARD_TEST_TENSORRT").unwrap_or_else(|| "auto".to_string()),
        }
    })
}

/// The repository root: the working directory where it is one (cargo runs tests there, and the
/// script runs the staged test binary there), else the one cargo compiled in.
fn root() -> PathBuf {
    let cwd = std::env::current_dir().expect("a working directory");
    if cwd.join("proto").is_dir() && cwd.join("models").is_dir() {
        cwd
    } else {
        common::repo()
    }
}

fn server_binary() -> PathBuf {
    env("REWARD_TEST_SERVER_BIN").map_or_else(common::server_binary, PathBuf::from)
}

fn tiny_clip() -> PathBuf {
    root().join("models/tiny-clip")
}

/// One check's result, appended to `REWARD_TEST_GPU_RECORD` when it is dropped: `fail` if the
/// test is panicking (with the panic's first line), `skipped` if [`Check::skip`] was called, else
/// `pass`; with the notes made.
struct Check {
    name: &'static str,
    notes: Vec<String>,
    skipped: bool,
}

thread_local! {
    /// The message of the test thread's last panic, for its check's record.
    static PANIC: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
}

/// Keeps each panic's message in [`PANIC`] (then panics as before).
fn remember_panics() {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let payload = info.payload();
            let message = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            PANIC.with(|p| *p.borrow_mut() = message);
            previous(info);
        }));
    });
}

impl Check {
    fn new(name: &'static str) -> Self {
        remember_panics();
        Self {
            name,
            notes: Vec::new(),
            skipped: false,
        }
    }

    /// Something seen, for the report (and stderr).
    fn note(&mut self, text: impl Into<String>) {
        let text = text.into();
        eprintln!("{}: {text}", self.name);
        self.notes.push(text);
    }

    /// Not checked here, for a reason that is no fault (another check or test covers it).
    fn skip(mut self, why: impl Into<String>) {
        self.note(why);
        self.skipped = true;
    }

    /// Not checked for want of something the machine lacks: a failure under
    /// `REWARD_TEST_GPU_STRICT=1`.
    fn missing(self, why: impl Into<String>) {
        let why = why.into();
        assert!(
            !settings().strict,
            "{}: {why} (REWARD_TEST_GPU_STRICT=1)",
            self.name
        );
        self.skip(why);
    }
}

impl Drop for Check {
    fn drop(&mut self) {
        let status = if std::thread::panicking() {
            let message = PANIC.with(|p| p.borrow().clone());
            let first = message.lines().next().unwrap_or_default();
            self.notes.push(format!(
                "panicked: {}",
                first.chars().take(400).collect::<String>()
            ));
            "fail"
        } else if self.skipped {
            "skipped"
        } else {
            "pass"
        };
        let line = serde_json::json!({
            "check": self.name,
            "status": status,
            "detail": self.notes.join("; "),
        });
        eprintln!("gpu check: {line}");
        if let Some(path) = env("REWARD_TEST_GPU_RECORD") {
            let mut file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .unwrap_or_else(|e| panic!("REWARD_TEST_GPU_RECORD={path}: {e}"));
            writeln!(file, "{line}").unwrap();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The harness: a server process, a start that must fail, embeddings

/// A running `reward-server` (killed when dropped).
struct Server {
    child: Child,
    addr: String,
    metrics_addr: String,
    log: Arc<Mutex<Vec<String>>>,
    /// From spawning to the `listening` line.
    ready: Duration,
}

/// The server binary with `args`, on loopback, from the repository root, without the caller's
/// `REWARD_*` settings.
fn server_command(args: &[&str], rust_log: &str) -> Command {
    let mut command = Command::new(server_binary());
    command
        .args(args)
        .current_dir(root())
        .env("RUST_LOG", rust_log)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (name, _) in std::env::vars_os() {
        if name.to_string_lossy().starts_with("REWARD_") {
            command.env_remove(name);
        }
    }
    command
}

impl Server {
    /// Starts the server on `model` with `lib` and `extra` flags; waits until it listens.
    fn start(lib: &Path, model: &Path, extra: &[&str]) -> Self {
        let (model, lib) = (model.to_str().unwrap(), lib.to_str().unwrap());
        let threads = env("REWARD_TEST_GPU_THREADS").unwrap_or_else(|| "2".to_string());
        let mut args = vec![
            "--model",
            model,
            "--ort-lib",
            lib,
            "--threads",
            threads.as_str(),
        ];
        args.extend(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"]);
        args.extend_from_slice(extra);
        let started = Instant::now();
        let mut child = server_command(&args, "info,ort=warn")
            .spawn()
            .expect("start reward-server");
        let log = Arc::new(Mutex::new(Vec::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = Arc::clone(&log);
        let mut stderr_reader = Some(std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        }));
        let (tx, rx) = mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let limit =
            Duration::from_secs(env("REWARD_TEST_GPU_START_S").map_or(420, |v| v.parse().unwrap()));
        let (mut addr, mut metrics_addr) = (None, String::new());
        while addr.is_none() {
            let left = limit.saturating_sub(started.elapsed());
            let line = match rx.recv_timeout(left) {
                Ok(line) => line,
                Err(e) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    // The process is gone, so its stderr ends: every line is in once the
                    // reader has finished.
                    if let Some(reader) = stderr_reader.take() {
                        let _ = reader.join();
                    }
                    let log = log.lock().unwrap();
                    let why = match e {
                        mpsc::RecvTimeoutError::Timeout => {
                            format!("did not listen within {limit:?}")
                        }
                        mpsc::RecvTimeoutError::Disconnected => "exited before listening".into(),
                    };
                    // Its last line first: where a start-up error stands.
                    panic!(
                        "reward-server {why}: {}\n{args:?}\n{log:?}",
                        log.last().map_or("(no stderr)", String::as_str)
                    );
                }
            };
            if let Some(a) = line.strip_prefix("reward-server listening on ") {
                addr = Some(a.to_string());
            } else if let Some(a) = line.strip_prefix("metrics listening on http://") {
                metrics_addr = a.trim_end_matches("/metrics").to_string();
            }
        }
        Self {
            child,
            addr: addr.unwrap(),
            metrics_addr,
            log,
            ready: started.elapsed(),
        }
    }

    /// Everything the server wrote to stderr so far.
    fn log(&self) -> Vec<String> {
        self.log.lock().unwrap().clone()
    }

    /// The first log line containing `needle`, if any.
    fn logged(&self, needle: &str) -> Option<String> {
        self.log().into_iter().find(|l| l.contains(needle))
    }

    async fn client(&self) -> RewardServiceClient<tonic::transport::Channel> {
        let channel = tonic::transport::Channel::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .expect("connect");
        RewardServiceClient::new(channel).max_decoding_message_size(64 << 20)
    }

    /// The value of one series of `/metrics` (0 when absent).
    fn metric(&self, series: &str) -> f64 {
        let mut s = TcpStream::connect(&self.metrics_addr).expect("connect to /metrics");
        write!(
            s,
            "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
            .map_or(0.0, |v| v.trim().parse().unwrap())
    }

    /// `Info`, and the embeddings of [`images`] and [`TEXTS`] (image rows, text rows).
    async fn embed(&self) -> (InfoResponse, Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let mut client = self.client().await;
        let info = client.info(InfoRequest {}).await.unwrap().into_inner();
        let r = client
            .embed(EmbedRequest {
                images: images(),
                texts: TEXTS.iter().map(|t| t.to_string()).collect(),
            })
            .await
            .unwrap()
            .into_inner();
        (info, rows(r.images), rows(r.texts))
    }

    /// The image rows of `n` images, one request.
    async fn embed_images(&self, n: u32, seed: u32) -> Vec<Vec<f32>> {
        let mut client = self.client().await;
        let r = client
            .embed(EmbedRequest {
                images: (0..n).map(|i| frame(64, 64, seed + i)).collect(),
                texts: vec![],
            })
            .await
            .unwrap()
            .into_inner();
        rows(r.images)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts the server on `device` and returns its stderr's one line: it must exit non-zero at
/// once, without a panic, writing one line (issue 15: "stops start-up with one line").
fn refused(device: &str, lib: &Path) -> String {
    let (model, lib) = (tiny_clip(), lib.to_str().unwrap());
    let model = model.to_str().unwrap();
    let args = [
        "--model",
        model,
        "--listen",
        "127.0.0.1:0",
        "--no-metrics",
        "--device",
        device,
        "--ort-lib",
        lib,
    ];
    let mut child = server_command(&args, "error").spawn().unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("--device {device} started (or hung) instead of stopping");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert!(!status.success(), "--device {device} exited 0: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(
        lines.len(),
        1,
        "--device {device}: not one line: {stderr:?}"
    );
    lines[0].to_string()
}

fn assert_names(line: &str, parts: &[&str]) {
    for part in parts {
        assert!(line.contains(part), "{part:?} missing from {line:?}");
    }
}

const TEXTS: [&str; 4] = [
    "a red snake",
    "a photo of a robot arm",
    "a blue circle",
    "a green snake shaped as the letter L",
];

/// 32 raw frames of many sizes and one JPEG photograph.
fn images() -> Vec<reward_server::proto::Image> {
    let kafka = std::fs::read(root().join("tests/fixtures/franz-kafka.jpg")).unwrap();
    (0..32)
        .map(|i| frame(40 + 3 * i, 64 - i, i))
        .chain([encoded(kafka)])
        .collect()
}

fn rows(embeddings: Vec<Embedding>) -> Vec<Vec<f32>> {
    embeddings.into_iter().map(|e| e.values).collect()
}

/// Least cosine of each row of `a` to the same row of `b`; every row must be unit length.
fn least_cosine(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (x, y))| {
            assert!((norm(x) - 1.0).abs() < 1e-3, "row {i} is not unit length");
            cosine(x, y)
        })
        .fold(f32::INFINITY, f32::min)
}

/// The `elapsed_ms` of the start log's warm-up line, and its batch sizes.
fn warm_up(server: &Server) -> (u64, String) {
    let line = server
        .logged("vision tower warmed up")
        .unwrap_or_else(|| panic!("no warm-up line: {:?}", server.log()));
    let field = |name: &str| {
        let at = line
            .find(name)
            .unwrap_or_else(|| panic!("no {name} in {line:?}"))
            + name.len();
        line[at..].to_string()
    };
    let ms = field("elapsed_ms=");
    let ms = ms[..ms.find(|c: char| !c.is_ascii_digit()).unwrap_or(ms.len())]
        .parse()
        .unwrap();
    let batches = field("batches=");
    (ms, batches[..=batches.find(']').unwrap()].to_string())
}

/// The model's name for the notes.
fn name(model: &Path) -> String {
    model
        .strip_prefix(root())
        .unwrap_or(model)
        .display()
        .to_string()
}

// ---------------------------------------------------------------------------------------------
// CUDA

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn cuda_serves_says_so_and_takes_the_gpu_default_batch() {
    let s = settings();
    let mut check = Check::new("cuda serves");
    let gpu = Server::start(&s.lib, &s.model, &["--device", "cuda"]);
    let (info, images, _) = gpu.embed().await;
    assert_eq!(info.device, "cuda:0", "Info.device");
    assert_eq!(images.len(), 33);
    let max_batch = info.vision.as_ref().unwrap().max_batch;
    assert_eq!(max_batch, 128, "the GPU default --max-batch");
    assert_eq!(
        gpu.metric("reward_device_info{provider=\"cuda:0\"}"),
        1.0,
        "reward_device_info{{provider=\"cuda:0\"}}"
    );
    let (ms, batches) = warm_up(&gpu);
    assert!(batches.ends_with("128]"), "warm-up batches {batches}");
    check.note(format!(
        "{}: Info.device cuda:0, reward_device_info 1, max_batch {max_batch}, ready in {:.1} s, vision warm-up {ms} ms over batches {batches}",
        name(&s.model),
        gpu.ready.as_secs_f64()
    ));
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn cuda_embeddings_match_the_cpu_providers() {
    let s = settings();
    let mut check = Check::new("cuda matches cpu");
    let cpu = Server::start(&s.lib, &s.model, &["--device", "cpu"]);
    let (info, cpu_images, cpu_texts) = cpu.embed().await;
    assert_eq!(info.device, "cpu");
    drop(cpu);
    let gpu = Server::start(&s.lib, &s.model, &["--device", "cuda"]);
    let (info, images, texts) = gpu.embed().await;
    assert_eq!(info.device, "cuda:0");
    let (least_images, least_texts) = (
        least_cosine(&images, &cpu_images),
        least_cosine(&texts, &cpu_texts),
    );
    check.note(format!(
        "{}: least cosine to the CPU provider's rows: images {least_images:.6}, texts {least_texts:.6} (>= {})",
        name(&s.model),
        s.cosine_min
    ));
    assert!(
        least_images >= s.cosine_min,
        "an image row at cosine {least_images}"
    );
    assert!(
        least_texts >= s.cosine_min,
        "a text row at cosine {least_texts}"
    );
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn cuda_binds_page_locked_memory_and_bound_rows_equal_plain_ones() {
    let s = settings();
    let mut check = Check::new("cuda binds page-locked memory");
    // --io-binding auto, the default.
    let bound = Server::start(&s.lib, &s.model, &["--device", "cuda"]);
    let logged = bound
        .logged("execution provider")
        .expect("an execution provider line");
    assert!(
        logged.contains("io_binding=page-locked"),
        "--io-binding auto on CUDA: {logged}"
    );
    let plain = Server::start(
        &s.lib,
        &s.model,
        &["--device", "cuda", "--io-binding", "off"],
    );
    let logged = plain.logged("execution provider").unwrap();
    assert!(logged.contains("io_binding=off"), "{logged}");
    // Growing and shrinking batches: a bound output keeps its first shape, so each is bound afresh.
    let mut least = f32::INFINITY;
    for (i, n) in [1u32, 2, 7, 32, 3, 33, 1, 16].into_iter().enumerate() {
        let seed = 100 * i as u32;
        let (a, b) = (
            bound.embed_images(n, seed).await,
            plain.embed_images(n, seed).await,
        );
        assert_eq!(a.len(), n as usize);
        least = least.min(least_cosine(&a, &b));
    }
    check.note(format!(
        "start log io_binding=page-locked (auto); bound vs plain rows at batches 1 to 33: least cosine {least:.7}"
    ));
    assert!(
        least >= MIN_COSINE_BOUND,
        "a bound row at cosine {least} to the plain one"
    );
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn cuda_serves_fp16_twins_close_to_fp32() {
    let s = settings();
    let mut check = Check::new("cuda serves fp16");
    let fp32 = Server::start(&s.lib, &tiny_clip(), &["--device", "cpu"]);
    let (_, images32, texts32) = fp32.embed().await;
    drop(fp32);
    let fp16 = Server::start(
        &s.lib,
        &tiny_clip(),
        &["--device", "cuda", "--precision", "fp16"],
    );
    let (info, images16, texts16) = fp16.embed().await;
    assert_eq!(
        (info.device.as_str(), info.precision.as_str()),
        ("cuda:0", "fp16")
    );
    let onnx = &info.vision.as_ref().unwrap().onnx_file;
    assert!(onnx.ends_with("onnx/vision_model_fp16.onnx"), "{onnx}");
    let (li, lt) = (
        least_cosine(&images16, &images32),
        least_cosine(&texts16, &texts32),
    );
    check.note(format!(
        "tiny-clip's fp16 twins on cuda:0 against fp32 on the CPU provider: least cosine images {li:.6}, texts {lt:.6} (>= {MIN_COSINE_FP16})"
    ));
    assert!(li >= MIN_COSINE_FP16 && lt >= MIN_COSINE_FP16);
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn cuda_then_cpu_picks_cuda() {
    let s = settings();
    let mut check = Check::new("cuda,cpu picks cuda");
    let server = Server::start(&s.lib, &tiny_clip(), &["--device", "cuda,cpu"]);
    let (info, _, _) = server.embed().await;
    assert_eq!(info.device, "cuda:0", "Info.device");
    assert!(
        server.logged("trying the next one of --device").is_none(),
        "a fallback was logged: {:?}",
        server.log()
    );
    check.note("Info.device cuda:0, no fallback logged");
}

#[test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
fn a_gpu_that_is_not_there_stops_startup_in_one_line() {
    let mut check = Check::new("cuda:99 refused");
    let line = refused("cuda:99", &settings().lib);
    assert!(line.to_lowercase().contains("cuda"), "{line}");
    check.note(line);
}

#[test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
fn openvino_on_the_gpu_library_stops_startup_in_one_line() {
    let mut check = Check::new("openvino refused");
    let line = refused("openvino", &settings().lib);
    assert_names(
        &line,
        &["OpenVINOExecutionProvider", "onnxruntime-openvino"],
    );
    check.note(line);
}

#[test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
fn cuda_on_a_cpu_only_library_stops_startup_in_one_line() {
    settings();
    let mut check = Check::new("cuda on the CPU library refused");
    let lib = env("REWARD_TEST_CPU_LIB")
        .map(PathBuf::from)
        .or_else(|| reward_server::runtime::in_virtualenv(&root().join(".venv")));
    let Some(lib) = lib else {
        return check.skip(
            "no CPU-only library here (REWARD_TEST_CPU_LIB, .venv): tests/startup.rs checks it",
        );
    };
    let line = refused("cuda", &lib);
    assert_names(&line, &["CUDAExecutionProvider", "onnxruntime-gpu"]);
    check.note(line);
}

// ---------------------------------------------------------------------------------------------
// TensorRT

/// What keeps TensorRT's provider from loading beside `lib` (`ldd`'s "not found"), if anything.
fn tensorrt_missing(lib: &Path) -> Option<String> {
    let provider = lib.with_file_name("libonnxruntime_providers_tensorrt.so");
    if !provider.is_file() {
        return Some(format!("no {}", provider.display()));
    }
    let out = match Command::new("ldd").arg(&provider).output() {
        Ok(out) => out,
        Err(e) => return Some(format!("ldd: {e}")),
    };
    let text = String::from_utf8_lossy(&out.stdout);
    let missing: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("not found"))
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    match (missing.is_empty(), out.status.success()) {
        (true, true) => None,
        (true, false) => Some(format!("ldd {} failed", provider.display())),
        (false, _) => Some(format!("{} not found", missing.join(" "))),
    }
}

/// Whether to run TensorRT here: `Err(why)` when not (and `Check::missing` should say so).
fn tensorrt_here() -> Result<(), String> {
    let s = settings();
    if s.tensorrt == "0" {
        return Err("not tried (REWARD_TEST_TENSORRT=0)".into());
    }
    match tensorrt_missing(&s.lib) {
        None => Ok(()),
        Some(why) if s.tensorrt == "1" => {
            panic!(
                "REWARD_TEST_TENSORRT=1 but TensorRT cannot load: {why}: set TRT_LIB_DIR to TensorRT 10's lib folder"
            )
        }
        Some(why) => Err(format!(
            "TensorRT 10's libraries are not here ({why}): set TRT_LIB_DIR"
        )),
    }
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn tensorrt_serves_with_an_engine_cache_or_stops_startup_in_one_line_without_it() {
    let s = settings();
    let mut check = Check::new("tensorrt serves");
    if let Err(why) = tensorrt_here() {
        if s.tensorrt != "0" {
            let mut refusal = Check::new("tensorrt without TensorRT refused");
            let line = refused("tensorrt", &s.lib);
            assert_names(&line, &["TensorrtExecutionProvider"]);
            refusal.note(line);
        }
        return check.missing(why);
    }
    let cpu = Server::start(&s.lib, &s.model, &["--device", "cpu"]);
    let (_, cpu_images, _) = cpu.embed().await;
    drop(cpu);
    let cache = tempfile::tempdir().unwrap();
    let dir = cache.path().to_str().unwrap();
    let mut times = Vec::new();
    for attempt in ["engine build", "engine cache"] {
        let trt = Server::start(
            &s.lib,
            &s.model,
            &[
                "--device",
                "tensorrt",
                "--trt-engine-cache",
                dir,
                "--max-batch",
                "32",
            ],
        );
        let (info, images, _) = trt.embed().await;
        assert_eq!(info.device, "tensorrt:0", "{attempt}: Info.device");
        let least = least_cosine(&images, &cpu_images);
        let (ms, _) = warm_up(&trt);
        check.note(format!(
            "{attempt}: ready in {:.1} s, warm-up {ms} ms, least image cosine to the CPU provider {least:.6}",
            trt.ready.as_secs_f64()
        ));
        assert!(
            least >= s.cosine_min,
            "{attempt}: an image row at cosine {least}"
        );
        let cached = std::fs::read_dir(cache.path()).unwrap().count();
        assert!(cached > 0, "{attempt}: nothing in --trt-engine-cache");
        times.push(trt.ready.as_secs_f64());
    }
    check.note(format!(
        "{}: start-up {:.1} s building the engines, {:.1} s from the cache",
        name(&s.model),
        times[0],
        times[1]
    ));
}

#[tokio::test]
#[ignore = "needs an NVIDIA GPU and the onnxruntime-gpu wheel (REWARD_TEST_GPU_LIB): scripts/gpu-check.sh runs it"]
async fn tensorrt_fp16_serves_close_to_fp32() {
    let s = settings();
    let mut check = Check::new("tensorrt fp16");
    if let Err(why) = tensorrt_here() {
        return check.missing(why);
    }
    let snake = root().join("models/snake-clip");
    let cpu = Server::start(&s.lib, &snake, &["--device", "cpu"]);
    let (_, images32, texts32) = cpu.embed().await;
    drop(cpu);
    let cache = tempfile::tempdir().unwrap();
    let dir = cache.path().to_str().unwrap();
    let trt = Server::start(
        &s.lib,
        &snake,
        &[
            "--device",
            "tensorrt",
            "--trt-fp16",
            "--trt-engine-cache",
            dir,
        ],
    );
    let (info, images16, texts16) = trt.embed().await;
    assert_eq!(info.device, "tensorrt:0");
    let (li, lt) = (
        least_cosine(&images16, &images32),
        least_cosine(&texts16, &texts32),
    );
    check.note(format!(
        "snake-clip, --trt-fp16 against fp32 on the CPU provider: least cosine images {li:.6}, texts {lt:.6} (>= {MIN_COSINE_FP16})"
    ));
    assert!(li >= MIN_COSINE_FP16 && lt >= MIN_COSINE_FP16);
}

// ---------------------------------------------------------------------------------------------
// The harness itself, on the CPU provider (runs in `make test`)

#[tokio::test]
async fn the_harness_and_the_flags_it_passes_work_on_the_cpu_provider() {
    let Some(lib) = reward_server::runtime::in_virtualenv(&root().join(".venv")) else {
        eprintln!("skipped: no .venv with onnxruntime (make venv)");
        return;
    };
    let server = Server::start(
        &lib,
        &tiny_clip(),
        &[
            "--device",
            "cpu",
            "--precision",
            "fp16",
            "--io-binding",
            "off",
            "--max-batch",
            "32",
        ],
    );
    let (info, images, texts) = server.embed().await;
    assert_eq!(
        (info.device.as_str(), info.precision.as_str()),
        ("cpu", "fp16")
    );
    assert_eq!((images.len(), texts.len()), (33, TEXTS.len()));
    assert_eq!(server.embed_images(3, 7).await.len(), 3);
    assert_eq!(server.metric("reward_device_info{provider=\"cpu\"}"), 1.0);
    let logged = server.logged("execution provider").unwrap();
    assert!(logged.contains("io_binding=off"), "{logged}");
    assert!(
        server.logged("vision tower warmed up").is_none(),
        "the CPU provider warms nothing up"
    );
    assert!(
        least_cosine(&images, &images) > 0.99999,
        "rows are unit length"
    );
    let line = refused("cuda", &lib);
    assert_names(&line, &["CUDAExecutionProvider", "onnxruntime-gpu"]);
    assert!(
        tensorrt_missing(&lib).is_some(),
        "TensorRT beside the CPU-only library"
    );
}
