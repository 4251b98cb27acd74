//! `reward-server`: serve a CLIP model over gRPC as image-text rewards.
mod args;
mod health;
mod signals;

use std::io::IsTerminal;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

fn main() -> ExitCode {
    let args = args::Args::parse();
    let logs = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,ort=warn".into()),
        )
        .with_writer(std::io::stderr);
    match args.log_format {
        args::LogFormat::Json => logs.json().init(),
        args::LogFormat::Text => logs.with_ansi(std::io::stderr().is_terminal()).init(),
    }
    if let Some(args::Command::Health(health)) = &args.command {
        return health::run(health);
    }
    let config = match args.into_config() {
        Ok(config) => config,
        Err(e) => {
            eprintln!("reward-server: {e}");
            return ExitCode::from(2);
        }
    };
    let runtime = match reward_server::runtime(&config) {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("reward-server: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        // Installed before the server listens: a stop at any moment after start drains.
        let stop = signals::StopSignal::install();
        reward_server::run(config, stop.stop_requested()).await
    });
    // Preprocessing still running for abandoned requests must not hold the exit up.
    runtime.shutdown_timeout(Duration::from_secs(1));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reward-server: {e}");
            ExitCode::FAILURE
        }
    }
}
