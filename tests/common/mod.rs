//! Starts the real `reward-server` binary on free loopback ports for integration tests.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, mpsc};
use std::time::{Duration, Instant};

use reward_server::proto::reward_service_client::RewardServiceClient;
use tonic::transport::Channel;

/// The repository root (the workspace's, also from the `reward-train` crate's tests).
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .find(|dir| dir.join("proto").is_dir() && dir.join("models").is_dir())
        .expect("the repository root is above the crate")
        .to_path_buf()
}

/// The `reward-server` binary: cargo's own for the server crate's tests; for other crates of the
/// workspace, the one `cargo test --workspace` built next to the test executable.
pub fn server_binary() -> PathBuf {
    if let Some(path) = option_env!("CARGO_BIN_EXE_reward-server") {
        return PathBuf::from(path);
    }
    let exe = std::env::current_exe().expect("the test executable's path");
    let path = exe
        .parent()
        .and_then(Path::parent)
        .map(|dir| dir.join("reward-server"))
        .expect("target/<profile>/deps/<test>");
    assert!(
        path.is_file(),
        "{} is missing: build it first (cargo build --bin reward-server, or run the workspace's tests)",
        path.display()
    );
    path
}

/// The model the tests run on.
pub fn tiny_clip() -> PathBuf {
    repo().join("models/tiny-clip")
}

/// snake-clip, the shipped model with real weights.
pub fn snake_clip() -> PathBuf {
    repo().join("models/snake-clip")
}

/// The `onnxruntime-openvino` wheel's library, for the tests that need it. They are ignored by a
/// bare `cargo test`; `make test` installs the wheel into `.venv-openvino` and runs them with
/// `--ignored`, passing the library in `REWARD_TEST_OPENVINO_LIB` (a path there that does not
/// exist fails the test). Without that variable, `.venv-openvino`'s; panics, saying how to install
/// it, where there is none.
pub fn openvino_lib() -> PathBuf {
    if let Some(path) = std::env::var_os("REWARD_TEST_OPENVINO_LIB").filter(|p| !p.is_empty()) {
        let path = PathBuf::from(path);
        assert!(
            path.is_file(),
            "REWARD_TEST_OPENVINO_LIB={} does not exist: run `make openvino-venv`",
            path.display()
        );
        return path;
    }
    reward_server::runtime::in_virtualenv(&repo().join(".venv-openvino")).unwrap_or_else(|| {
        panic!(
            "no onnxruntime-openvino library: run `make openvino-venv`, or set REWARD_TEST_OPENVINO_LIB"
        )
    })
}

/// How often the waits below look again.
const POLL: Duration = Duration::from_millis(20);

/// Polls `condition` every 20 ms for up to `limit`; whether it came to hold. Async, so that the
/// calls a test has spawned keep running meanwhile.
#[must_use]
pub async fn wait_until(limit: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let started = Instant::now();
    loop {
        if condition() {
            return true;
        }
        if started.elapsed() >= limit {
            return false;
        }
        tokio::time::sleep(POLL).await;
    }
}

/// A running server process, stopped with SIGTERM when dropped.
pub struct TestServer {
    child: Option<Child>,
    /// gRPC address, e.g. `127.0.0.1:40123`.
    pub addr: String,
    /// `/metrics` address.
    pub metrics_addr: String,
    stderr: Mutex<mpsc::Receiver<String>>,
}

impl TestServer {
    /// Starts the server on tiny-clip with `extra` flags.
    pub fn start(extra: &[&str]) -> Self {
        Self::start_with_model(&tiny_clip(), extra)
    }

    /// Starts the server on `model` with `extra` flags and waits until it listens.
    pub fn start_with_model(model: &Path, extra: &[&str]) -> Self {
        Self::start_command(Command::new(server_binary()), model, extra)
    }

    /// Starts the server on tiny-clip with at most `files` open file descriptors.
    pub fn start_with_fd_limit(files: u32, extra: &[&str]) -> Self {
        let mut shell = Command::new("bash");
        shell.args([
            "-c",
            &format!("ulimit -n {files} && exec \"$0\" \"$@\""),
            server_binary().to_str().expect("a UTF-8 path"),
        ]);
        Self::start_command(shell, &tiny_clip(), extra)
    }

