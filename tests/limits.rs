//! Resource bounds against the real binary. Each test names the resource and the flag that bounds
//! it: decode memory, the queues, concurrent requests, request bytes in flight and message sizes,
//! texts and templates per request, deadlines and the server-side request timeout. What could
//! never fit a bound is INVALID_ARGUMENT (do not retry); what is only full now is
//! RESOURCE_EXHAUSTED; and health answers meanwhile.

mod common;
#[path = "common/raw_grpc.rs"]
mod raw_grpc;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{
    TestServer, assert_invalid, concurrent_embeds, embed_images, encoded, frame, png, raw, repo,
    wait_until,
};
use raw_grpc::{raw_grpc_call, send_raw_embed};
use reward_server::proto::{EmbedRequest, SimilarityRequest, TemplateSet};
use tonic::Code;
use tonic::codec::CompressionEncoding;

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

/// A request of a few small raw frames is preprocessed on the async runtime, skipping the decode
/// pool's two thread hops; what one request may spend there is bounded by
/// --inline-preprocess-bytes, and encoded images never are. The rows are the same either way.
/// (On the shipped snake-clip, whose 64 px crop keeps a 64 x 64 frame's working memory at 72 KiB;
/// tiny-clip's 224 px crop, like ViT-B/32's, always goes to the pool at the default bound.)
#[tokio::test]
async fn only_small_raw_requests_are_preprocessed_on_the_runtime() {
    let model = repo().join("models/snake-clip");
    let server = TestServer::start_with_model(&model, &[]);
    let inline = || server.metric("reward_preprocess_inline_total");
    let pooled = || server.metric("reward_preprocess_duration_seconds_count");
    let start = (inline(), pooled());
    let one = embed_images(&server, vec![frame(64, 64, 1)]).await.unwrap();
    assert_eq!((inline(), pooled()), (start.0 + 1.0, start.1 + 1.0));
    // A PNG of the same size goes to the pool: decoding costs more than its size shows.
    let small_png = png(image::DynamicImage::ImageRgb8(image::RgbImage::new(64, 64)));
    embed_images(&server, vec![encoded(small_png)])
        .await
        .unwrap();
    assert_eq!(inline(), start.0 + 1.0);
    // 64 frames hold far more than the default 256 KiB in all: the whole request is pooled.
    let many = embed_images(&server, (0..64).map(|k| frame(64, 64, k)).collect())
        .await
        .unwrap();
    assert_eq!(inline(), start.0 + 1.0);
    assert_eq!(pooled(), start.1 + 66.0);
    // The same frame in a batch of 32 rather than 1: equal up to the kernels' rounding.
    let gap = many[1]
        .iter()
        .zip(&one[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        gap < 1e-5,
        "the pooled row differs from the inline one by {gap}"
    );
    // With the bound at 0 nothing runs on the runtime, and the row is the same.
    let off = TestServer::start_with_model(&model, &["--inline-preprocess-bytes", "0"]);
    let pooled_row = embed_images(&off, vec![frame(64, 64, 1)]).await.unwrap();
    assert_eq!(off.metric("reward_preprocess_inline_total"), 0.0);
    assert_eq!(pooled_row, one);
}

/// A `width x height` PNG of busy pixels, so decoding it takes real work.
fn noise_png(width: u32, height: u32) -> Vec<u8> {
    png(image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(
        width,
        height,
        |x, y| image::Rgb([(x * 7 + y) as u8, (x ^ y) as u8, (y * 3) as u8]),
    )))
}

/// Freed memory goes back to the kernel every --memory-trim-interval: once a burst of decodes
/// has been freed, a trim releases pages and is counted; with the interval at 0 the server never
/// trims.
#[tokio::test]
async fn freed_memory_is_handed_back_every_trim_interval() {
    let noise = noise_png(640, 480);
    let burst = |server| embed_images(server, (0..8).map(|_| encoded(noise.clone())).collect());
    let trims = "reward_memory_trims_total";
    // The server told never to trim goes first, so it has lived through at least one whole
    // interval of the other by the time that one has trimmed.
    let off = TestServer::start(&["--memory-trim-interval", "0s"]);
    burst(&off).await.unwrap();
    let server = TestServer::start(&["--memory-trim-interval", "1s"]);
    burst(&server).await.unwrap();
    server
        .wait_for_metric(trims, |n| n >= 1.0, Duration::from_secs(20))
        .await;
    assert_eq!(
        off.metric(trims),
        0.0,
        "a server told never to trim trimmed"
    );
}

