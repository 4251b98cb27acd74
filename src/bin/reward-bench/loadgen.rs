//! The load benchmark behind `reward-bench`: raw ONNX throughput against the server's.
//!
//! A batching server is only worth its complexity if it gets close to what the model can do on
//! its own. So one run measures, on the same machine: `Session::run` at batch 1 and 32 (and the
//! text tower padded to its longest row vs to 77 tokens), preprocessing per frame, a plain Python
//! onnxruntime session at batch 32 when one is installed, and the real server binary over
//! loopback with 1, 8 and 64 concurrent single-image callers. These VMs drift 20-40% between
//! minutes, so the windows are interleaved in rounds (raw, Python, server, raw, Python, server,
//! ...), each server window's ratio is taken against the baselines of its own round, and the
//! medians are printed. A call that straddles a window's edge counts by the share of it inside
//! the window, so the 64-caller figure does not move in steps of a whole batch.
//!
//! With `--device` other than cpu, a second raw vision session runs on that device from the same
//! ONNX Runtime library, measured in every round right after the CPU one (cpu batch 1, cpu batch
//! 32, device batch 1, device batch 32), and the server serves on the device; the device's
//! speed-up over the CPU provider and each server run's share of both raw sessions are taken
//! within each round, so the machine's drift moves both sides alike. (A fallback list that ends
//! on the CPU, such as `cuda,cpu` on a library without CUDA, measures the CPU provider only.)

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::Serialize;

use reward_server::batcher::BatchModel;
use reward_server::clip_model::{SessionOptions, TextTower, VisionTower};
use reward_server::device::{Device, Provider, ProviderOptions};
use reward_server::io_binding::IoBindingMode;
use reward_server::model_dir::{ModelDir, Precision};
use reward_server::preprocess::{ImageData, Preprocessor};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{Image, RawImage, SimilarityRequest, image::Data};
use reward_server::tokenize::ClipTokenizer;

use super::auto_path::{AutoPath, AutoReport, serve_auto};
use super::stages::{Stages, scrape};

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// Model directory.
    pub model: PathBuf,
    /// Which graphs to measure (fp32, fp16 or int8).
    pub precision: Precision,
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
    /// Where the server runs and, unless it is cpu, a second raw vision session.
    pub device: Device,
    /// Settings of the device's provider (raw session and server).
    pub provider_options: ProviderOptions,
    /// The server's `--io-binding`.
    pub io_binding: IoBindingMode,
    /// Also run raw vision through I/O binding beside the plain session, in the same rounds.
    pub compare_io_binding: bool,
    /// Rounds of interleaved windows.
    pub rounds: usize,
    /// Python interpreter with onnxruntime for the plain reference (`None`: skip it).
    pub python: Option<PathBuf>,
    /// Also run the server on `--device auto`, in the same rounds (`--also-auto`).
    pub also_auto: bool,
    /// The server's `--device` when it is not `device` (the auto server's "auto").
    pub server_device: Option<String>,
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
    /// Calls refused with RESOURCE_EXHAUSTED (retried after their `RetryInfo` delay).
    pub refused: u64,
}

/// Everything one benchmark run found.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Model directory.
    pub model: String,
    /// Which graphs were measured: "fp32", "fp16" or "int8".
    pub precision: String,
    /// The `--device` the server ran with, as given ("cpu" by default; a fallback list such as
    /// "cuda:0,cpu" whole).
    pub device: String,
    /// Threads per session.
    pub threads: usize,
    /// Whether idle ONNX Runtime threads spin.
    pub spinning: bool,
    /// Rounds of interleaved windows the medians are over.
    pub rounds: usize,
    /// Raw session runs (vision batch 1 and 32 on the CPU provider, then on the device when it
    /// is not cpu, then text padded both ways on the CPU), medians over rounds.
    pub raw: Vec<Run>,
    /// The device's raw vision session against the CPU provider's, when `--device` got a
    /// provider other than the CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_vs_cpu: Option<DeviceRatio>,
    /// The bound raw vision session against the plain one on the same provider, with
    /// `--compare-io-binding`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub io_binding_vs_plain: Option<BindingRatio>,
    /// The plain Python onnxruntime session at vision batch 32, median over rounds.
    pub python_batch32: Option<Run>,
    /// Server runs, one per caller count, medians over rounds.
    pub server: Vec<Run>,
    /// Each server run as a share of the baselines of its own round, medians over rounds.
    pub ratios: Vec<Ratio>,
    /// The server on `--device auto` (`--also-auto`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub auto: Option<AutoReport>,
    /// The lone caller's mean call, stage by stage, when a 1-caller window ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lone_caller: Option<Stages>,
    /// Median preprocessing time of a 64x64 raw frame, ms.
    pub preprocess_raw64_ms: f64,
    /// Median preprocessing time of a 640x480 JPEG, ms.
    pub preprocess_jpeg640_ms: f64,
}