    fn start_command(mut command: Command, model: &Path, extra: &[&str]) -> Self {
        let mut child = command
            .arg("--model")
            .arg(model)
            .args([
                "--listen",
                "127.0.0.1:0",
                "--metrics-listen",
                "127.0.0.1:0",
                "--threads",
                "1",
            ])
            .args(extra)
            .current_dir(repo())
            // The reference path unless a test names another: exact figures, fast starts.
            .env("REWARD_DEVICE", "cpu")
            .env("RUST_LOG", "info,ort=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start reward-server");
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        let (err_tx, err_rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = err_tx.send(line);
            }
        });
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let (mut addr, mut metrics_addr) = (None, None);
        while addr.is_none() {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .unwrap_or_else(|_| {
                    panic!(
                        "server did not start; stderr: {:?}",
                        err_rx.try_iter().collect::<Vec<_>>()
                    )
                });
            if let Some(a) = line.strip_prefix("reward-server listening on ") {
                addr = Some(a.to_string());
            } else if let Some(a) = line.strip_prefix("metrics listening on http://") {
                metrics_addr = Some(a.trim_end_matches("/metrics").to_string());
            }
        }
        Self {
            child: Some(child),
            addr: addr.unwrap(),
            metrics_addr: metrics_addr.unwrap_or_default(),
            stderr: Mutex::new(err_rx),
        }
    }

    /// A fresh client connected to this server.
    pub async fn client(&self) -> RewardServiceClient<Channel> {
        RewardServiceClient::new(self.channel().await).max_decoding_message_size(64 << 20)
    }

    /// A channel to this server.
    pub async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .expect("connect")
    }

    /// The text of `/metrics`.
    pub fn metrics(&self) -> String {
        let mut s = TcpStream::connect(&self.metrics_addr).unwrap();
        write!(
            s,
            "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        assert!(out.starts_with("HTTP/1.1 200"), "{out}");
        out
    }

    /// The value of one series in `/metrics` (0 when absent), e.g. `reward_batch_size_count{tower="text"}`.
    pub fn metric(&self, series: &str) -> f64 {
        self.metrics()
            .lines()
            .find_map(|l| {
                l.strip_prefix(series)
                    .and_then(|rest| rest.strip_prefix(' '))
            })
            .map_or(0.0, |v| v.trim().parse().unwrap())
    }

    /// Opens a [`stuck_stream`] and waits until the server counts it in flight: it then holds
    /// one request slot until `--header-timeout`.
    pub async fn hold_a_slot(&self) -> TcpStream {
        let stuck = stuck_stream(&self.addr);
        self.wait_for_metric(
            "reward_requests_in_flight",
            |n| n >= 1.0,
            Duration::from_secs(5),
        )
        .await;
        stuck
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().expect("still running");
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        child.wait().unwrap()
    }

    /// Everything the server wrote to stderr so far.
    pub fn stderr(&self) -> Vec<String> {
        self.stderr.lock().unwrap().try_iter().collect()
    }

    /// Waits up to `limit` for the value of `series` (as [`TestServer::metric`] reads it) to
    /// satisfy `holds`, and returns it; panics, naming the series and its last value, otherwise.
    pub async fn wait_for_metric(
        &self,
        series: &str,
        holds: impl Fn(f64) -> bool,
        limit: Duration,
    ) -> f64 {
        let mut value = self.metric(series);
        let held = wait_until(limit, || {
            value = self.metric(series);
            holds(value)
        })
        .await;
        assert!(held, "{series} is {value}, not as awaited, after {limit:?}");
        value
    }

    /// Waits up to `limit` for a stderr line that contains `needle`; returns the lines read up to
    /// and including it, which [`TestServer::stderr`] does not hand out again. Panics, showing
    /// them, without one.
    pub async fn wait_for_log(&self, needle: &str, limit: Duration) -> Vec<String> {
        let mut lines = Vec::new();
        let found = wait_until(limit, || {
            let stderr = self.stderr.lock().unwrap();
            while let Ok(line) = stderr.try_recv() {
                let found = line.contains(needle);
                lines.push(line);
                if found {
                    return true;
                }
            }
            false
        })
        .await;
        assert!(
            found,
            "no stderr line with {needle:?} within {limit:?}; read: {lines:?}"
        );
        lines
    }

    /// The start log's `execution provider` line (device, precision, I/O binding), taken from
    /// what [`TestServer::stderr`] has not handed out yet; panics, showing those lines, without it.
    pub fn execution_provider_line(&self) -> String {
        let lines = self.stderr();
        lines
            .iter()
            .find(|l| l.contains("execution provider"))
            .unwrap_or_else(|| panic!("no execution provider line: {lines:?}"))
            .clone()
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().unwrap().id()
    }

    /// Peak resident memory of the server process so far (`VmHWM`), in bytes.
    pub fn peak_rss(&self) -> u64 {
        proc_status_number(self.pid(), "VmHWM:") * 1024
    }

    /// Resident memory of the server process now (`VmRSS`), in bytes.
    pub fn rss(&self) -> u64 {
        proc_status_number(self.pid(), "VmRSS:") * 1024
    }

    /// Threads the server process runs now (`Threads` in `/proc/PID/status`).
    pub fn threads(&self) -> u64 {
        proc_status_number(self.pid(), "Threads:")
    }

    /// CPU time the server process has used, user and system, in clock ticks.
    pub fn cpu_ticks(&self) -> u64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid())).unwrap();
        // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
        let rest = &stat[stat.rfind(')').unwrap() + 2..];
        let fields: Vec<&str> = rest.split_whitespace().collect();
        fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
    }

    /// Sends SIGTERM without waiting.
    pub fn signal_term(&self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status();
    }

    /// Waits up to `limit` for the process to exit; `None` if it is still running.
    /// Looks at least once, so `Duration::ZERO` asks whether it has exited already.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                self.child = None;
                return Some(status);
            }
            if started.elapsed() >= limit {
                return None;
            }
            std::thread::sleep(POLL);
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Sends `count` Embed requests at once over one connection, request `i` carrying `images(i)`;
/// returns each outcome in order.
pub async fn concurrent_embeds(
    server: &TestServer,
    count: u32,
    images: impl Fn(u32) -> Vec<reward_server::proto::Image>,
) -> Vec<Result<reward_server::proto::EmbedResponse, tonic::Status>> {
    let channel = server.channel().await;
    let tasks: Vec<_> = (0..count)
        .map(|i| {
            let mut client = RewardServiceClient::new(channel.clone());
            let request = reward_server::proto::EmbedRequest {
                images: images(i),
                texts: vec![],
            };
            tokio::spawn(async move { client.embed(request).await.map(|r| r.into_inner()) })
        })
        .collect();
    let mut outcomes = Vec::with_capacity(tasks.len());
    for t in tasks {
        outcomes.push(t.await.expect("the call task ran"));
    }
    outcomes
}

