//! Hostile and malformed inputs against the real binary: every bad item is INVALID_ARGUMENT
//! naming it and never fails the good requests beside it; images of extreme aspect ratios cost a
//! crop; truncated images, non-UTF-8 text, malformed protobuf and overflowing reward scales are
//! refused; and client strings cannot forge log lines or blow up errors.

mod common;
#[path = "common/raw_grpc.rs"]
mod raw_grpc;

use std::io::Cursor;
use std::sync::Arc;
use std::time::Duration;

use common::{
    TestServer, assert_invalid, embed_images, encoded, frame, png, raw, similarity, tiny_clip,
};
use raw_grpc::send_raw_embed;
use reward_server::proto::{
    EmbedRequest, ScoreTrajectoryRequest, SimilarityRequest, TemplateSet, Trajectory,
};
use tonic::Code;

/// Longest a test waits for a log line the server writes at once.
const LOG_WAIT: Duration = Duration::from_secs(10);

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 90]));
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg)
        .unwrap();
    out
}

async fn expect_invalid(server: &TestServer, request: impl Into<Request>, needle: &str) {
    let mut client = server.client().await;
    let status = match request.into() {
        Request::Embed(r) => client.embed(r).await.map(|_| ()).unwrap_err(),
        Request::Similarity(r) => client.similarity(r).await.map(|_| ()).unwrap_err(),
    };
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains(needle),
        "{:?} lacks {needle:?}",
        status.message()
    );
}

enum Request {
    Embed(EmbedRequest),
    Similarity(SimilarityRequest),
}
impl From<EmbedRequest> for Request {
    fn from(r: EmbedRequest) -> Self {
        Self::Embed(r)
    }
}
impl From<SimilarityRequest> for Request {
    fn from(r: SimilarityRequest) -> Self {
        Self::Similarity(r)
    }
}

fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut png = Vec::new();
    image::RgbImage::new(4, 4)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    png[16..20].copy_from_slice(&width.to_be_bytes());
    png[20..24].copy_from_slice(&height.to_be_bytes());
    png
}

#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_item() {
    let server = TestServer::start(&[
        "--max-images-per-request",
        "8",
        "--max-pixels-per-image",
        "1000000",
    ]);
    let good = || frame(16, 16, 1);
    let embed = |images| EmbedRequest {
        images,
        texts: vec![],
    };
    expect_invalid(
        &server,
        embed(vec![good(), encoded(b"not an image".to_vec())]),
        "images[1]",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![encoded(b"not an image".to_vec())]),
        "unsupported image format",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![good(), good(), raw(0, 10, vec![])]),
        "images[2]: image has zero size",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![raw(4, 4, vec![0; 47])]),
        "images[0]: raw rgb has 47 bytes",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![raw(2000, 2000, vec![0; 12_000_000])]),
        "more than the limit of 1000000",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![good(), encoded(png_claiming(100_000, 100_000))]),
        "images[1]",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![encoded(vec![])]),
        "images[0]: image is empty",
    )
    .await;
    expect_invalid(
        &server,
        embed(vec![reward_server::proto::Image { data: None }]),
        "images[0] has no data",
    )
    .await;
    expect_invalid(
        &server,
        embed((0..9).map(|_| good()).collect()),
        "images has 9 items, more than the limit of 8",
    )
    .await;
    expect_invalid(&server, EmbedRequest::default(), "request is empty").await;
    expect_invalid(
        &server,
        EmbedRequest {
            images: vec![],
            texts: vec!["ok".into(), "  ".into()],
        },
        "texts[1] is empty",
    )
    .await;
    let long = "x".repeat(20_000);
    expect_invalid(
        &server,
        EmbedRequest {
            images: vec![],
            texts: vec![long],
        },
        "texts[0] is 20000 bytes",
    )
    .await;

    expect_invalid(&server, similarity(vec![good()], ""), "text is empty").await;
    expect_invalid(
        &server,
        similarity(vec![], "a red snake"),
        "images is empty",
    )
    .await;
    let req = SimilarityRequest {
        low: Some(0.5),
        high: Some(0.1),
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "low (0.5) must be below high (0.1)").await;
    let req = SimilarityRequest {
        templates: TemplateSet::Custom as i32,
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "custom_templates is empty").await;
    let req = SimilarityRequest {
        templates: TemplateSet::Custom as i32,
        custom_templates: vec!["{} ok".into(), "no slot".into()],
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "custom_templates[1]").await;
    let req = SimilarityRequest {
        templates: 42,
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "templates has unknown value 42").await;
    let req = SimilarityRequest {
        baseline: "a snake".into(),
        alpha: 1.5,
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "alpha (1.5) must be in [0, 1]").await;
    let req = SimilarityRequest {
        alpha: 0.5,
        ..similarity(vec![good()], "x")
    };
    expect_invalid(&server, req, "alpha is set but baseline is empty").await;

    // The server is still up and answers good requests.
    let ok = server
        .client()
        .await
        .similarity(similarity(vec![good()], "a red snake"))
        .await
        .unwrap();
    assert_eq!(ok.into_inner().similarities.len(), 1);
}

#[tokio::test]
async fn bad_requests_do_not_poison_concurrent_good_ones() {
    let server = Arc::new(TestServer::start(&["--max-delay", "20ms"]));
    let channel = server.channel().await;
    let tasks: Vec<_> = (0..24u32)
        .map(|i| {
            let mut c = reward_server::proto::reward_service_client::RewardServiceClient::new(
                channel.clone(),
            );
            tokio::spawn(async move {
                let image = if i % 3 == 0 {
                    encoded(b"garbage".to_vec())
                } else {
                    frame(24, 24, i)
                };
                (
                    i,
                    c.similarity(similarity(vec![image], "a blue circle")).await,
                )
            })
        })
        .collect();
    for t in tasks {
        let (i, result) = t.await.unwrap();
        if i % 3 == 0 {
            assert_eq!(result.unwrap_err().code(), Code::InvalidArgument);
        } else {
            assert_eq!(
                result.unwrap().into_inner().similarities.len(),
                1,
                "caller {i}"
            );
        }
    }
}

#[tokio::test]
async fn non_utf8_text_and_malformed_protobuf_are_invalid_argument() {
    use prost::Message;
    let server = TestServer::start(&[]);
    let req = EmbedRequest {
        images: vec![],
        texts: vec!["fine".into(), "XXbroken".into()],
    };
    let mut body = req.encode_to_vec();
    let at = body.windows(2).position(|w| w == b"XX").unwrap();
    body[at] = 0xc3; // a UTF-8 lead byte followed by 'X' is invalid
    let status = send_raw_embed(&server, body, true).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert_eq!(status.message(), "texts[1] is not valid UTF-8");

    let status = send_raw_embed(&server, vec![0x12, 0x50, 0x01], true)
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("not a valid protobuf message"),
        "{}",
        status.message()
    );

    // Still serving.
    let ok = server
        .client()
        .await
        .embed(EmbedRequest {
            images: vec![],
            texts: vec!["ok".into()],
        })
        .await;
    assert!(ok.is_ok());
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
    // Each refusal is logged (at info, "failed rpc=..."): read up to both lines, then the rest.
    let mut stderr = server.wait_for_log("failed rpc=", LOG_WAIT).await;
    stderr.extend(server.wait_for_log("failed rpc=", LOG_WAIT).await);
    stderr.extend(server.stderr());
    assert!(
        !stderr
            .iter()
            .any(|l| l.starts_with("FORGED") || l.contains('\u{1b}')),
        "{stderr:?}"
    );
}
