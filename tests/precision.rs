//! `--precision fp32|fp16|int8`: the real binary serving tiny-clip's fp16 twins
//! (`onnx/*_fp16.onnx`, from `tools/export_clip.py --fp16-only`) against its fp32 graphs, and
//! the int8 graphs (the start-up errors of a missing twin or conflicting flags: `startup.rs`).

mod common;

use common::{TestServer, cosine, encoded, frame, repo};
use reward_server::proto::{EmbedRequest, InfoRequest, InfoResponse};

/// Least cosine of an fp16 row to its fp32 row (the export check's bound).
const MIN_COSINE: f32 = 0.999;

fn request() -> EmbedRequest {
    let kafka = std::fs::read(repo().join("tests/fixtures/franz-kafka.jpg")).unwrap();
    EmbedRequest {
        images: vec![
            encoded(kafka),
            frame(64, 64, 1),
            frame(300, 200, 7),
            frame(17, 90, 3),
        ],
        texts: vec![
            "a photo of a cat.".into(),
            "a red snake".into(),
            "the robot arm picks up the red block and puts it in the bowl".into(),
            "robot ".repeat(100),
        ],
    }
}

async fn embed_and_info(server: &TestServer) -> (Vec<Vec<f32>>, Vec<Vec<f32>>, InfoResponse) {
    let mut client = server.client().await;
    let r = client.embed(request()).await.unwrap().into_inner();
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    let rows = |e: Vec<reward_server::proto::Embedding>| e.into_iter().map(|e| e.values).collect();
    (rows(r.images), rows(r.texts), info)
}

#[tokio::test]
async fn fp16_twins_serve_the_fp32_embeddings_within_cosine_0_999() {
    let fp32 = TestServer::start(&[]);
    let fp16 = TestServer::start(&["--precision", "fp16"]);
    let (images32, texts32, info32) = embed_and_info(&fp32).await;
    let (images16, texts16, info16) = embed_and_info(&fp16).await;

    assert_eq!(info32.precision, "fp32");
    assert!(!info32.quantized);
    assert_eq!(info16.precision, "fp16");
    assert!(!info16.quantized);
    for (tower, file) in [
        (info16.vision.as_ref(), "onnx/vision_model_fp16.onnx"),
        (info16.text.as_ref(), "onnx/text_model_fp16.onnx"),
    ] {
        let onnx = &tower.unwrap().onnx_file;
        assert!(onnx.ends_with(file), "{onnx}");
    }
    assert_eq!(info16.embedding_dim, info32.embedding_dim);
    assert_eq!(
        info16.model_fingerprint, info32.model_fingerprint,
        "the fingerprint names the model (its fp32 graphs), whichever twin is served"
    );

    for (kind, rows16, rows32) in [
        ("image", &images16, &images32),
        ("text", &texts16, &texts32),
    ] {
        assert_eq!(rows16.len(), rows32.len());
        let mut least = f32::INFINITY;
        for (i, (a, b)) in rows16.iter().zip(rows32).enumerate() {
            assert!(
                (common::norm(a) - 1.0).abs() < 1e-5,
                "{kind} {i} is not unit"
            );
            let c = cosine(a, b);
            assert!(c >= MIN_COSINE, "{kind} {i}: cosine {c} to fp32");
            least = least.min(c);
        }
        eprintln!("{kind}: least cosine of fp16 to fp32 {least}");
        // The twins are really in use: float16 arithmetic does not give fp32's bits.
        assert!(
            rows16
                .iter()
                .zip(rows32)
                .any(|(a, b)| common::max_diff(a, b) > 0.0),
            "{kind} embeddings are bit-identical: fp32 graphs served?"
        );
    }
    let logged = fp16.execution_provider_line();
    assert!(
        logged.contains("precision=fp16"),
        "the start log names the precision: {logged}"
    );
}

/// A head trained on the model (on its fp32 embeddings) serves at every precision.
#[tokio::test]
async fn the_models_own_head_serves_at_every_precision() {
    for precision in ["fp16", "int8"] {
        let server = TestServer::start(&["--precision", precision, "--model-heads"]);
        let (_, _, info) = embed_and_info(&server).await;
        let heads: Vec<&str> = info.heads.iter().map(|h| h.name.as_str()).collect();
        assert_eq!(heads, ["synth"], "{precision}: {heads:?}");
    }
}

#[tokio::test]
async fn quantized_is_the_int8_precision() {
    let server = TestServer::start(&["--quantized"]);
    let (_, _, info) = embed_and_info(&server).await;
    assert_eq!(info.precision, "int8");
    assert!(info.quantized);
    assert!(
        info.vision
            .unwrap()
            .onnx_file
            .ends_with("onnx/vision_model_quantized.onnx")
    );
}
