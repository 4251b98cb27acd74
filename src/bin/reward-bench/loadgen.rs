//! The load benchmark behind `reward-bench`: raw ONNX throughput against the server's.
//!
//! A batching server is only worth its complexity if it gets close to what the model can do on
//! its own. So one run measures, on the same machine and back to back: `Session::run` at batch 1
//! and 32 (and the text tower padded to its longest row vs to 77 tokens), preprocessing per
//! frame, then the real server binary over loopback with 1, 8 and 64 concurrent single-image
//! callers, and prints the ratios that the README's targets are stated in.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::Serialize;

use reward_server::batcher::BatchModel;
use reward_server::model_dir::ModelDir;
use reward_server::preprocess::{ImageData, Preprocessor};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{Image, RawImage, SimilarityRequest, image::Data};
use reward_server::tokenize::ClipTokenizer;
use reward_server::tower::{SessionOptions, TextTower, VisionTower};

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// Model directory.
    pub model: PathBuf,
    /// Use the int8 graphs.
    pub quantized: bool,
    /// Intra-op threads for raw sessions and the server.
    pub threads: usize,
    /// Seconds each measurement runs.
    pub seconds: f64,
    /// Concurrent caller counts for the server runs.
    pub callers: Vec<usize>,
    /// Let idle ONNX Runtime threads spin (raw sessions and the server).
    pub spinning: bool,
    /// The server's `--max-batch`.
    pub max_batch: usize,
    /// The server's `--max-delay` in milliseconds.
    pub max_delay_ms: u64,
    /// The `reward-server` binary.
    pub server_binary: PathBuf,
    /// ONNX Runtime library, if not found automatically.
    pub ort_lib: Option<PathBuf>,
}

/// Throughput and latency of one measurement.
#[derive(Debug, Clone, Serialize)]
pub struct Run {
    /// What was measured.
    pub name: String,
    /// Items (images or texts) per second.
    pub items_per_second: f64,
    /// Median latency of one call, ms.
    pub p50_ms: f64,
    /// 99th percentile latency of one call, ms.
    pub p99_ms: f64,
    /// Calls measured.
    pub calls: u64,
}

/// Everything one benchmark run found.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Model directory.
    pub model: String,
    /// Whether int8 graphs were used.
    pub quantized: bool,
    /// Threads per session.
    pub threads: usize,
    /// Whether idle ONNX Runtime threads spin.
    pub spinning: bool,
    /// Raw session runs (vision batch 1 and 32, text padded both ways).
    pub raw: Vec<Run>,
    /// Server runs, one per caller count.
    pub server: Vec<Run>,
    /// Median preprocessing time of a 64x64 raw frame, ms.
    pub preprocess_raw64_ms: f64,
    /// Median preprocessing time of a 640x480 JPEG, ms.
    pub preprocess_jpeg640_ms: f64,
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 600_000_000, 3).expect("valid bounds")
}

fn summarize(name: impl Into<String>, h: &Histogram<u64>, items: u64, elapsed: Duration) -> Run {
    Run {
        name: name.into(),
        items_per_second: items as f64 / elapsed.as_secs_f64(),
        p50_ms: h.value_at_quantile(0.5) as f64 / 1e3,
        p99_ms: h.value_at_quantile(0.99) as f64 / 1e3,
        calls: h.len(),
    }
}

/// Calls `f` (which handles `batch` items) repeatedly for `seconds`, after one warm-up call.
fn measure(name: &str, batch: usize, seconds: f64, mut f: impl FnMut()) -> Run {
    f();
    let mut h = histogram();
    let started = Instant::now();
    let mut calls = 0u64;
    while started.elapsed().as_secs_f64() < seconds || calls < 3 {
        let t = Instant::now();
        f();
        h.record(t.elapsed().as_micros().max(1) as u64).ok();
        calls += 1;
    }
    summarize(name, &h, calls * batch as u64, started.elapsed())
}

/// A 64x64 frame like the Snake's renderer produces; `seed` varies the pixels.
pub fn snake_frame(seed: u32) -> (u32, u32, Vec<u8>) {
    let rgb = (0..64u32 * 64)
        .flat_map(|i| {
            let (x, y) = (i % 64, i / 64);
            [
                ((x * 4 + seed * 37) % 256) as u8,
                ((y * 4 + seed * 11) % 256) as u8,
                96,
            ]
        })
        .collect();
    (64, 64, rgb)
}

