//! `reward-bench --soak SECONDS`: the server at saturation for a long time, memory watched.
//!
//! A server that passes every test can still leak: a cache without a byte bound, a metric label
//! per request, an allocator that never gives memory back. The soak runs 16 callers of mixed
//! RPCs (single frames, ensembled prompts, PNG batches with instructions never seen before, Info)
//! against the real binary and samples the server's resident memory, its threads and the bytes
//! its text cache holds every 5 s. Each minute's figure is the median of its samples (the allocator's
//! periodic trim makes single samples jump by a few MiB). It prints the growth after the first
//! minute (also less the text cache's own bytes), after the text cache reached its bound (the
//! Embed callers' never-seen instructions fill it for the first few minutes: bounded growth, not
//! a leak), and over the last five minutes, against the targets: under 2% after warm-up, none in
//! the last five minutes.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use reward_server::proto::reward_service_client::RewardServiceClient;
use reward_server::proto::{
    EmbedRequest, Image, InfoRequest, RawImage, SimilarityRequest, TemplateSet, image::Data,
};

use crate::loadgen::{BenchConfig, serve, snake_frame};
use crate::stages::scrape;

/// Callers during the soak.
const CALLERS: usize = 16;

/// The text of `/proc/PID/status`, read once a sample.
fn proc_status(pid: u32) -> anyhow::Result<String> {
    Ok(std::fs::read_to_string(format!("/proc/{pid}/status"))?)
}

/// The number on the `key` line of a `/proc/PID/status` text (`VmRSS:` in KiB, `Threads:` a
/// count).
fn status_number(status: &str, key: &str) -> anyhow::Result<f64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no {key} in /proc/PID/status"))
}

fn png_frame(seed: u32) -> Vec<u8> {
    let (w, h, rgb) = snake_frame(seed);
    let img = image::RgbImage::from_raw(w, h, rgb).expect("a 64x64 frame");
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encodes into memory");
    out
}

/// One look at the server during the soak.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sample {
    /// Seconds since the callers started.
    pub t: f64,
    /// Resident memory, MiB.
    pub rss: f64,
    /// What the text cache holds (`reward_text_cache_bytes`), MiB.
    pub cache: f64,
    /// Threads the server runs (each thread that allocates holds a slice of glibc's arenas).
    pub threads: u64,
}

/// What the soak saw.
pub struct SoakReport {
    /// A sample every 5 s.
    pub samples: Vec<Sample>,
    /// Requests answered OK.
    pub ok: u64,
    /// Requests that failed.
    pub errors: u64,
}

/// Runs the soak for `seconds` against the configured server.
pub fn run(config: &BenchConfig, seconds: f64) -> anyhow::Result<SoakReport> {
    let served = serve(config)?;
    let pid = served.child.id();
    let metrics = served.metrics.clone();
    let cache_mib = move || -> f64 {
        metrics
            .as_deref()
            .and_then(|m| scrape(m).ok())
            .map_or(0.0, |s| {
                s.total("reward_text_cache_bytes", "") / (1 << 20) as f64
            })
    };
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
        let sample = || -> anyhow::Result<Sample> {
            let status = proc_status(pid)?;
            Ok(Sample {
                t: started.elapsed().as_secs_f64(),
                rss: status_number(&status, "VmRSS:")? / 1024.0,
                cache: cache_mib(),
                threads: status_number(&status, "Threads:")? as u64,
            })
        };
        while Instant::now() < deadline {
            let s = sample()?;
            samples.push(s);
            bar.set_position(s.t as u64);
            bar.set_message(format!("{:.0} MiB, text cache {:.1} MiB", s.rss, s.cache));
            tokio::time::sleep(Duration::from_secs(5).min(deadline - Instant::now())).await;
        }
        samples.push(sample()?);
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

/// The median of `values` (0 when empty).
fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Growth in percent from `from` to `to`.
fn growth(from: f64, to: f64) -> f64 {
    100.0 * (to - from) / from
}

/// Whether a target was met, as printed.
fn verdict(met: bool) -> &'static str {
    if met { "met" } else { "MISSED" }
}

/// Most growth over the last five minutes still counted as none: RSS read per minute moves by
/// this much with nothing growing.
const FLAT_PERCENT: f64 = 0.5;