/// One server run's throughput as a share of the baselines measured in the same round.
#[derive(Debug, Clone, Serialize)]
pub struct Ratio {
    /// The server run.
    pub name: String,
    /// Median over rounds of server / raw vision batch 32 (this process's own session on the CPU
    /// provider, whatever the device).
    pub of_raw_batch32: f64,
    /// Median over rounds of server / raw vision batch 1 on the CPU provider: what a lone
    /// caller keeps of a plain batch-1 loop.
    pub of_raw_batch1: f64,
    /// Median over rounds of server / raw vision batch 32 on the device, when it was measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub of_device_raw_batch32: Option<f64>,
    /// Median over rounds of server / raw vision batch 1 on the device, when it was measured:
    /// what a lone caller keeps of a plain batch-1 loop on the provider it is served on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub of_device_raw_batch1: Option<f64>,
    /// Median over rounds of server / Python onnxruntime batch 32, when measured.
    pub of_python_batch32: Option<f64>,
}

/// The device's raw vision throughput over the CPU provider's, both from the same library.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceRatio {
    /// The provider the device's session ran on (e.g. "openvino:CPU").
    pub provider: String,
    /// Median over rounds of device / CPU items per second at batch 1.
    pub raw_batch1: f64,
    /// Median over rounds of device / CPU items per second at batch 32.
    pub raw_batch32: f64,
}

/// A bound raw vision session's throughput over the plain one's, on the same provider.
#[derive(Debug, Clone, Serialize)]
pub struct BindingRatio {
    /// The provider both sessions ran on.
    pub provider: String,
    /// Where the bound buffers lived ("page-locked" or "ordinary").
    pub memory: String,
    /// Median over rounds of bound / plain items per second at batch 1.
    pub raw_batch1: f64,
    /// Median over rounds of bound / plain items per second at batch 32.
    pub raw_batch32: f64,
}

pub fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// The median run of several of the same measurement (each figure its own median).
fn median_run(runs: &[Run]) -> Run {
    Run {
        name: runs[0].name.clone(),
        items_per_second: median(runs.iter().map(|r| r.items_per_second).collect()),
        p50_ms: median(runs.iter().map(|r| r.p50_ms).collect()),
        p99_ms: median(runs.iter().map(|r| r.p99_ms).collect()),
        calls: runs.iter().map(|r| r.calls).sum(),
        refused: runs.iter().map(|r| r.refused).sum(),
    }
}

pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 600_000_000, 3).expect("valid bounds")
}

fn summarize(name: impl Into<String>, h: &Histogram<u64>, items: u64, elapsed: Duration) -> Run {
    Run {
        name: name.into(),
        items_per_second: items as f64 / elapsed.as_secs_f64(),
        p50_ms: h.value_at_quantile(0.5) as f64 / 1e3,
        p99_ms: h.value_at_quantile(0.99) as f64 / 1e3,
        calls: h.len(),
        refused: 0,
    }
}

/// Calls `f` (which handles `batch` items) repeatedly for `seconds`, after one warm-up call; the
/// first call that fails ends the measurement with its error, naming it.
fn measure(
    name: &str,
    batch: usize,
    seconds: f64,
    mut f: impl FnMut() -> Result<(), String>,
) -> anyhow::Result<Run> {
    let mut call = || f().map_err(|e| anyhow::anyhow!("{name}: {e}"));
    call()?;
    let mut h = histogram();
    let started = Instant::now();
    let mut calls = 0u64;
    while started.elapsed().as_secs_f64() < seconds || calls < 3 {
        let t = Instant::now();
        call()?;
        h.record(t.elapsed().as_micros().max(1) as u64).ok();
        calls += 1;
    }
    Ok(summarize(name, &h, calls * batch as u64, started.elapsed()))
}

