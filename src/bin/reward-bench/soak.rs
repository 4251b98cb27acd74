//! `reward-bench --soak SECONDS`: the server at saturation for a long time, memory watched.
//!
//! A server that passes every test can still leak: a cache without a byte bound, a metric label
//! per request, an allocator that never gives memory back. The soak runs 16 callers of mixed
//! RPCs (single frames, ensembled prompts, PNG batches with instructions never seen before, Info)
//! against the real binary and samples the server's resident memory every 5 s. It prints the
//! RSS at 1 minute (after warm-up) and at the end, and the growth between them.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{
    EmbedRequest, Image, InfoRequest, RawImage, SimilarityRequest, TemplateSet, image::Data,
};

use crate::loadgen::{BenchConfig, serve, snake_frame};

/// Callers during the soak.
const CALLERS: usize = 16;

/// Resident memory of process `pid`, in MiB.
fn rss_mib(pid: u32) -> anyhow::Result<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no VmRSS in /proc/{pid}/status"))?;
    Ok(kib / 1024.0)
}

fn png_frame(seed: u32) -> Vec<u8> {
    let (w, h, rgb) = snake_frame(seed);
    let img = image::RgbImage::from_raw(w, h, rgb).expect("a 64x64 frame");
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encodes into memory");
    out
}

/// What the soak saw.
pub struct SoakReport {
    /// RSS samples, `(seconds since start, MiB)`.
    pub samples: Vec<(f64, f64)>,
    /// Requests answered OK.
    pub ok: u64,
    /// Requests that failed.
    pub errors: u64,
}

/// Runs the soak for `seconds` against the configured server.
pub fn run(config: &BenchConfig, seconds: f64) -> anyhow::Result<SoakReport> {
    let served = serve(config)?;
    let pid = served.child.id();
    let runtime = tokio::runtime::Runtime::new()?;
    let addr = served.addr.clone();
    let report = runtime.block_on(async move {
        let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?;
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        let mut tasks = Vec::new();
        for caller in 0..CALLERS {
            let mut client = RewardServiceClient::new(endpoint.connect().await?);
            tasks.push(tokio::spawn(async move {
                let (mut ok, mut errors) = (0u64, 0u64);
                let mut n = 0u32;
                while Instant::now() < deadline {
                    n += 1;
                    let seed = caller as u32 * 1_000_003 + n;
                    let (width, height, rgb) = snake_frame(seed);
                    let raw = Image {
                        data: Some(Data::Raw(RawImage { width, height, rgb })),
                    };
                    let result = match n % 8 {
                        0 => client.info(InfoRequest {}).await.map(|_| ()),
                        1 | 5 => client
                            .embed(EmbedRequest {
                                images: (0..4)
                                    .map(|k| Image {
                                        data: Some(Data::Encoded(png_frame(seed + k))),
                                    })
                                    .collect(),
                                // Never seen before: the text cache churns at its bound.
                                texts: vec![format!("move the block {seed} to the left")],
                            })
                            .await
                            .map(|_| ()),
                        3 => client
                            .similarity(SimilarityRequest {
                                images: vec![raw],
                                text: format!("a snake shaped as letter {}", n % 26),
                                templates: TemplateSet::Imagenet80 as i32,
                                ..Default::default()
                            })
                            .await
                            .map(|_| ()),
                        _ => client
                            .similarity(SimilarityRequest {
                                images: vec![raw],
                                text: "a red snake".into(),
                                ..Default::default()
                            })
                            .await
                            .map(|_| ()),
                    };
                    match result {
                        Ok(()) => ok += 1,
                        Err(_) => errors += 1,
                    }
                }
                (ok, errors)
            }));
        }
        let started = Instant::now();
        let bar = ProgressBar::new(seconds.ceil() as u64).with_style(
            ProgressStyle::with_template("soak {bar:40} {pos}/{len} s  RSS {msg}")
                .expect("a valid template"),
        );
        let mut samples = Vec::new();
        while Instant::now() < deadline {
            let rss = rss_mib(pid)?;
            let t = started.elapsed().as_secs_f64();
            samples.push((t, rss));
            bar.set_position(t as u64);
            bar.set_message(format!("{rss:.0} MiB"));
            tokio::time::sleep(Duration::from_secs(5).min(deadline - Instant::now())).await;
        }
        samples.push((started.elapsed().as_secs_f64(), rss_mib(pid)?));
        bar.finish();
        let (mut ok, mut errors) = (0, 0);
        for t in tasks {
            let (o, e) = t.await?;
            ok += o;
            errors += e;
        }
        Ok::<_, anyhow::Error>(SoakReport {
            samples,
            ok,
            errors,
        })
    })?;
    drop(served);
    Ok(report)
}

/// The soak's summary lines.
pub fn render(report: &SoakReport) -> String {
    let at = |secs: f64| {
        report
            .samples
            .iter()
            .find(|(t, _)| *t >= secs)
            .or(report.samples.last())
            .map_or(0.0, |s| s.1)
    };
    let (end_t, end) = report.samples.last().copied().unwrap_or_default();
    let warm = at(60.0);
    let peak = report.samples.iter().map(|s| s.1).fold(0.0, f64::max);
    let minutes: Vec<String> = (1..=(end_t / 60.0) as usize)
        .map(|m| format!("{m} min {:.1}", at(60.0 * m as f64)))
        .collect();
    format!(
        "soak: {} requests ok, {} errors in {:.0} s\nRSS (MiB) by minute: {}\nRSS at 1 min {warm:.1} MiB, at the end {end:.1} MiB, peak {peak:.1} MiB: growth after warm-up {:+.1}%",
        report.ok,
        report.errors,
        end_t,
        minutes.join(", "),
        100.0 * (end - warm) / warm
    )
}