/// The soak's summary lines.
pub fn render(report: &SoakReport) -> String {
    let end_t = report.samples.last().map_or(0.0, |s| s.t);
    let minutes = (end_t / 60.0).round() as usize;
    // Minute m is the median of the samples in (m - 1, m] minutes.
    let minute = |m: usize, value: fn(&Sample) -> f64| {
        median(
            report
                .samples
                .iter()
                .filter(|s| s.t > 60.0 * (m as f64 - 1.0) && s.t <= 60.0 * m as f64 + 1.0)
                .map(value)
                .collect(),
        )
    };
    let rss: Vec<f64> = (1..=minutes).map(|m| minute(m, |s| s.rss)).collect();
    let cache: Vec<f64> = (1..=minutes).map(|m| minute(m, |s| s.cache)).collect();
    let mut out = format!(
        "soak: {} requests ok, {} errors in {end_t:.0} s\nby minute, RSS / text cache (MiB): {}",
        report.ok,
        report.errors,
        rss.iter()
            .zip(&cache)
            .enumerate()
            .map(|(m, (r, c))| format!("{} min {r:.1} / {c:.1}", m + 1))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let (Some(&warm), Some(&end)) = (rss.first(), rss.last()) else {
        out.push_str("\ntoo short for a verdict: soak for at least a minute");
        return out;
    };
    let peak = report.samples.iter().map(|s| s.rss).fold(0.0, f64::max);
    let most_threads = report.samples.iter().map(|s| s.threads).max().unwrap_or(0);
    let end_threads = report.samples.last().map_or(0, |s| s.threads);
    out.push_str(&format!(
        "\nserver threads: {end_threads} at the end, at most {most_threads} (--blocking-threads bounds the pool's)"
    ));
    let after_warm = growth(warm, end);
    out.push_str(&format!(
        "\nRSS at 1 min {warm:.1} MiB, at the end {end:.1} MiB, peak sample {peak:.1} MiB\ngrowth after the first minute {after_warm:+.1}% (target under 2%: {})",
        verdict(after_warm < 2.0)
    ));
    // What grew besides the bounded text cache: RSS less the bytes the cache holds.
    let (cache_warm, cache_end) = (cache[0], cache[cache.len() - 1]);
    out.push_str(&format!(
        "\ngrowth after the first minute less the text cache's own bytes ({cache_warm:.1} to {cache_end:.1} MiB): {:+.1}%",
        growth(warm - cache_warm, end - cache_end)
    ));
    // The text cache is full from the first minute it holds 99% of what it holds at the end.
    let full_cache = cache_end;
    if let Some(full) = cache.iter().position(|&c| c >= 0.99 * full_cache)
        && full > 0
        && full + 1 < rss.len()
    {
        out.push_str(&format!(
            "\ngrowth after the text cache reached its bound ({full_cache:.1} MiB, at {} min): {:+.1}%",
            full + 1,
            growth(rss[full], end)
        ));
    }
    if rss.len() > 5 {
        let last5 = growth(rss[rss.len() - 6], end);
        out.push_str(&format!(
            "\ngrowth over the last five minutes {last5:+.1}% (target none, under {FLAT_PERCENT}%: {})",
            verdict(last5 < FLAT_PERCENT)
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(rss: impl Fn(f64) -> f64, cache: impl Fn(f64) -> f64, seconds: usize) -> SoakReport {
        SoakReport {
            samples: (0..=seconds / 5)
                .map(|k| {
                    let t = 5.0 * k as f64;
                    Sample {
                        t,
                        rss: rss(t),
                        cache: cache(t),
                        threads: 12,
                    }
                })
                .collect(),
            ok: 1,
            errors: 0,
        }
    }

    #[test]
    fn a_flat_soak_meets_both_targets_and_a_leak_misses_them() {
        let flat = render(&report(|_| 150.0, |_| 2.6, 600));
        assert!(flat.contains("+0.0% (target under 2%: met)"), "{flat}");
        assert!(
            flat.contains("server threads: 12 at the end, at most 12"),
            "{flat}"
        );
        assert!(flat.contains("under 0.5%: met"), "{flat}");
        // 1 MiB a minute, as an unscraped histogram once leaked.
        let leak = render(&report(|t| 150.0 + t / 60.0, |_| 2.6, 600));
        assert!(leak.contains("target under 2%: MISSED"), "{leak}");
        assert!(leak.contains("under 0.5%: MISSED"), "{leak}");
    }

    #[test]
    fn growth_while_the_text_cache_fills_is_told_apart() {
        // The cache fills over the first three minutes and RSS with it, then both stay.
        let filling = |t: f64| (t / 180.0).min(1.0) * 3.0;
        let text = render(&report(|t| 150.0 + filling(t), filling, 600));
        assert!(
            text.contains(
                "growth after the text cache reached its bound (3.0 MiB, at 4 min): +0.0%"
            ),
            "{text}"
        );
        assert!(text.contains("under 0.5%: met"), "{text}");
        // RSS grew by the cache's bytes and nothing else.
        assert!(
            text.contains("less the text cache's own bytes (0.6 to 3.0 MiB): +0.0%"),
            "{text}"
        );
    }

    #[test]
    fn one_trimmed_sample_does_not_move_a_minute() {
        // Every sixth sample 8 MiB lower, as right after a trim: each minute's median ignores it.
        let text = render(&report(
            |t| {
                if (t as usize / 5).is_multiple_of(6) {
                    142.0
                } else {
                    150.0
                }
            },
            |_| 2.6,
            600,
        ));
        assert!(text.contains("1 min 150.0 / 2.6"), "{text}");
        assert!(text.contains("+0.0% (target under 2%: met)"), "{text}");
    }
}