/// One round's raw vision windows on `tower` at batch 1 and 32, named "raw vision batch N"
/// followed by `suffix` (which provider, how it is bound).
fn raw_vision(
    tower: &mut VisionTower,
    tensor: &[f32],
    seconds: f64,
    round: &str,
    suffix: &str,
) -> anyhow::Result<Vec<Run>> {
    [1usize, 32]
        .into_iter()
        .map(|batch| {
            let name = format!("raw vision batch {batch}{suffix}");
            eprintln!("{round}: {name} ...");
            let inputs = vec![tensor.to_vec(); batch];
            measure(&name, batch, seconds, || tower.run(&inputs).map(drop))
        })
        .collect()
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
    let model = ModelDir::open(&config.model, config.precision)?;
    let env = reward_server::runtime::environment(config.ort_lib.as_deref())?;
    let pre = Preprocessor::new(model.image.clone(), u64::MAX);
    // Raw sessions measure plain Session::run; the bound one (--compare-io-binding) is beside it.
    let options = SessionOptions {
        spinning: config.spinning,
        io_binding: IoBindingMode::Off,
        ..SessionOptions::cpu(config.threads)
    };
    // The device's session first, so a provider that cannot start ends the run with its one-line
    // start-up error before anything is measured.
    let device = device_session(config, &env, &model, &options)?;
    let (preprocess_raw64_ms, preprocess_jpeg640_ms) = preprocessing(&pre);
    let text = raw_text(config, &env, &model, &options)?;
    let cpu = VisionTower::load(&env, &model.vision_onnx, &options, model.image.crop_size)?;
    let bound = bound_session(config, &env, &model, &options, device.as_ref())?;
    let (w, h, rgb) = snake_frame(0);
    let tensor = pre.preprocess(&ImageData::Raw {
        width: w,
        height: h,
        rgb,
    })?;
    let mut sessions = RawSessions { cpu, device, bound };
    let rounds = Rounds::measure(config, &model, &mut sessions, &tensor)?;
    Ok(rounds.report(config, text, preprocess_raw64_ms, preprocess_jpeg640_ms))
}

/// The raw vision session on `--device`, when it is not the CPU provider.
fn device_session(
    config: &BenchConfig,
    env: &ort::environment::Environment,
    model: &ModelDir,
    options: &SessionOptions,
) -> anyhow::Result<Option<VisionTower>> {
    if config.device == Device::default() {
        return Ok(None);
    }
    eprintln!("vision session on --device {} ...", config.device);
    let device_options = SessionOptions {
        device: config.device.clone(),
        provider_options: config.provider_options.clone(),
        ..options.clone()
    };
    let tower = VisionTower::load(
        env,
        &model.vision_onnx,
        &device_options,
        model.image.crop_size,
    )?;
    if *tower.provider() == Provider::Cpu {
        // A fallback list that ended on the CPU: its runs would repeat the CPU provider's.
        eprintln!(
            "--device {} fell back to the CPU provider: raw vision runs there only",
            config.device
        );
        return Ok(None);
    }
    eprintln!(
        "raw vision runs on {} beside the CPU provider",
        tower.provider()
    );
    Ok(Some(tower))
}

/// The bound twin (`--compare-io-binding`) of the device's raw session (the CPU provider's when
/// there is none), with the memory it binds.
fn bound_session(
    config: &BenchConfig,
    env: &ort::environment::Environment,
    model: &ModelDir,
    options: &SessionOptions,
    device: Option<&VisionTower>,
) -> anyhow::Result<Option<(VisionTower, String)>> {
    if !config.compare_io_binding {
        return Ok(None);
    }
    let provider = device.map_or(&Provider::Cpu, |t| t.provider());
    let bound_options = SessionOptions {
        device: Device {
            chain: vec![provider.clone()],
        },
        provider_options: config.provider_options.clone(),
        io_binding: IoBindingMode::On,
        ..options.clone()
    };
    let tower = VisionTower::load(
        env,
        &model.vision_onnx,
        &bound_options,
        model.image.crop_size,
    )?;
    let memory = tower
        .io_binding()
        .expect("--io-binding on binds")
        .to_string();
    eprintln!("raw vision also runs bound ({memory} memory) on {provider}");
    Ok(Some((tower, memory)))
}

