//! `reward-bench`: raw ONNX throughput vs the server's, on one machine, in one run.
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use reward_server::device::{Device, OpenVinoPrecision, ProviderOptions};
use reward_server::io_binding::IoBindingMode;
use reward_server::model_dir::Precision;
mod auto_path;
#[path = "../../../benches/fixtures/mod.rs"]
mod fixtures;
mod loadgen;
mod soak;
mod stages;
mod tenants;

use loadgen::BenchConfig;

/// Measures raw Session::run throughput (batch 1 and 32), text padding, preprocessing, and the
/// server over loopback with concurrent single-image callers; prints the ratios. With a --device
/// other than cpu, raw vision also runs on that device beside the CPU provider, in the same
/// rounds, and the server serves on it.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Model directory (e.g. bench-models/vit-b32 from tools/make_bench_model.py).
    #[arg(long, env = "REWARD_MODEL")]
    model: PathBuf,
    /// Which graphs to measure: fp32 (default), fp16 (onnx/*_fp16.onnx) or int8
    /// (onnx/*_quantized.onnx); passed on to the server as --precision.
    #[arg(long, env = "REWARD_PRECISION")]
    precision: Option<Precision>,
    /// The same as --precision int8.
    #[arg(long)]
    quantized: bool,
    /// Intra-op threads per session (raw runs and the server).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 8.0)]
    seconds: f64,
    /// Concurrent caller counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64")]
    callers: Vec<usize>,
    /// Let idle ONNX Runtime threads spin.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    ort_spinning: bool,
    /// The server's --max-batch.
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    /// The server's --max-delay in milliseconds.
    #[arg(long, default_value_t = 5)]
    max_delay_ms: u64,
    /// The reward-server binary (default: next to this one).
    #[arg(long)]
    server_binary: Option<PathBuf>,
    /// Path of libonnxruntime.so. With a --device other than cpu it must have both the CPU
    /// provider and that device's (the onnxruntime-gpu and onnxruntime-openvino wheels' do).
    #[arg(long, env = "REWARD_ORT_LIB")]
    ort_lib: Option<PathBuf>,
    /// Where the server runs, and a second raw vision session beside the CPU one: cpu,
    /// cuda[:ID], tensorrt[:ID], openvino[:CPU|GPU|NPU], or a fallback list such as cuda,cpu.
    #[arg(long, env = "REWARD_DEVICE", default_value = "cpu")]
    device: Device,
    /// OpenVINO: the arithmetic it runs in (fp32, fp16, bf16 or accuracy), for the raw device
    /// session and the server.
    #[arg(long, env = "REWARD_OPENVINO_PRECISION")]
    openvino_precision: Option<OpenVinoPrecision>,
    /// TensorRT: allow fp16 kernels (raw device session and server).
    #[arg(long, env = "REWARD_TRT_FP16")]
    trt_fp16: bool,
    /// TensorRT: keep built engines and the timing cache in this folder (raw device session and
    /// server).
    #[arg(long, env = "REWARD_TRT_ENGINE_CACHE")]
    trt_engine_cache: Option<PathBuf>,
    /// The server's --io-binding: auto (bind on CUDA and TensorRT), on or off.
    #[arg(long, env = "REWARD_IO_BINDING", default_value = "auto")]
    io_binding: IoBindingMode,
    /// Also run raw vision through I/O binding beside the plain session on the device (the CPU
    /// provider when --device is cpu), in the same rounds, and print bound / plain.
    #[arg(long)]
    compare_io_binding: bool,
    /// Also run the server on --device auto (what a user gets by default: it finds its own
    /// library and path), in the same rounds right after the --device server; prints what auto
    /// chose, why, the fidelity it measured, and auto / --device per caller count.
    #[arg(long)]
    also_auto: bool,
    /// Rounds of interleaved windows (raw, Python, server); figures are medians over rounds.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Python with onnxruntime for the plain reference (default: .venv/bin/python, then python3).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Skip the Python onnxruntime reference.
    #[arg(long)]
    no_python: bool,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Instead of the benchmark, soak the server at saturation for this many seconds (16 mixed
    /// callers) and report its resident memory at 1 minute and at the end.
    #[arg(long)]
    soak: Option<f64>,
    /// Instead of the benchmark, share one server between tenants, e.g. `greedy:64,polite:1`
    /// (name:callers): each alone, then together, per round; per-tenant throughput, p50/p99
    /// and refusals, and the fairness targets.
    #[arg(long)]
    tenants: Option<String>,
    /// With --tenants: the tenants' weights, e.g. `greedy:3,polite:1` (default 1 each).
    #[arg(long, requires = "tenants")]
    weights: Option<String>,
    /// With --tenants: also run the first tenant alone on this older reward-server binary,
    /// interleaved with the same on the binary under test.
    #[arg(long, requires = "tenants")]
    baseline_binary: Option<PathBuf>,
    /// With --tenants: give every call this deadline (ms) and count how many were refused at
    /// once as too short and how many were admitted but missed it anyway.
    #[arg(long, requires = "tenants")]
    deadline_ms: Option<u64>,
}

/// Runs the benchmark; an error (a provider that cannot start, a missing model, a server that
/// would not listen) ends it with one line on stderr and exit status 1, never a backtrace.
fn main() -> ExitCode {
    match bench(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn bench(args: Args) -> anyhow::Result<()> {
    let config = BenchConfig {
        model: args.model,
        precision: Precision::from_flags(args.precision, args.quantized)
            .map_err(anyhow::Error::msg)?,
        threads: args.threads.max(1),
        seconds: args.seconds,
        callers: args.callers,
        spinning: args.ort_spinning,
        max_batch: args.max_batch,
        max_delay_ms: args.max_delay_ms,
        server_binary: args
            .server_binary
            .unwrap_or_else(loadgen::sibling_server_binary),
        ort_lib: args.ort_lib,
        device: args.device,
        provider_options: ProviderOptions {
            trt_engine_cache: args.trt_engine_cache,
            trt_fp16: args.trt_fp16,
            openvino_precision: args.openvino_precision,
            openvino_cache_dir: None,
        },
        io_binding: args.io_binding,
        compare_io_binding: args.compare_io_binding,
        also_auto: args.also_auto,
        server_device: None,
        rounds: args.rounds.max(1),
        python: (!args.no_python).then(|| {
            args.python.unwrap_or_else(|| {
                let venv = PathBuf::from(".venv/bin/python");
                if venv.is_file() {
                    venv
                } else {
                    PathBuf::from("python3")
                }
            })
        }),
    };
    if let Some(spec) = &args.tenants {
        let tenants = tenants::parse(spec, args.weights.as_deref())?;
        let deadline = args.deadline_ms.map(std::time::Duration::from_millis);
        let report = tenants::run(&config, tenants, args.baseline_binary, deadline)?;
        println!("{}", tenants::render(&report));
        return Ok(());
    }
    if let Some(seconds) = args.soak {
        let report = soak::run(&config, seconds)?;
        println!("{}", soak::render(&report));
        return Ok(());
    }
    let report = loadgen::run(&config)?;
    println!("{}", loadgen::render(&report));
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}