/// Runs the server binary with `args` and `env` (on loopback, no metrics, from the repository
/// root, without the caller's precision settings) to its exit: (success, exit code, stderr).
/// A panic is a failure of the test, whatever the exit.
pub fn run_to_exit(args: &[&str], env: &[(&str, &str)]) -> (bool, Option<i32>, String) {
    let out = Command::new(server_binary())
        .args(["--listen", "127.0.0.1:0", "--no-metrics"])
        .args(args)
        .current_dir(repo())
        .env_remove("REWARD_PRECISION")
        .env_remove("REWARD_QUANTIZED")
        .env("REWARD_DEVICE", "cpu")
        .envs(env.iter().copied())
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.success(), out.status.code(), stderr)
}

/// The last line of `stderr`: where a start-up error stands.
pub fn last_line(stderr: &str) -> &str {
    stderr.lines().last().unwrap_or_default()
}

/// Copies the files of tiny-clip that the server reads into `to`.
pub fn copy_tiny_clip(to: &Path) {
    std::fs::create_dir_all(to.join("onnx")).unwrap();
    for f in [
        "config.json",
        "preprocessor_config.json",
        "tokenizer.json",
        "onnx/vision_model.onnx",
        "onnx/text_model.onnx",
    ] {
        std::fs::copy(tiny_clip().join(f), to.join(f)).unwrap();
    }
}

/// A number from `/proc/PID/status`, e.g. the `VmHWM:` line in KiB.
fn proc_status_number(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in /proc/{pid}/status"))
}

/// A raw RGB frame of `w x h` whose pixels depend on `seed`.
pub fn frame(w: u32, h: u32, seed: u32) -> reward_server::proto::Image {
    let rgb = (0..w * h)
        .flat_map(|i| {
            let x = i % w;
            let y = i / w;
            [
                ((x * 7 + seed * 31) % 256) as u8,
                ((y * 5 + seed * 17) % 256) as u8,
                (((x + y) * 3 + seed * 13) % 256) as u8,
            ]
        })
        .collect();
    raw(w, h, rgb)
}

/// A raw image message.
pub fn raw(width: u32, height: u32, rgb: Vec<u8>) -> reward_server::proto::Image {
    reward_server::proto::Image {
        data: Some(reward_server::proto::image::Data::Raw(
            reward_server::proto::RawImage { width, height, rgb },
        )),
    }
}

