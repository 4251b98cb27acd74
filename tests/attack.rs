//! Attacks on the real binary: small, valid-looking requests that try to crash, stall or pin the
//! server. Each test names the resource it attacks and the bound (a flag) that must hold.

mod common;

use std::io::{Cursor, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{TestServer, concurrent_embeds, copy_tiny_clip, encoded, frame, raw, repo, tiny_clip};
use reward_server::proto::{
    EmbedRequest, ScoreTrajectoryRequest, SimilarityRequest, TemplateSet, Trajectory,
};
use tonic::Code;
use tonic::codec::CompressionEncoding;

fn png(img: image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 90]));
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg)
        .unwrap();
    out
}

async fn embed_images(
    server: &TestServer,
    images: Vec<reward_server::proto::Image>,
) -> Result<Vec<Vec<f32>>, tonic::Status> {
    let response = server
        .client()
        .await
        .embed(EmbedRequest {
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

fn assert_invalid(result: Result<impl std::fmt::Debug, tonic::Status>, needles: &[&str]) {
    let status = result.expect_err("the request must fail");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    for needle in needles {
        assert!(
            status.message().contains(needle),
            "{:?} lacks {needle:?}",
            status.message()
        );
    }
}

/// Resizing the shortest edge first turned 1 x 100000 pixels into 224 x 22,400,000 (15 GB).
#[tokio::test]
async fn aspect_ratio_bombs_cost_a_crop() {
    let server = TestServer::start(&[]);
    let before = server.peak_rss();
    let tall = png(image::DynamicImage::ImageLuma8(image::GrayImage::new(
        1, 100_000,
    )));
    let wide = png(image::DynamicImage::ImageLuma8(image::GrayImage::new(
        100_000, 1,
    )));
    let rows = embed_images(
        &server,
        vec![
            encoded(tall),
            encoded(wide),
            raw(1, 100_000, vec![7; 300_000]),
            raw(100_000, 1, vec![7; 300_000]),
        ],
    )
    .await
    .expect("extreme aspect ratios are valid images");
    assert_eq!(rows.len(), 4);
    assert!(rows.iter().all(|r| (common::norm(r) - 1.0).abs() < 1e-4));
    let grew = server.peak_rss().saturating_sub(before);
    assert!(grew < 100 << 20, "peak RSS grew by {} MiB", grew >> 20);
}

/// 8 black 4096 x 4096 PNGs are 0.5 MB on the wire and 800 MB to preprocess at once.
#[tokio::test]
async fn decoding_is_bounded_by_the_decode_budget() {
    let budget: u64 = 128 << 20;
    // No server-side deadline: a debug build on a busy machine takes a while over these.
    let server = TestServer::start(&[
        "--max-decode-bytes",
        &budget.to_string(),
        "--request-timeout",
        "0s",
    ]);
    // Warm up the model's own memory first, so the growth below is the request's.
    embed_images(&server, vec![frame(64, 64, 1)]).await.unwrap();
    let before = server.peak_rss();
    let black = png(image::DynamicImage::ImageRgb8(image::RgbImage::new(
        4096, 4096,
    )));
    let images = (0..8).map(|_| encoded(black.clone())).collect();
    let rows = embed_images(&server, images).await.unwrap();
    assert_eq!(rows.len(), 8);
    let grew = server.peak_rss().saturating_sub(before);
    // One 4096 x 4096 RGB image takes about 100 MB to preprocess: the budget admits one at a
    // time. Slack covers the request message, allocator and runtime.
    let bound = budget + (96 << 20);
    assert!(
        grew < bound,
        "peak RSS grew by {} MiB, bound {} MiB",
        grew >> 20,
        bound >> 20
    );
    // An image that could never fit the budget is refused, naming the flag.
    let small = TestServer::start(&["--max-decode-bytes", &(32u64 << 20).to_string()]);
    assert_invalid(
        embed_images(&small, vec![encoded(black)]).await,
        &["images[0]", "--max-decode-bytes"],
    );
}

/// A JPEG cut to a fifth of its bytes used to be filled with grey and embedded.
#[tokio::test]
async fn truncated_images_are_invalid_argument() {
    let server = TestServer::start(&[]);
    let whole = jpeg(320, 240);
    assert!(
        embed_images(&server, vec![encoded(whole.clone())])
            .await
            .is_ok()
    );
    let cut = whole[..whole.len() / 5].to_vec();
    assert_invalid(
        embed_images(&server, vec![frame(8, 8, 0), encoded(cut)]).await,
        &["images[1]", "truncated"],
    );
    let png = png(image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(
        200,
        200,
        |x, y| image::Rgb([x as u8, y as u8, (x ^ y) as u8]),
    )));
    let cut = png[..png.len() / 2].to_vec();
    assert_invalid(
        embed_images(&server, vec![encoded(cut)]).await,
        &["images[0]"],
    );
}

/// Requests that can never fit are INVALID_ARGUMENT (do not retry), not RESOURCE_EXHAUSTED.
#[tokio::test]
async fn requests_that_never_fit_are_invalid_argument() {
    let server = TestServer::start(&["--queue-size", "16"]);
    let mut client = server.client().await;
    let texts: Vec<String> = (0..1500).map(|i| format!("instruction {i}")).collect();
    assert_invalid(
        client
            .embed(EmbedRequest {
                images: vec![],
                texts,
            })
            .await,
        &["texts", "--max-texts-per-request"],
    );
    let templates: Vec<String> = (0..1100).map(|i| format!("{{}} number {i}")).collect();
    let similarity = |custom: Vec<String>| SimilarityRequest {
        images: vec![frame(8, 8, 0)],
        text: "a red snake".into(),
        templates: TemplateSet::Custom as i32,
        custom_templates: custom,
        ..Default::default()
    };
    assert_invalid(
        client.similarity(similarity(templates)).await,
        &["custom_templates", "--max-templates"],
    );
    let huge = vec![format!("{{}} {}", "x".repeat(1 << 20))];
    assert_invalid(
        client.similarity(similarity(huge)).await,
        &["custom_templates[0]", "--max-template-bytes"],
    );
    // 32 images within --max-images-per-request but beyond a 16-job queue.
    let images = (0..32).map(|i| frame(8, 8, i)).collect();
    assert_invalid(embed_images(&server, images).await, &["--queue-size"]);
    // 40 distinct texts beyond the text queue.
    let texts: Vec<String> = (0..40).map(|i| format!("text {i}")).collect();
    assert_invalid(
        client
            .embed(EmbedRequest {
                images: vec![],
                texts,
            })
            .await,
        &["--queue-size"],
    );
    // The server still serves.
    assert!(embed_images(&server, vec![frame(8, 8, 0)]).await.is_ok());
}

/// One cheap request (50,000 texts) used to stall every RPC, health checks included, for 13 s.
#[tokio::test]
async fn health_answers_while_the_heaviest_text_request_runs() {
    // The heavy request takes 10-50 s in a debug build on a busy 2-core machine: more than the
    // default --request-timeout must not fail a test about health.
    let server = TestServer::start(&["--request-timeout", "300s"]);
    let heavy_texts: Vec<String> = (0..256)
        .map(|i| format!("{i} {}", "pick up the red block and ".repeat(600)))
        .collect();
    assert!(heavy_texts.iter().all(|t| t.len() <= 16 * 1024));
    let mut client = server.client().await;
    let heavy = tokio::spawn(async move {
        client
            .embed(EmbedRequest {
                images: vec![],
                texts: heavy_texts,
            })
            .await
    });
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let mut worst = Duration::ZERO;
    let mut probes = 0;
    while !heavy.is_finished() {
        let t = Instant::now();
        health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .unwrap();
        worst = worst.max(t.elapsed());
        probes += 1;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let response = heavy.await.unwrap().unwrap().into_inner();
    assert_eq!(response.texts.len(), 256);
    eprintln!("{probes} health probes, slowest {worst:?}");
    assert!(
        probes >= 3,
        "the heavy request finished too fast to test ({probes} probes)"
    );
    // The target is 100 ms; the bound leaves room for a debug build on a shared 2-core VM.
    assert!(
        worst < Duration::from_millis(500),
        "a health check took {worst:?}"
    );
}

/// One unary gRPC call over plain HTTP/2; returns the status code the server answered.
async fn raw_grpc_call(addr: &str, path: &str, message: Vec<u8>, headers: &[(&str, &str)]) -> Code {
    use http_body_util::BodyExt;
    let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut sender, connection) = hyper::client::conn::http2::handshake(
        hyper_util::rt::TokioExecutor::new(),
        hyper_util::rt::TokioIo::new(stream),
    )
    .await
    .unwrap();
    tokio::spawn(connection);
    let mut body = vec![0u8];
    body.extend((message.len() as u32).to_be_bytes());
    body.extend(message);
    let mut request = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (name, value) in headers {
        request = request.header(*name, *value);
    }
    let request = request
        .body(http_body_util::Full::new(bytes::Bytes::from(body)))
        .unwrap();
    let response = sender.send_request(request).await.unwrap();
    let head = response.headers().clone();
    let trailers = response
        .into_body()
        .collect()
        .await
        .unwrap()
        .trailers()
        .cloned();
    tonic::Status::from_header_map(&head)
        .or_else(|| trailers.as_ref().and_then(tonic::Status::from_header_map))
        .map_or(Code::Ok, |s| s.code())
}

/// Expired deadlines are DEADLINE_EXCEEDED, and every ending is counted.
#[tokio::test]
async fn deadlines_and_cancellations_are_answered_and_counted() {
    let server = TestServer::start(&["--max-batch", "1", "--max-delay", "0ms"]);
    let slow = || EmbedRequest {
        images: (0..32).map(|i| frame(320, 240, i)).collect(),
        texts: vec![],
    };
    // tonic's client enforces deadlines itself (and calls them CANCELLED), so the deadline
    // goes out as a bare header from a plain HTTP/2 client, which waits for the server's answer.
    let code = raw_grpc_call(
        &server.addr,
        "/reward.v1.RewardService/Embed",
        prost::Message::encode_to_vec(&slow()),
        &[("grpc-timeout", "150m")],
    )
    .await;
    assert_eq!(code, Code::DeadlineExceeded);
    // A caller that gives up is counted as cancelled. The first request's decodes may still
    // be finishing after its answer, so "the server has it" is read from the in-flight gauge:
    // wait for the first request to leave it, then for the second to enter it.
    let in_flight = || server.metric("reward_requests_in_flight");
    let started = Instant::now();
    while in_flight() != 0.0 {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the expired request stayed in flight"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut client = server.client().await;
    let gone = tokio::spawn(async move { client.embed(slow()).await });
    while in_flight() < 1.0 {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the second request never arrived"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    gone.abort();
    let counted = |status: &str| {
        server.metric(&format!(
            "reward_requests_total{{rpc=\"Embed\",status=\"{status}\"}}"
        ))
    };
    let started = Instant::now();
    while (counted("deadline_exceeded") < 1.0 || counted("cancelled") < 1.0)
        && started.elapsed() < Duration::from_secs(10)
    {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let text = server.metrics();
    let lines: Vec<_> = text
        .lines()
        .filter(|l| l.starts_with("reward_requests_total"))
        .collect();
    assert_eq!(counted("deadline_exceeded"), 1.0, "{lines:?}");
    assert_eq!(counted("cancelled"), 1.0, "{lines:?}");
}

/// Too many requests at once are refused before their messages are read.
#[tokio::test]
async fn concurrent_requests_are_capped() {
    let server = TestServer::start(&["--max-concurrent-requests", "2", "--max-batch", "1"]);
    let outcomes = concurrent_embeds(&server, 8, |i| {
        (0..16).map(|k| frame(320, 240, i * 16 + k)).collect()
    })
    .await;
    let mut refused = 0;
    for outcome in outcomes {
        if let Err(s) = outcome {
            assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
            assert!(s.message().contains("--max-concurrent-requests"), "{s:?}");
            refused += 1;
        }
    }
    assert!(refused > 0);
    // Health is not a reward RPC and is never refused.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    assert!(
        health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .is_ok()
    );
}

/// A gzip bomb over the limit is the caller's mistake, as the README says.
#[tokio::test]
async fn compressed_messages_over_the_limit_are_invalid_argument() {
    let server = TestServer::start(&["--max-message-bytes", &(1u32 << 20).to_string()]);
    let mut client = server
        .client()
        .await
        .send_compressed(CompressionEncoding::Gzip);
    // 4 MB of zeros compress to a few kB.
    let request = EmbedRequest {
        images: vec![raw(1024, 1365, vec![0; 1024 * 1365 * 3])],
        texts: vec![],
    };
    let status = client.embed(request).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
}

/// No inf or NaN ever leaves the server.
#[tokio::test]
async fn reward_scales_that_overflow_are_invalid_argument() {
    let server = TestServer::start(&[]);
    let request = SimilarityRequest {
        images: vec![frame(16, 16, 3)],
        text: "a red snake".into(),
        low: Some(0.0),
        high: Some(1e-40),
        ..Default::default()
    };
    assert_invalid(
        server.client().await.similarity(request).await,
        &["too close"],
    );
}

/// Client strings are escaped in logs and cut short in errors.
#[tokio::test]
async fn client_strings_cannot_forge_logs_or_blow_up_errors() {
    let server = TestServer::start_with_model(
        &tiny_clip(),
        &[
            "--head",
            "synth=models/tiny-clip/heads/synth/head.safetensors",
        ],
    );
    let score = |head: String| ScoreTrajectoryRequest {
        trajectories: vec![Trajectory {
            frames: vec![frame(8, 8, 0)],
            instruction: "stack the blocks".into(),
        }],
        head,
        ..Default::default()
    };
    let mut client = server.client().await;
    let forged = "nope\nFORGED reward-server log line \u{1b}[2J".to_string();
    let status = client.score_trajectory(score(forged)).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    assert!(!status.message().contains('\n'), "{status:?}");
    let long = "h".repeat(64 * 1024);
    let status = client.score_trajectory(score(long)).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    assert!(
        status.message().len() < 300,
        "{} bytes",
        status.message().len()
    );
    tokio::time::sleep(Duration::from_millis(100)).await;
    let stderr = server.stderr();
    assert!(
        !stderr
            .iter()
            .any(|l| l.starts_with("FORGED") || l.contains('\u{1b}')),
        "{stderr:?}"
    );
}

/// Opens a TCP connection that never says anything.
fn silent_connection(addr: &str) -> TcpStream {
    TcpStream::connect(addr).unwrap()
}

/// Opens an HTTP/2 connection with one Embed stream whose body never finishes.
fn stuck_stream(addr: &str) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").unwrap();
    // An empty SETTINGS frame.
    s.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]).unwrap();
    // HEADERS (END_HEADERS, not END_STREAM), every field a literal without indexing.
    let mut block = Vec::new();
    for (name, value) in [
        (":method", "POST"),
        (":scheme", "http"),
        (":path", "/reward.v1.RewardService/Embed"),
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

/// Silent and half-open connections used to hold SIGTERM up forever.
#[tokio::test]
async fn sigterm_finishes_within_the_grace_whatever_is_open() {
    // A stuck stream counts as in flight: the grace bounds it.
    let mut server = TestServer::start(&["--shutdown-grace", "2s"]);
    let silent: Vec<_> = (0..20).map(|_| silent_connection(&server.addr)).collect();
    let stuck = stuck_stream(&server.addr);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let started = Instant::now();
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(4))
        .expect("exits within the grace plus 2 s");
    assert!(status.success(), "{status:?}");
    eprintln!(
        "exited {:?} after SIGTERM with a stuck stream",
        started.elapsed()
    );
    drop((silent, stuck));

    // Idle connections alone do not count: no need to wait for the grace at all.
    let mut server = TestServer::start(&["--shutdown-grace", "30s"]);
    let silent: Vec<_> = (0..20).map(|_| silent_connection(&server.addr)).collect();
    let _client = server.client().await;
    let started = Instant::now();
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(3))
        .expect("exits at once when nothing is in flight");
    assert!(status.success(), "{status:?}");
    eprintln!(
        "exited {:?} after SIGTERM with idle connections",
        started.elapsed()
    );
    drop(silent);
}

/// A second SIGTERM means now, even with requests in flight.
#[tokio::test]
async fn a_second_sigterm_exits_at_once() {
    let mut server = TestServer::start(&["--shutdown-grace", "60s"]);
    let _stuck = stuck_stream(&server.addr);
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.signal_term();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        server.wait_exit(Duration::ZERO).is_none(),
        "the grace is 60 s"
    );
    server.signal_term();
    let status = server
        .wait_exit(Duration::from_secs(2))
        .expect("a second signal exits at once");
    assert!(!status.success());
}

