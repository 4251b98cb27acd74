//! `--also-auto`: the server on `--device auto` beside the configured one, in the same rounds.
//!
//! `auto` is the default a user gets, so the question a benchmark must answer is what it buys
//! over the reference CPU provider on this machine, and at what fidelity. The second server is
//! started with `--device auto` and nothing else that steers the choice (no `--ort-lib`, no
//! provider options), so it finds its library and picks its path as `make serve` would; its
//! `Info` says what it chose, why, and the fidelity its start-up check measured. Its windows run
//! right after the configured server's in every round, and each ratio is taken inside a round.

use serde::Serialize;

use super::loadgen::{BenchConfig, Run, Served, serve};
use reward_server::proto::InfoRequest;
use reward_server::proto::reward_service_client::RewardServiceClient;

/// What `--device auto` chose, as its `Info` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct AutoPath {
    /// The execution provider serving ("openvino:CPU", "cpu", "cuda:0").
    pub device: String,
    /// Why: the rule that chose it, and any fallback.
    pub reason: String,
    /// The lowest cosine to the fp32 CPU provider over the start-up probes (1 on the CPU).
    pub fidelity: f32,
}

/// The auto server's runs and how they compare with the configured server's.
#[derive(Debug, Clone, Serialize)]
pub struct AutoReport {
    /// What auto chose.
    pub path: AutoPath,
    /// Its runs, one per caller count, medians over rounds.
    pub server: Vec<Run>,
    /// Per caller count: auto / the configured server, medians of in-round ratios.
    pub vs_configured: Vec<f64>,
}

/// Starts the server on `--device auto` and asks it what it chose.
pub fn serve_auto(
    config: &BenchConfig,
    runtime: &tokio::runtime::Runtime,
) -> anyhow::Result<(Served, AutoPath)> {
    let auto = BenchConfig {
        server_device: Some("auto".into()),
        ort_lib: None,
        provider_options: Default::default(),
        io_binding: Default::default(),
        ..config.clone()
    };
    eprintln!("server on --device auto ...");
    let served = serve(&auto)?;
    let info = runtime.block_on(async {
        let mut client = RewardServiceClient::connect(format!("http://{}", served.addr)).await?;
        anyhow::Ok(client.info(InfoRequest {}).await?.into_inner())
    })?;
    let path = AutoPath {
        device: info.device,
        reason: info.device_reason,
        fidelity: info.fidelity,
    };
    eprintln!("auto serves on {}: {}", path.device, path.reason);
    Ok((served, path))
}

/// The lines that say what auto chose and what it bought.
pub fn render(auto: &AutoReport, configured: &[Run]) -> String {
    let mut out = format!(
        "--device auto chose {} ({}), fidelity {:.6} against the fp32 CPU provider\n",
        auto.path.device, auto.path.reason, auto.path.fidelity
    );
    for ((a, c), ratio) in auto.server.iter().zip(configured).zip(&auto.vs_configured) {
        out += &format!(
            "{}: {:.2}x {} (p50 {:.2} against {:.2} ms)\n",
            a.name, ratio, c.name, a.p50_ms, c.p50_ms
        );
    }
    out
}