/// Threads: a burst of requests whose images all wait for the blocking pool at once (their PNG
/// headers are read there, then preprocessed) starts at most `--blocking-threads` pool threads.
/// Beside it, the same burst against a server allowed tokio's own 512 starts more, so the bound
/// is what holds the count.
#[tokio::test]
async fn a_burst_starts_at_most_blocking_threads_pool_threads() {
    let noise = noise_png(320, 240);
    // Pool threads stay for 10 s after their last job, so the count right after the burst is its
    // peak.
    let started_by_burst = |bound: &'static str| {
        let noise = noise.clone();
        async move {
            let server = TestServer::start(&[
                "--blocking-threads",
                bound,
                "--decode-threads",
                "2",
                "--request-timeout",
                "0s",
            ]);
            embed_images(&server, vec![frame(8, 8, 0)]).await.unwrap();
            let idle = server.threads();
            // 48 at once fit the 64 request slots, so none waits past --admission-wait.
            for _ in 0..4 {
                let outcomes =
                    concurrent_embeds(&server, 48, |_| vec![encoded(noise.clone()); 2]).await;
                assert!(outcomes.iter().all(Result::is_ok), "{outcomes:?}");
            }
            server.threads().saturating_sub(idle)
        }
    };
    let bounded = started_by_burst("3").await;
    assert!(
        bounded <= 3,
        "--blocking-threads 3, yet the burst started {bounded} threads"
    );
    let unbounded = started_by_burst("512").await;
    assert!(
        unbounded > 3,
        "with room for 512 pool threads the burst started only {unbounded}: it tries nothing"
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
        // Paces the probes (not a wait for anything).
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

#[tokio::test]
async fn a_full_queue_answers_resource_exhausted_and_recovers() {
    let server = Arc::new(TestServer::start(&[
        "--queue-size",
        "4",
        "--max-batch",
        "1",
        "--max-delay",
        "0ms",
    ]));
    let outcomes = common::concurrent_embeds(&server, 12, |i| {
        (0..4).map(|k| frame(64, 64, i * 4 + k)).collect()
    })
    .await;
    let (mut ok, mut exhausted) = (0, 0);
    for outcome in outcomes {
        match outcome {
            Ok(r) => {
                assert_eq!(r.images.len(), 4);
                ok += 1;
            }
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(
                    s.message().contains("vision queue is full"),
                    "{}",
                    s.message()
                );
                exhausted += 1;
            }
        }
    }
    assert!(ok >= 1 && exhausted >= 1, "ok {ok}, exhausted {exhausted}");
    assert!(server.metric("reward_queue_rejected_total{tower=\"vision\"}") >= 1.0);
    // Overload is shed before the work: a refused request decoded none of its images.
    let preprocessed = server.metric("reward_preprocess_duration_seconds_count");
    assert_eq!(preprocessed, 4.0 * f64::from(ok), "{ok} requests served");
    let after = server
        .client()
        .await
        .embed(EmbedRequest {
            images: vec![frame(8, 8, 0)],
            texts: vec![],
        })
        .await;
    assert!(after.is_ok());
}

/// Too many requests at once, with no place to wait, are refused before their messages are read.
#[tokio::test]
async fn concurrent_requests_are_capped() {
    let server = TestServer::start(&[
        "--max-concurrent-requests",
        "2",
        "--max-waiting-requests",
        "0",
        "--max-batch",
        "1",
    ]);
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

#[tokio::test]
async fn a_message_over_the_size_limit_is_invalid_argument() {
    use prost::Message;
    let server = TestServer::start(&["--max-message-bytes", "1000000"]);
    let req = EmbedRequest {
        images: vec![raw(700, 700, vec![7; 700 * 700 * 3])],
        texts: vec![],
    };
    let status = send_raw_embed(&server, req.encode_to_vec(), false)
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("too large"),
        "{}",
        status.message()
    );
    let small = EmbedRequest {
        images: vec![frame(100, 100, 0)],
        texts: vec![],
    };
    assert!(server.client().await.embed(small).await.is_ok());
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
    let in_flight = "reward_requests_in_flight";
    server
        .wait_for_metric(in_flight, |n| n == 0.0, Duration::from_secs(10))
        .await;
    let mut client = server.client().await;
    let gone = tokio::spawn(async move { client.embed(slow()).await });
    server
        .wait_for_metric(in_flight, |n| n >= 1.0, Duration::from_secs(20))
        .await;
    gone.abort();
    let counted = |status: &str| {
        server.metric(&format!(
            "reward_requests_total{{rpc=\"Embed\",status=\"{status}\"}}"
        ))
    };
    // Both endings are counted soon after; the assertions below say which was not.
    let _ = wait_until(Duration::from_secs(10), || {
        counted("deadline_exceeded") >= 1.0 && counted("cancelled") >= 1.0
    })
    .await;
    let text = server.metrics();
    let lines: Vec<_> = text
        .lines()
        .filter(|l| l.starts_with("reward_requests_total"))
        .collect();
    assert_eq!(counted("deadline_exceeded"), 1.0, "{lines:?}");
    assert_eq!(counted("cancelled"), 1.0, "{lines:?}");
}

#[tokio::test]
async fn the_server_side_request_timeout_applies_without_a_caller_deadline() {
    let server = TestServer::start(&["--request-timeout", "200ms", "--max-batch", "1"]);
    let request = EmbedRequest {
        images: (0..64).map(|i| frame(320, 240, i)).collect(),
        texts: vec![],
    };
    let status = server.client().await.embed(request).await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("--request-timeout"), "{status:?}");
}

