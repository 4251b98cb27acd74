//! `reward-bench`: raw ONNX throughput vs the server's, on one machine, in one run.
use std::path::PathBuf;

use clap::Parser;
use reward_server::model_dir::Precision;
#[path = "../../../benches/fixtures/mod.rs"]
mod fixtures;
mod loadgen;
mod soak;

use loadgen::BenchConfig;

/// Measures raw Session::run throughput (batch 1 and 32), text padding, preprocessing, and the
/// server over loopback with concurrent single-image callers; prints the ratios.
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
    /// Path of libonnxruntime.so.
    #[arg(long, env = "REWARD_ORT_LIB")]
    ort_lib: Option<PathBuf>,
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
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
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