/// Median preprocessing times of a 64x64 raw frame and a 640x480 JPEG, in milliseconds.
fn preprocessing(pre: &Preprocessor) -> (f64, f64) {
    eprintln!("preprocessing ...");
    let (w, h, rgb) = snake_frame(0);
    let raw64 = ImageData::Raw {
        width: w,
        height: h,
        rgb,
    };
    let raw_ms = median_ms(200, || {
        pre.preprocess(&raw64).expect("raw frame");
    });
    let jpeg = ImageData::Encoded(crate::fixtures::synthetic_jpeg_640x480());
    let jpeg_ms = median_ms(50, || {
        pre.preprocess(&jpeg).expect("jpeg frame");
    });
    (raw_ms, jpeg_ms)
}

/// The raw text tower at batch 16, padded to the longest row and to the context.
fn raw_text(
    config: &BenchConfig,
    env: &ort::environment::Environment,
    model: &ModelDir,
    options: &SessionOptions,
) -> anyhow::Result<Vec<Run>> {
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
    let mut runs = Vec::new();
    for pad_full in [false, true] {
        let name = if pad_full {
            "raw text batch 16, padded to context"
        } else {
            "raw text batch 16, padded to longest"
        };
        eprintln!("{name} ...");
        let mut text = TextTower::load(
            env,
            &model.text_onnx,
            options,
            model.context_length,
            pad_full,
        )?;
        runs.push(measure(name, ids.len(), config.seconds, || {
            text.run(&ids).map(drop)
        })?);
    }
    Ok(runs)
}

/// The raw vision sessions measured in every round.
struct RawSessions {
    /// The CPU provider's.
    cpu: VisionTower,
    /// `--device`'s, when it is not the CPU provider.
    device: Option<VisionTower>,
    /// The bound twin, with the memory it binds.
    bound: Option<(VisionTower, String)>,
}

/// Every round's windows: `[round][window]`.
struct Rounds {
    count: usize,
    /// CPU raw batch 1, batch 32.
    raw: Vec<Vec<Run>>,
    /// The device's raw batch 1, batch 32 (empty rows without a device).
    device: Vec<Vec<Run>>,
    /// The bound session's raw batch 1, batch 32 (empty rows without one).
    bound: Vec<Vec<Run>>,
    /// The Python reference at batch 32, while it works.
    python: Vec<Option<Run>>,
    /// The server, one window per caller count.
    server: Vec<Vec<Run>>,
    /// The server on `--device auto`, one window per caller count (empty rows without it).
    auto: Vec<Vec<Run>>,
    /// The lone caller's stages, per round with a 1-caller window.
    stages: Vec<Stages>,
    /// What auto chose, with `--also-auto`.
    auto_path: Option<AutoPath>,
    device_provider: Option<String>,
    bound_provider: Option<(String, String)>,
}