/// Out of file descriptors, the accept loop used to spin at 90% CPU without a word.
#[tokio::test]
async fn running_out_of_file_descriptors_backs_off() {
    let server = TestServer::start_with_fd_limit(64, &[]);
    let connections: Vec<_> = (0..100)
        .filter_map(|_| TcpStream::connect(&server.addr).ok())
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (ticks, t) = (server.cpu_ticks(), Instant::now());
    tokio::time::sleep(Duration::from_secs(2)).await;
    let used = (server.cpu_ticks() - ticks) as f64 / 100.0 / t.elapsed().as_secs_f64();
    assert!(
        used < 0.25,
        "the idle server used {:.0}% of a core",
        used * 100.0
    );
    let warnings = server
        .stderr()
        .iter()
        .filter(|l| l.contains("cannot accept connections"))
        .count();
    assert!((1..=6).contains(&warnings), "{warnings} warnings in 2.3 s");
    drop(connections);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(embed_images(&server, vec![frame(8, 8, 0)]).await.is_ok());
}

fn start_with_config(edit: impl Fn(&std::path::Path)) -> (bool, String) {
    let dir = tempfile::tempdir().unwrap();
    copy_tiny_clip(dir.path());
    edit(dir.path());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_reward-server"))
        .args(["--listen", "127.0.0.1:0", "--no-metrics", "--model"])
        .arg(dir.path())
        .current_dir(repo())
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

fn set_json(dir: &std::path::Path, file: &str, edit: impl Fn(&mut serde_json::Value)) {
    let path = dir.join(file);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(path, json.to_string()).unwrap();
}

/// Malformed model configs used to start and fail later, or silently serve wrong tensors.
#[test]
fn malformed_model_configs_refuse_to_start() {
    const PRE: &str = "preprocessor_config.json";
    type Edit = Box<dyn Fn(&std::path::Path)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "size 2^32 + 64",
            Box::new(|d| set_json(d, PRE, |j| j["size"] = serde_json::json!(4_294_967_360u64))),
            "size",
        ),
        (
            "rescale_factor \"x\"",
            Box::new(|d| set_json(d, PRE, |j| j["rescale_factor"] = serde_json::json!("x"))),
            "rescale_factor",
        ),
        (
            "rescale_factor 0",
            Box::new(|d| set_json(d, PRE, |j| j["rescale_factor"] = serde_json::json!(0))),
            "rescale_factor",
        ),
        (
            "an array",
            Box::new(|d| std::fs::write(d.join(PRE), "[224]").unwrap()),
            "not a JSON object",
        ),
        (
            "max_position_embeddings 200",
            Box::new(|d| {
                set_json(d, "config.json", |j| {
                    j["text_config"]["max_position_embeddings"] = serde_json::json!(200)
                })
            }),
            "max_position_embeddings",
        ),
    ];
    for (name, edit, field) in cases {
        let (ok, stderr) = start_with_config(edit);
        assert!(!ok, "{name}: started");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        let last = stderr.lines().last().unwrap_or_default();
        assert!(
            last.contains(field) && (last.contains(".json")),
            "{name}: {last:?} (stderr {stderr:?})"
        );
    }
}

