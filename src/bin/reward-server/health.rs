//! `reward-server health`: the standard gRPC health check, from the server's own binary.
//!
//! Docker's HEALTHCHECK and Kubernetes exec probes run a command inside the container.
//! Kubernetes' built-in gRPC probe cannot speak TLS, so once the server serves TLS (or mutual
//! TLS) the probe has to be a client that can; shipping it in the server binary keeps the image
//! free of a second runtime just for probes.
use std::process::ExitCode;
use std::time::Duration;

use reward_server::client::ConnectArgs;
use tonic_health::ServingStatus;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

/// The flags of `reward-server health`.
#[derive(clap::Args, Debug)]
pub struct HealthArgs {
    /// Where and how to connect (the same flags as the other client tools).
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// The service to ask about ("" is the whole server, as Kubernetes asks).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Longest the whole check may take, connecting included.
    #[arg(long, default_value = "3s", value_parser = humantime::parse_duration)]
    pub timeout: Duration,
}

/// Check once, print the status (or why there is none) and exit 0 only when SERVING.
pub fn run(args: &HealthArgs) -> ExitCode {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("reward-server health: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(async { tokio::time::timeout(args.timeout, check(args)).await }) {
        Ok(Ok(ServingStatus::Serving)) => {
            println!("SERVING");
            ExitCode::SUCCESS
        }
        Ok(Ok(status)) => {
            println!("{}", status_name(status));
            ExitCode::FAILURE
        }
        Ok(Err(e)) => {
            eprintln!("reward-server health: {e:#}");
            ExitCode::FAILURE
        }
        Err(_) => {
            eprintln!(
                "reward-server health: no answer from {} within {}",
                args.connect.server,
                humantime::format_duration(args.timeout)
            );
            ExitCode::FAILURE
        }
    }
}

async fn check(args: &HealthArgs) -> anyhow::Result<ServingStatus> {
    let mut connect = args.connect.clone();
    connect.connect_timeout = connect.connect_timeout.min(args.timeout);
    let channel = connect.channel().await?;
    let mut client = HealthClient::with_interceptor(channel, connect.bearer()?);
    let response = client
        .check(HealthCheckRequest {
            service: args.service.clone(),
        })
        .await
        .map_err(|status| {
            anyhow::anyhow!(
                "health check failed: {:?}: {}",
                status.code(),
                status.message()
            )
        })?;
    Ok(match response.into_inner().status {
        1 => ServingStatus::Serving,
        2 => ServingStatus::NotServing,
        _ => ServingStatus::Unknown,
    })
}

fn status_name(status: ServingStatus) -> &'static str {
    match status {
        ServingStatus::Serving => "SERVING",
        ServingStatus::NotServing => "NOT_SERVING",
        ServingStatus::Unknown => "UNKNOWN",
    }
}