impl Rounds {
    /// Measures `--rounds` interleaved rounds: raw sessions, Python, then the server.
    fn measure(
        config: &BenchConfig,
        model: &ModelDir,
        sessions: &mut RawSessions,
        tensor: &[f32],
    ) -> anyhow::Result<Self> {
        let server = serve(config)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()?;
        let auto = match config.also_auto {
            true => Some(serve_auto(config, &runtime)?),
            false => None,
        };
        let count = config.rounds.max(1);
        let mut python_ok = config.python.is_some();
        let mut rounds = Rounds {
            count,
            raw: Vec::new(),
            device: Vec::new(),
            bound: Vec::new(),
            python: Vec::new(),
            server: Vec::new(),
            auto: Vec::new(),
            stages: Vec::new(),
            auto_path: auto.as_ref().map(|(_, path)| path.clone()),
            device_provider: sessions.device.as_ref().map(|t| t.provider().to_string()),
            bound_provider: sessions
                .bound
                .as_ref()
                .map(|(t, memory)| (t.provider().to_string(), memory.clone())),
        };
        for round in 1..=count {
            let label = format!("round {round}/{count}");
            let seconds = config.seconds;
            rounds
                .raw
                .push(raw_vision(&mut sessions.cpu, tensor, seconds, &label, "")?);
            rounds.device.push(match sessions.device.as_mut() {
                Some(tower) => {
                    let on = format!(" on {}", tower.provider());
                    raw_vision(tower, tensor, seconds, &label, &on)?
                }
                None => Vec::new(),
            });
            rounds.bound.push(match sessions.bound.as_mut() {
                Some((tower, memory)) => {
                    let on = format!(" on {}, bound ({memory})", tower.provider());
                    raw_vision(tower, tensor, seconds, &label, &on)?
                }
                None => Vec::new(),
            });
            let python = match (&config.python, python_ok) {
                (Some(python), true) => {
                    eprintln!("{label}: Python onnxruntime batch 32 ...");
                    match python_reference(python, &model.vision_onnx, config) {
                        Ok(run) => Some(run),
                        Err(e) => {
                            eprintln!("no Python reference: {e:#}");
                            python_ok = false;
                            None
                        }
                    }
                }
                _ => None,
            };
            rounds.python.push(python);
            let mut this_server = Vec::new();
            for &callers in &config.callers {
                eprintln!("{label}: server, {callers} concurrent callers ...");
                let lone = if callers == 1 {
                    server.metrics.as_deref()
                } else {
                    None
                };
                let before = lone.map(scrape).transpose()?;
                let run = runtime.block_on(load(&server.addr, callers, seconds))?;
                if let (Some(addr), Some(before)) = (lone, before) {
                    let after = scrape(addr)?;
                    // The raw session on the provider the server serves on: the device's, if any.
                    let raw = rounds.device[round - 1]
                        .first()
                        .unwrap_or(&rounds.raw[round - 1][0]);
                    let raw_batch1 = raw.items_per_second;
                    eprintln!("{label}: server, 1 caller of Health/Check (the gRPC floor) ...");
                    let floor = runtime.block_on(floor_ms(&server.addr, seconds / 2.0))?;
                    rounds.stages.push(Stages::between(
                        &before,
                        &after,
                        1e3 / run.items_per_second,
                        1e3 / raw_batch1,
                        floor,
                    ));
                }
                this_server.push(run);
            }
            rounds.server.push(this_server);
            let mut this_auto = Vec::new();
            if let Some((served, path)) = &auto {
                for &callers in &config.callers {
                    eprintln!(
                        "{label}: server on auto ({}), {callers} concurrent callers ...",
                        path.device
                    );
                    let mut run = runtime.block_on(load(&served.addr, callers, seconds))?;
                    run.name = format!("server on auto ({}), {callers} callers", path.device);
                    this_auto.push(run);
                }
            }
            rounds.auto.push(this_auto);
        }
        Ok(rounds)
    }

    /// The median over rounds of window `i` of `rows`.
    fn column(rows: &[Vec<Run>], i: usize) -> Run {
        median_run(&rows.iter().map(|r| r[i].clone()).collect::<Vec<_>>())
    }

    /// The median over rounds of `f(round)`.
    fn over(&self, f: impl Fn(usize) -> f64) -> f64 {
        median((0..self.count).map(f).collect())
    }