/// Request messages share one byte budget: concurrent large messages beyond it are refused.
#[tokio::test]
async fn request_bytes_in_flight_are_bounded() {
    let mib = 1u64 << 20;
    let server = TestServer::start(&[
        "--max-message-bytes",
        &(4 * mib).to_string(),
        "--max-inflight-request-bytes",
        &(4 * mib).to_string(),
        "--max-batch",
        "1",
    ]);
    // Each message is 3 MB: two cannot be held at once.
    let outcomes = concurrent_embeds(&server, 6, |i| {
        (0..4).map(|k| frame(512, 512, i * 4 + k)).collect()
    })
    .await;
    let (mut ok, mut refused) = (0, 0);
    for outcome in outcomes {
        match outcome {
            Ok(_) => ok += 1,
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(
                    s.message().contains("--max-inflight-request-bytes"),
                    "{s:?}"
                );
                refused += 1;
            }
        }
    }
    assert!(ok >= 1 && refused >= 1, "ok {ok}, refused {refused}");
    // Once they are done the budget is whole again.
    assert!(
        embed_images(&server, vec![frame(512, 512, 99)])
            .await
            .is_ok()
    );
    // A budget below the largest message could never serve it: refused at start.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_reward-server"))
        .args(["--model", "models/tiny-clip"])
        .args(["--listen", "127.0.0.1:0", "--no-metrics"])
        .args(["--max-message-bytes", "2000000"])
        .args(["--max-inflight-request-bytes", "1000000"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--max-inflight-request-bytes"), "{stderr}");
}