fn median_ms(n: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut times: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[n / 2]
}

/// Runs the whole benchmark, printing progress to stderr.
pub fn run(config: &BenchConfig) -> anyhow::Result<Report> {
    let model = ModelDir::open(&config.model, config.quantized)?;
    let env = reward_server::runtime::environment(config.ort_lib.as_deref())?;
    let pre = Preprocessor::new(model.image.clone(), u64::MAX);
    let options = SessionOptions {
        spinning: config.spinning,
        ..SessionOptions::cpu(config.threads)
    };

    eprintln!("preprocessing ...");
    let (w, h, rgb) = snake_frame(0);
    let raw64 = ImageData::Raw {
        width: w,
        height: h,
        rgb,
    };
    let preprocess_raw64_ms = median_ms(200, || {
        pre.preprocess(&raw64).expect("raw frame");
    });
    let jpeg = ImageData::Encoded(crate::fixtures::synthetic_jpeg_640x480());
    let preprocess_jpeg640_ms = median_ms(50, || {
        pre.preprocess(&jpeg).expect("jpeg frame");
    });

    let mut raw = Vec::new();
    {
        let mut vision =
            VisionTower::load(&env, &model.vision_onnx, &options, model.image.crop_size)?;
        let tensor = pre.preprocess(&raw64)?;
        for batch in [1usize, 32] {
            eprintln!("raw vision batch {batch} ...");
            let inputs = vec![tensor.clone(); batch];
            raw.push(measure(
                &format!("raw vision batch {batch}"),
                batch,
                config.seconds,
                || {
                    vision.run(&inputs).expect("vision run");
                },
            ));
        }
    }
    {
        let tokenizer = ClipTokenizer::from_file(&model.tokenizer, model.context_length)?;
        let prompts = [
            "a red snake",
            "a green snake shaped as the letter L",
            "a blue circle",
            "a rainbow",
            "a photo of a robot arm",
            "a vertical line",
            "a red W",
            "turn the snake red",
        ];
        let ids: Vec<Vec<i64>> = (0..16)
            .map(|i| {
                tokenizer
                    .encode(prompts[i % prompts.len()])
                    .expect("tokenize")
            })
            .collect();
        for pad_full in [false, true] {
            let name = if pad_full {
                "raw text batch 16, padded to context"
            } else {
                "raw text batch 16, padded to longest"
            };
            eprintln!("{name} ...");
            let mut text = TextTower::load(
                &env,
                &model.text_onnx,
                &options,
                model.context_length,
                pad_full,
            )?;
            raw.push(measure(name, ids.len(), config.seconds, || {
                text.run(&ids).expect("text run");
            }));
        }
    }

    let server = serve(config)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let mut server_runs = Vec::new();
    for &callers in &config.callers {
        eprintln!("server, {callers} concurrent callers ...");
        server_runs.push(runtime.block_on(load(&server.addr, callers, config.seconds))?);
    }
    drop(server);
    Ok(Report {
        model: config.model.display().to_string(),
        quantized: config.quantized,
        threads: config.threads,
        spinning: config.spinning,
        raw,
        server: server_runs,
        preprocess_raw64_ms,
        preprocess_jpeg640_ms,
    })
}