    /// The report: medians of every window, and each ratio taken within its round.
    fn report(
        &self,
        config: &BenchConfig,
        mut raw: Vec<Run>,
        preprocess_raw64_ms: f64,
        preprocess_jpeg640_ms: f64,
    ) -> Report {
        let device_runs = if self.device_provider.is_some() { 2 } else { 0 };
        let bound_runs = if self.bound_provider.is_some() { 2 } else { 0 };
        raw.splice(
            0..0,
            (0..2)
                .map(|i| Self::column(&self.raw, i))
                .chain((0..device_runs).map(|i| Self::column(&self.device, i)))
                .chain((0..bound_runs).map(|i| Self::column(&self.bound, i))),
        );
        let ips = |rows: &[Vec<Run>], r: usize, i: usize| rows[r][i].items_per_second;
        let device_vs_cpu = self.device_provider.as_ref().map(|provider| DeviceRatio {
            provider: provider.clone(),
            raw_batch1: self.over(|r| ips(&self.device, r, 0) / ips(&self.raw, r, 0)),
            raw_batch32: self.over(|r| ips(&self.device, r, 1) / ips(&self.raw, r, 1)),
        });
        // The plain session the bound one is compared with: the device's, or the CPU provider's.
        let plain = if self.device_provider.is_some() {
            &self.device
        } else {
            &self.raw
        };
        let io_binding_vs_plain =
            self.bound_provider
                .as_ref()
                .map(|(provider, memory)| BindingRatio {
                    provider: provider.clone(),
                    memory: memory.clone(),
                    raw_batch1: self.over(|r| ips(&self.bound, r, 0) / ips(plain, r, 0)),
                    raw_batch32: self.over(|r| ips(&self.bound, r, 1) / ips(plain, r, 1)),
                });
        let python: Option<Vec<Run>> = self.python.iter().cloned().collect();
        let ratios = (0..config.callers.len())
            .map(|i| Ratio {
                name: self.server[0][i].name.clone(),
                of_raw_batch32: self.over(|r| ips(&self.server, r, i) / ips(&self.raw, r, 1)),
                of_raw_batch1: self.over(|r| ips(&self.server, r, i) / ips(&self.raw, r, 0)),
                of_device_raw_batch32: self
                    .device_provider
                    .as_ref()
                    .map(|_| self.over(|r| ips(&self.server, r, i) / ips(&self.device, r, 1))),
                of_device_raw_batch1: self
                    .device_provider
                    .as_ref()
                    .map(|_| self.over(|r| ips(&self.server, r, i) / ips(&self.device, r, 0))),
                of_python_batch32: python
                    .as_ref()
                    .map(|runs| self.over(|r| ips(&self.server, r, i) / runs[r].items_per_second)),
            })
            .collect();
        let auto = self.auto_path.as_ref().map(|path| AutoReport {
            path: path.clone(),
            server: (0..config.callers.len())
                .map(|i| Self::column(&self.auto, i))
                .collect(),
            vs_configured: (0..config.callers.len())
                .map(|i| self.over(|r| ips(&self.auto, r, i) / ips(&self.server, r, i)))
                .collect(),
        });
        Report {
            model: config.model.display().to_string(),
            precision: config.precision.to_string(),
            device: config.device.to_string(),
            threads: config.threads,
            spinning: config.spinning,
            rounds: self.count,
            raw,
            device_vs_cpu,
            io_binding_vs_plain,
            python_batch32: python.as_deref().map(median_run),
            server: (0..config.callers.len())
                .map(|i| Self::column(&self.server, i))
                .collect(),
            ratios,
            auto,
            lone_caller: (!self.stages.is_empty()).then(|| Stages::median(&self.stages)),
            preprocess_raw64_ms,
            preprocess_jpeg640_ms,
        }
    }
}

/// One window of the plain Python onnxruntime session (`ort_reference.py`) at batch 32.
fn python_reference(python: &Path, vision: &Path, config: &BenchConfig) -> anyhow::Result<Run> {
    #[derive(serde::Deserialize)]
    struct Answer {
        items_per_second: f64,
        p50_ms: f64,
        calls: u64,
    }
    let out = Command::new(python)
        .arg("-c")
        .arg(include_str!("ort_reference.py"))
        .arg(vision)
        .arg(config.threads.to_string())
        .arg(config.spinning.to_string())
        .arg(config.seconds.to_string())
        .arg("32")
        .output()
        .map_err(|e| anyhow::anyhow!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        anyhow::bail!(
            "{} failed: {}",
            python.display(),
            stderr.lines().last().unwrap_or_default()
        );
    }
    let answer: Answer = serde_json::from_slice(&out.stdout)?;
    Ok(Run {
        name: "Python onnxruntime vision batch 32".into(),
        items_per_second: answer.items_per_second,
        p50_ms: answer.p50_ms,
        p99_ms: f64::NAN,
        calls: answer.calls,
        refused: 0,
    })
}