/// A request's slot is free the moment its answer arrives, and a tenant alone uses every slot:
/// three times as many callers as slots, with default flags otherwise, wait their turn and are
/// never refused.
#[tokio::test]
async fn callers_beyond_the_slots_wait_their_turn_and_are_never_refused() {
    let server = TestServer::start(&["--max-concurrent-requests", "4"]);
    let channel = server.channel().await;
    let tasks: Vec<_> = (0..12)
        .map(|i| {
            let mut client = reward_server::proto::reward_service_client::RewardServiceClient::new(
                channel.clone(),
            );
            tokio::spawn(async move {
                let mut refused = 0;
                for _ in 0..60 {
                    let request = SimilarityRequest {
                        images: vec![frame(8, 8, i)],
                        text: "a red snake".into(),
                        ..Default::default()
                    };
                    if let Err(status) = client.similarity(request).await {
                        assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
                        refused += 1;
                    }
                }
                refused
            })
        })
        .collect();
    let mut refused = 0;
    for t in tasks {
        refused += t.await.unwrap();
    }
    assert_eq!(refused, 0, "calls refused with 12 callers on 4 slots");
    assert_eq!(server.metric("reward_admission_wait_seconds_count"), 720.0);
    assert_eq!(server.metric("reward_admission_waiting"), 0.0);
}

/// Waiting for a request slot is bounded three ways: by the places in the line (a tenant alone
/// takes those before the fair reserve, `--max-waiting-requests`), by `--admission-wait`, and by
/// the caller's deadline. A waiter is served as soon as a slot frees, and none is left behind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn waiting_for_a_slot_is_bounded_in_places_time_and_deadline() {
    use reward_server::proto::InfoRequest;
    use tonic_types::StatusExt;
    let server = TestServer::start(&[
        "--max-concurrent-requests",
        "1",
        "--max-waiting-requests",
        "4",
        "--admission-wait",
        "500ms",
        "--header-timeout",
        "3s",
        "--idle-timeout",
        "60s",
    ]);
    let channel = server.channel().await;
    let client =
        || reward_server::proto::reward_service_client::RewardServiceClient::new(channel.clone());
    // A body that never arrives holds the only slot until the 3 s header deadline.
    let _stuck = server.hold_a_slot().await;
    let busy_reason = |s: &tonic::Status| {
        assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
        let details = s.get_error_details();
        assert!(details.retry_info().is_some(), "{s:?}");
        details.error_info().expect("ErrorInfo").reason.clone()
    };
    // Three wait: the line's places before its reserve.
    let waiters: Vec<_> = (0..3)
        .map(|_| {
            let mut c = client();
            tokio::spawn(async move { (c.info(InfoRequest {}).await, Instant::now()) })
        })
        .collect();
    server
        .wait_for_metric(
            "reward_admission_waiting",
            |n| n == 3.0,
            Duration::from_secs(5),
        )
        .await;
    let sent = Instant::now();
    let refused = client().info(InfoRequest {}).await.unwrap_err();
    assert!(
        sent.elapsed() < Duration::from_millis(400),
        "no place: refused at once"
    );
    assert_eq!(busy_reason(&refused), "SERVER_BUSY");
    for w in waiters {
        let (outcome, ended) = w.await.unwrap();
        assert_eq!(busy_reason(&outcome.unwrap_err()), "SERVER_BUSY");
        let waited = ended - sent;
        assert!(
            waited < Duration::from_millis(2500),
            "gave up at --admission-wait, after {waited:?}"
        );
    }
    // A caller whose deadline passes while it waits leaves the line (the server answers
    // DEADLINE_EXCEEDED just before the client's own timer would cancel).
    let mut short = tonic::Request::new(InfoRequest {});
    short.set_timeout(Duration::from_millis(200));
    let status = client().info(short).await.unwrap_err();
    assert!(
        matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{status:?}"
    );
    server
        .wait_for_metric(
            "reward_admission_waiting",
            |n| n == 0.0,
            Duration::from_secs(5),
        )
        .await;
    // Waiting long enough, a caller gets the slot the stalled body gives back.
    let server_wait = TestServer::start(&[
        "--max-concurrent-requests",
        "1",
        "--header-timeout",
        "1s",
        "--idle-timeout",
        "60s",
    ]);
    let _stuck = server_wait.hold_a_slot().await;
    let started = Instant::now();
    server_wait
        .client()
        .await
        .info(InfoRequest {})
        .await
        .expect("served once the slot frees");
    assert!(
        started.elapsed() >= Duration::from_millis(300),
        "it waited for the slot ({:?})",
        started.elapsed()
    );
    assert!(server_wait.metric("reward_admission_wait_seconds_sum") >= 0.3);
    assert_eq!(server_wait.metric("reward_admission_waiting"), 0.0);
}