/// An encoded image message.
pub fn encoded(bytes: Vec<u8>) -> reward_server::proto::Image {
    reward_server::proto::Image {
        data: Some(reward_server::proto::image::Data::Encoded(bytes)),
    }
}

/// A PNG file of `img`.
pub fn png(img: image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// Embeds `images` in one request; the image rows, or the error.
pub async fn embed_images(
    server: &TestServer,
    images: Vec<reward_server::proto::Image>,
) -> Result<Vec<Vec<f32>>, tonic::Status> {
    let response = server
        .client()
        .await
        .embed(reward_server::proto::EmbedRequest {
            images,
            texts: vec![],
        })
        .await?;
    Ok(response
        .into_inner()
        .images
        .into_iter()
        .map(|e| e.values)
        .collect())
}

/// Asserts that `result` is INVALID_ARGUMENT with each of `needles` in its message.
pub fn assert_invalid(result: Result<impl std::fmt::Debug, tonic::Status>, needles: &[&str]) {
    let status = result.expect_err("the request must fail");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    for needle in needles {
        assert!(
            status.message().contains(needle),
            "{:?} lacks {needle:?}",
            status.message()
        );
    }
}

/// A Similarity request of `images` against the goal `text`, everything else at its default.
pub fn similarity(
    images: Vec<reward_server::proto::Image>,
    text: &str,
) -> reward_server::proto::SimilarityRequest {
    reward_server::proto::SimilarityRequest {
        images,
        text: text.into(),
        ..Default::default()
    }
}

/// A goal vector of `dim` values, not normalised (the server normalises).
pub fn goal_vector(dim: usize, seed: f32) -> Vec<f32> {
    (0..dim)
        .map(|i| ((i as f32 + seed) * 0.7).sin() * 3.0)
        .collect()
}

/// Writes a learned prompt file (4 context vectors of 8, 10 references) atomically to `path`.
pub fn write_prompt(path: &Path, embedding: &[f32], goal: &str, fingerprint: &str) {
    let context = vec![0.25f32; 4 * 8];
    let bytes = reward_server::prompts::to_bytes(embedding, (&context, 4), goal, 10, fingerprint);
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).unwrap();
    std::fs::rename(tmp, path).unwrap();
}

/// Largest absolute difference of two equally long vectors.
pub fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Euclidean norm.
pub fn norm(a: &[f32]) -> f32 {
    a.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// Cosine similarity of two equally long vectors.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    dot / (norm(a) * norm(b))
}

/// Whether the peer closes `s` within `limit` (EOF or a reset), reading whatever it sends.
pub fn closed_within(s: &mut TcpStream, limit: Duration) -> bool {
    s.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let started = Instant::now();
    let mut buf = [0u8; 1024];
    while started.elapsed() < limit {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
    false
}

/// The HPACK block of a gRPC request's headers for `path`, every field a literal without
/// indexing (so any number of HEADERS frames may carry it).
pub fn grpc_request_headers(path: &str) -> Vec<u8> {
    let mut block = Vec::new();
    for (name, value) in [
        (":method", "POST"),
        (":scheme", "http"),
        (":path", path),
        (":authority", "localhost"),
        ("content-type", "application/grpc"),
        ("te", "trailers"),
    ] {
        block.push(0);
        block.push(name.len() as u8);
        block.extend_from_slice(name.as_bytes());
        block.push(value.len() as u8);
        block.extend_from_slice(value.as_bytes());
    }
    block
}

/// Opens an HTTP/2 connection with one Embed stream whose body never finishes.
pub fn stuck_stream(addr: &str) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").unwrap();
    // An empty SETTINGS frame.
    s.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]).unwrap();
    // HEADERS (END_HEADERS, not END_STREAM).
    let block = grpc_request_headers("/reward.v1.RewardService/Embed");
    let len = block.len() as u32;
    s.write_all(&[
        (len >> 16) as u8,
        (len >> 8) as u8,
        len as u8,
        1,
        4,
        0,
        0,
        0,
        1,
    ])
    .unwrap();
    s.write_all(&block).unwrap();
    // DATA: a gRPC frame header announcing 1000 bytes, then only 3 of them.
    let data = [0u8, 0, 0, 3, 0xe8, 1, 2, 3];
    s.write_all(&[0, 0, data.len() as u8, 0, 0, 0, 0, 0, 1])
        .unwrap();
    s.write_all(&data).unwrap();
    s.flush().unwrap();
    s
}