/// A server process started by the benchmark, killed when dropped.
pub struct Served {
    /// The process.
    pub child: Child,
    /// Its gRPC address.
    pub addr: String,
    /// Its metrics address (host:port).
    pub metrics: Option<String>,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts the configured server binary on a free port and waits until it listens.
pub fn serve(config: &BenchConfig) -> anyhow::Result<Served> {
    serve_with(config, &config.server_binary, &[])
}

/// Starts `binary` with the configured flags and `extra` ones; waits until it listens.
pub fn serve_with(config: &BenchConfig, binary: &Path, extra: &[String]) -> anyhow::Result<Served> {
    let mut cmd = Command::new(binary);
    cmd.args(extra);
    cmd.arg("--model")
        .arg(&config.model)
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
        .args(["--threads", &config.threads.to_string()])
        .args(["--ort-spinning", &config.spinning.to_string()])
        .args(["--max-batch", &config.max_batch.to_string()])
        .args(["--max-delay", &format!("{}ms", config.max_delay_ms)])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    cmd.args(["--precision", config.precision.name()]);
    let device = (config.server_device.clone()).unwrap_or_else(|| config.device.to_string());
    cmd.arg("--device").arg(device);
    cmd.arg("--io-binding").arg(config.io_binding.to_string());
    let provider = &config.provider_options;
    if let Some(precision) = provider.openvino_precision {
        cmd.arg("--openvino-precision").arg(precision.to_string());
    }
    if provider.trt_fp16 {
        cmd.arg("--trt-fp16");
    }
    if let Some(dir) = &provider.trt_engine_cache {
        cmd.arg("--trt-engine-cache").arg(dir);
    }
    if let Some(lib) = &config.ort_lib {
        cmd.arg("--ort-lib").arg(lib);
    }
    let mut child = cmd
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start {}: {e}", binary.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = BufReader::new(stdout).lines();
    let mut metrics = None;
    let addr = loop {
        match lines.next() {
            Some(Ok(line)) => {
                if let Some(a) = line.strip_prefix("reward-server listening on ") {
                    break a.to_string();
                }
                if let Some(m) = line.strip_prefix("metrics listening on http://") {
                    metrics = Some(m.trim_end_matches("/metrics").to_string());
                }
            }
            _ => anyhow::bail!("reward-server exited before listening"),
        }
    };
    std::thread::spawn(move || for _ in lines {});
    Ok(Served {
        child,
        addr,
        metrics,
    })
}

/// One benchmark caller's request: a single raw 64 x 64 Snake frame against "a red snake".
pub fn caller_request(seed: u32) -> SimilarityRequest {
    let (width, height, rgb) = snake_frame(seed);
    SimilarityRequest {
        images: vec![Image {
            data: Some(Data::Raw(RawImage { width, height, rgb })),
        }],
        text: "a red snake".into(),
        ..Default::default()
    }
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
                let request = caller_request(i as u32);
                let mut h = histogram();
                // Items inside the window: a call that straddles an edge counts by its share.
                let mut share = 0.0f64;
                let mut refused = 0u64;
                loop {
                    let t = Instant::now();
                    if t >= deadline {
                        break;
                    }
                    // A refusal is retried after the delay it names, as a training worker's
                    // client would; it is counted, not measured.
                    if let Err(status) = client.similarity(request.clone()).await {
                        if status.code() != tonic::Code::ResourceExhausted {
                            return Err(status);
                        }
                        refused += 1;
                        tokio::time::sleep(retry_delay(&status)).await;
                        continue;
                    }
                    let end = Instant::now();
                    let inside = end.min(deadline).saturating_duration_since(t.max(started));
                    share += inside.as_secs_f64() / end.duration_since(t).as_secs_f64().max(1e-9);
                    if t >= started {
                        h.record(end.duration_since(t).as_micros().max(1) as u64)
                            .ok();
                    }
                }
                Ok::<_, tonic::Status>((h, share, refused))
            })
        })
        .collect();
    let mut all = histogram();
    let mut items = 0.0;
    let mut refused = 0;
    for t in tasks {
        let (h, share, r) = t.await??;
        all.add(h).ok();
        items += share;
        refused += r;
    }
    let elapsed = deadline.saturating_duration_since(started);
    Ok(Run {
        name: format!("server, {callers} callers"),
        items_per_second: items / elapsed.as_secs_f64(),
        p50_ms: all.value_at_quantile(0.5) as f64 / 1e3,
        p99_ms: all.value_at_quantile(0.99) as f64 / 1e3,
        calls: all.len(),
        refused,
    })
}

/// The mean round trip, in ms, of a lone caller's `grpc.health.v1.Health/Check` over `seconds`:
/// a call through the same client, loopback, HTTP/2 and server stack that runs no model, so what
/// any reward call pays before its own work.
async fn floor_ms(addr: &str, seconds: f64) -> anyhow::Result<f64> {
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?;
    let mut client = HealthClient::new(endpoint.connect().await?);
    let request = HealthCheckRequest::default();
    let warmup = Instant::now() + Duration::from_millis(500);
    while Instant::now() < warmup {
        client.check(request.clone()).await?;
    }
    let (started, mut calls) = (Instant::now(), 0u32);
    while started.elapsed().as_secs_f64() < seconds {
        client.check(request.clone()).await?;
        calls += 1;
    }
    Ok(1e3 * started.elapsed().as_secs_f64() / f64::from(calls.max(1)))
}