/// A server process started by the benchmark, killed when dropped.
pub struct Served {
    /// The process.
    pub child: Child,
    /// Its gRPC address.
    pub addr: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts the configured server binary on a free port and waits until it listens.
pub fn serve(config: &BenchConfig) -> anyhow::Result<Served> {
    let mut cmd = Command::new(&config.server_binary);
    cmd.arg("--model")
        .arg(&config.model)
        .args(["--listen", "127.0.0.1:0", "--no-metrics"])
        .args(["--threads", &config.threads.to_string()])
        .args(["--ort-spinning", &config.spinning.to_string()])
        .args(["--max-batch", &config.max_batch.to_string()])
        .args(["--max-delay", &format!("{}ms", config.max_delay_ms)])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if config.quantized {
        cmd.arg("--quantized");
    }
    if let Some(lib) = &config.ort_lib {
        cmd.arg("--ort-lib").arg(lib);
    }
    let mut child = cmd
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start {}: {e}", config.server_binary.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = BufReader::new(stdout).lines();
    let addr = loop {
        match lines.next() {
            Some(Ok(line)) => {
                if let Some(a) = line.strip_prefix("reward-server listening on ") {
                    break a.to_string();
                }
            }
            _ => anyhow::bail!("reward-server exited before listening"),
        }
    };
    std::thread::spawn(move || for _ in lines {});
    Ok(Served { child, addr })
}

async fn load(addr: &str, callers: usize, seconds: f64) -> anyhow::Result<Run> {
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?;
    // Each caller is a training worker with its own connection.
    let mut clients = Vec::with_capacity(callers);
    for _ in 0..callers {
        clients.push(RewardServiceClient::new(endpoint.connect().await?));
    }
    let warmup = Duration::from_secs_f64(1.5);
    let started = Instant::now() + warmup;
    let deadline = started + Duration::from_secs_f64(seconds);
    let tasks: Vec<_> = clients
        .into_iter()
        .enumerate()
        .map(|(i, mut client)| {
            tokio::spawn(async move {
                let (width, height, rgb) = snake_frame(i as u32);
                let request = SimilarityRequest {
                    images: vec![Image {
                        data: Some(Data::Raw(RawImage { width, height, rgb })),
                    }],
                    text: "a red snake".into(),
                    ..Default::default()
                };
                let mut h = histogram();
                loop {
                    let t = Instant::now();
                    if t >= deadline {
                        break;
                    }
                    client.similarity(request.clone()).await?;
                    if t >= started {
                        h.record(t.elapsed().as_micros().max(1) as u64).ok();
                    }
                }
                Ok::<_, tonic::Status>(h)
            })
        })
        .collect();
    let mut all = histogram();
    for t in tasks {
        all.add(t.await??).ok();
    }
    let elapsed = deadline.saturating_duration_since(started);
    Ok(summarize(
        format!("server, {callers} callers"),
        &all,
        all.len(),
        elapsed,
    ))
}

/// The report as the README's table, with the ratios the targets are stated in.
pub fn render(report: &Report) -> String {
    let mut out = format!(
        "model {} ({}), {} thread(s) per session, spinning {}\n\n| measurement | items/s | p50 ms | p99 ms |\n|---|---:|---:|---:|\n",
        report.model,
        if report.quantized { "int8" } else { "fp32" },
        report.threads,
        report.spinning
    );
    for r in report.raw.iter().chain(&report.server) {
        out += &format!(
            "| {} | {:.1} | {:.2} | {:.2} |\n",
            r.name, r.items_per_second, r.p50_ms, r.p99_ms
        );
    }
    let find = |name: &str| {
        report
            .raw
            .iter()
            .chain(&report.server)
            .find(|r| r.name == name)
    };
    if let Some(b32) = find("raw vision batch 32") {
        let per_image_ms = 1e3 / b32.items_per_second;
        out += &format!(
            "\npreprocessing: 64x64 raw frame {:.3} ms ({:.1}% of the {:.1} ms per-image inference at batch 32), 640x480 JPEG {:.3} ms ({:.1}%)\n",
            report.preprocess_raw64_ms,
            100.0 * report.preprocess_raw64_ms / per_image_ms,
            per_image_ms,
            report.preprocess_jpeg640_ms,
            100.0 * report.preprocess_jpeg640_ms / per_image_ms,
        );
        for s in &report.server {
            out += &format!(
                "{}: {:.1}% of raw batch-32 throughput\n",
                s.name,
                100.0 * s.items_per_second / b32.items_per_second
            );
        }
    }
    if let (Some(b1), Some(s1)) = (
        find("raw vision batch 1"),
        report.server.iter().find(|r| r.name == "server, 1 callers"),
    ) {
        out += &format!(
            "1 caller p50 minus raw batch-1 p50: {:+.2} ms\n",
            s1.p50_ms - b1.p50_ms
        );
    }
    if let (Some(l), Some(f)) = (
        find("raw text batch 16, padded to longest"),
        find("raw text batch 16, padded to context"),
    ) {
        out += &format!(
            "text padded to longest row: {:.2}x the throughput of padding to the context\n",
            l.items_per_second / f.items_per_second
        );
    }
    out
}

/// The `reward-server` binary next to the running executable.
pub fn sibling_server_binary() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_default()
        .join("reward-server")
}