/// The delay a refusal's `RetryInfo` names, 10 ms without one.
fn retry_delay(status: &tonic::Status) -> Duration {
    use tonic_types::StatusExt;
    status
        .get_details_retry_info()
        .and_then(|info| info.retry_delay)
        .unwrap_or(Duration::from_millis(10))
}

/// The report as the README's table, with the ratios the targets are stated in.
pub fn render(report: &Report) -> String {
    let mut out = format!(
        "model {} ({}), device {}, {} thread(s) per session, spinning {}\n\n| measurement | items/s | p50 ms | p99 ms |\n|---|---:|---:|---:|\n",
        report.model, report.precision, report.device, report.threads, report.spinning
    );
    let auto_runs = report.auto.iter().flat_map(|a| &a.server);
    for r in report
        .raw
        .iter()
        .chain(&report.python_batch32)
        .chain(&report.server)
        .chain(auto_runs)
    {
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
    }
    for r in report.server.iter().filter(|r| r.refused > 0) {
        out += &format!(
            "{}: {} calls refused with RESOURCE_EXHAUSTED and retried after their RetryInfo delay (all --max-concurrent-requests slots and the places to wait for one were taken)\n",
            r.name, r.refused
        );
    }
    if let Some(p) = &report.python_batch32 {
        out += &format!(
            "Python onnxruntime vision batch 32: {:.1} items/s, p50 {:.2} ms\n",
            p.items_per_second, p.p50_ms
        );
    }
    out += &format!(
        "ratios (medians over {} interleaved rounds, each against its own round's baselines):\n",
        report.rounds
    );
    let device = report.device_vs_cpu.as_ref();
    if let Some(d) = device {
        out += &format!(
            "{} vs the CPU provider, same library, same rounds: raw batch 1 {:.2}x, raw batch 32 {:.2}x\n",
            d.provider, d.raw_batch1, d.raw_batch32
        );
    }
    if let Some(b) = &report.io_binding_vs_plain {
        out += &format!(
            "I/O binding ({} memory) on {} vs plain Session::run, same rounds: raw batch 1 {:.2}x, raw batch 32 {:.2}x\n",
            b.memory, b.provider, b.raw_batch1, b.raw_batch32
        );
    }
    for r in &report.ratios {
        match (device, r.of_device_raw_batch32) {
            (Some(d), Some(of_device)) => {
                out += &format!(
                    "{}: {:.1}% of {} raw batch-32 throughput, {:.1}% of the CPU provider's",
                    r.name,
                    100.0 * of_device,
                    d.provider,
                    100.0 * r.of_raw_batch32
                )
            }
            _ => {
                out += &format!(
                    "{}: {:.1}% of raw batch-32 throughput",
                    r.name,
                    100.0 * r.of_raw_batch32
                )
            }
        }
        match r.of_python_batch32 {
            Some(p) => out += &format!(", {:.1}% of Python onnxruntime batch 32\n", 100.0 * p),
            None => out += "\n",
        }
    }
    if let Some(auto) = &report.auto {
        out += &super::auto_path::render(auto, &report.server);
    }
    let server1 = report.server.iter().find(|r| r.name == "server, 1 callers");
    if let (Some(b1), Some(s1)) = (find("raw vision batch 1"), server1) {
        let kept = report
            .ratios
            .iter()
            .find(|r| r.name == s1.name)
            .map_or(f64::NAN, |r| r.of_raw_batch1);
        let of = match device {
            Some(_) => "the CPU provider's raw batch-1",
            None => "raw batch-1",
        };
        out += &format!(
            "1 caller: {kept:.3} of {of} throughput (median of in-round ratios), p50 minus {of} p50: {:+.2} ms\n",
            s1.p50_ms - b1.p50_ms
        );
    }
    if let Some(stages) = &report.lone_caller {
        out += &stages.render();
    }
    if let (Some(d), Some(s1)) = (device, server1)
        && let Some(b1) = find(&format!("raw vision batch 1 on {}", d.provider))
    {
        let kept = report
            .ratios
            .iter()
            .find(|r| r.name == s1.name)
            .and_then(|r| r.of_device_raw_batch1)
            .unwrap_or(f64::NAN);
        out += &format!(
            "1 caller: {kept:.3} of {} raw batch-1 throughput (median of in-round ratios), p50 minus {} raw batch-1 p50: {:+.2} ms\n",
            d.provider,
            d.provider,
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
