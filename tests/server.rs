//! Integration tests: the real binary on a loopback port, the real ONNX Runtime, a real tonic
//! client. Every RPC serves what it should: Info, health and reflection, embeddings against the
//! Python reference, similarities, batching, the text cache, metrics, gzip and int8 graphs. Bad
//! inputs are in `inputs.rs`, bounds in `limits.rs`, SIGTERM in `shutdown.rs`.

mod common;

use std::sync::Arc;

use common::{TestServer, encoded, frame, max_diff, norm, repo, similarity};
use reward_server::proto::{EmbedRequest, InfoRequest, SimilarityRequest, TemplateSet};
use reward_server::similarity::{GoalBaseline, dot, ensemble};

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(repo().join("tests/fixtures").join(name)).unwrap()
}

async fn embed_texts(server: &TestServer, texts: &[String]) -> Vec<Vec<f32>> {
    let resp = server
        .client()
        .await
        .embed(EmbedRequest {
            images: vec![],
            texts: texts.to_vec(),
        })
        .await
        .unwrap()
        .into_inner();
    resp.texts.into_iter().map(|e| e.values).collect()
}

#[tokio::test]
async fn info_describes_the_loaded_model() {
    let server = TestServer::start(&[
        "--max-batch",
        "16",
        "--max-delay",
        "3ms",
        "--queue-size",
        "99",
    ]);
    let info = server
        .client()
        .await
        .info(InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.embedding_dim, 32);
    assert_eq!(info.image_size, 224);
    assert_eq!(info.context_length, 77);
    assert!(
        info.model_path.ends_with("models/tiny-clip"),
        "{}",
        info.model_path
    );
    let vision = info.vision.unwrap();
    assert_eq!(
        (vision.max_batch, vision.max_delay_us, vision.queue_size),
        (16, 3000, 99)
    );
    assert!(vision.onnx_file.ends_with("onnx/vision_model.onnx"));
    assert!(
        info.text
            .unwrap()
            .onnx_file
            .ends_with("onnx/text_model.onnx")
    );
    assert_eq!(info.server_version, env!("CARGO_PKG_VERSION"));
    assert!(!info.quantized);
    assert_eq!(info.model_fingerprint.len(), 64);
}

#[tokio::test]
async fn health_is_serving_and_reflection_lists_the_service() {
    use tonic_health::pb::{
        HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
    };
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let server = TestServer::start(&[]);
    let mut health = HealthClient::new(server.channel().await);
    for service in ["", "reward.v1.RewardService"] {
        let status = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status;
        assert_eq!(status, ServingStatus::Serving as i32, "service {service:?}");
    }

    let mut reflection = ServerReflectionClient::new(server.channel().await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected reflection reply {reply:?}");
    };
    let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"reward.v1.RewardService".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    // v1alpha too: grpcurl before 1.9, grpcui, Postman and grpcio-reflection ask only that, and
    // describe a service by asking for the file that defines it.
    use tonic_reflection::pb::v1alpha::{
        ServerReflectionRequest as AlphaRequest,
        server_reflection_client::ServerReflectionClient as AlphaClient,
        server_reflection_request::MessageRequest as AlphaMessage,
        server_reflection_response::MessageResponse as AlphaReply,
    };
    let mut alpha = AlphaClient::new(server.channel().await);
    let requests = [
        AlphaMessage::ListServices(String::new()),
        AlphaMessage::FileContainingSymbol("reward.v1.RewardService".into()),
    ]
    .map(|m| AlphaRequest {
        host: String::new(),
        message_request: Some(m),
    });
    let mut stream = alpha
        .server_reflection_info(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let Some(AlphaReply::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected v1alpha reflection reply {reply:?}");
    };
    assert!(
        list.service
            .iter()
            .any(|s| s.name == "reward.v1.RewardService"),
        "{list:?}"
    );
    let reply = stream.message().await.unwrap().unwrap();
    let Some(AlphaReply::FileDescriptorResponse(files)) = reply.message_response else {
        panic!("unexpected v1alpha reflection reply {reply:?}");
    };
    assert!(!files.file_descriptor_proto.is_empty());
}

#[derive(serde::Deserialize)]
struct Reference {
    image: RefImage,
    texts: Vec<RefText>,
}
#[derive(serde::Deserialize)]
struct RefImage {
    embedding: Vec<f32>,
}
#[derive(serde::Deserialize)]
struct RefText {
    text: String,
    embedding: Vec<f32>,
}

/// The server's embeddings agree with onnxruntime in Python fed OpenAI's own preprocessing.
#[tokio::test]
async fn embeddings_match_the_python_reference() {
    let reference: Reference =
        serde_json::from_slice(&fixture("tiny_clip_reference.json")).unwrap();
    let server = TestServer::start(&[]);
    let texts: Vec<String> = reference.texts.iter().map(|t| t.text.clone()).collect();
    let resp = server
        .client()
        .await
        .embed(EmbedRequest {
            images: vec![encoded(fixture("franz-kafka.jpg"))],
            texts,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.images.len(), 1);
    assert_eq!(resp.texts.len(), reference.texts.len());
    let image = &resp.images[0].values;
    assert!((norm(image) - 1.0).abs() < 1e-5);
    // Our JPEG decode and resize differ from PIL's by a grey level here and there.
    let cos = dot(image, &reference.image.embedding);
    assert!(cos > 0.999, "image cosine with the reference {cos}");
    for (ours, theirs) in resp.texts.iter().zip(&reference.texts) {
        assert!((norm(&ours.values) - 1.0).abs() < 1e-5);
        let d = max_diff(&ours.values, &theirs.embedding);
        assert!(d < 1e-4, "{:?}: max diff {d}", theirs.text);
    }
}

#[tokio::test]
async fn embed_keeps_request_order_for_every_image_kind() {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    let frames: Vec<_> = (0..5).map(|i| frame(40 + i * 10, 30 + i * 7, i)).collect();
    let batch = client
        .embed(EmbedRequest {
            images: frames.clone(),
            texts: vec!["a".into(), "b".into()],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(batch.images.len(), 5);
    for (i, f) in frames.into_iter().enumerate() {
        let alone = client
            .embed(EmbedRequest {
                images: vec![f],
                texts: vec![],
            })
            .await
            .unwrap()
            .into_inner();
        assert!(
            max_diff(&alone.images[0].values, &batch.images[i].values) < 1e-5,
            "image {i}"
        );
    }
    let texts = embed_texts(&server, &["b".into()]).await;
    assert!(max_diff(&texts[0], &batch.texts[1].values) < 1e-5);
}

#[tokio::test]
async fn similarity_is_cosine_scaled_and_ensembled() {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    let images = vec![encoded(fixture("franz-kafka.jpg")), frame(64, 64, 3)];
    let embedded = client
        .embed(EmbedRequest {
            images: images.clone(),
            texts: vec![],
        })
        .await
        .unwrap()
        .into_inner();
    let x: Vec<Vec<f32>> = embedded.images.into_iter().map(|e| e.values).collect();

    // No template: the text verbatim; default scaling r = 5 s - 2.
    let text = "a green snake shaped as the letter L";
    let resp = client
        .similarity(similarity(images.clone(), text))
        .await
        .unwrap()
        .into_inner();
    let t = &embed_texts(&server, &[text.to_string()]).await[0];
    for (i, xi) in x.iter().enumerate() {
        assert!((resp.similarities[i] - dot(xi, t)).abs() < 1e-5);
        assert!((resp.rewards[i] - (5.0 * resp.similarities[i] - 2.0)).abs() < 1e-4);
    }

    // Custom low/high.
    let req = SimilarityRequest {
        low: Some(0.0),
        high: Some(0.5),
        ..similarity(images.clone(), text)
    };
    let resp = client.similarity(req).await.unwrap().into_inner();
    assert!((resp.rewards[0] - (resp.similarities[0] / 0.5 - 1.0)).abs() < 1e-5);

    // Each template set equals the ensemble of its prompts embedded verbatim.
    let sets: Vec<(TemplateSet, Vec<String>, Vec<String>)> = vec![
        (
            TemplateSet::Photo,
            vec![],
            vec![format!("a photo of a {text}.")],
        ),
        (
            TemplateSet::Imagenet80,
            vec![],
            reward_server::templates::imagenet80()
                .map(|t| t.replacen("{}", text, 1))
                .collect(),
        ),
        (
            TemplateSet::Custom,
            vec!["{} in a game.".into(), "art of {}".into()],
            vec![format!("{text} in a game."), format!("art of {text}")],
        ),
    ];
    for (set, custom, prompts) in sets {
        let req = SimilarityRequest {
            templates: set as i32,
            custom_templates: custom,
            ..similarity(images.clone(), text)
        };
        let resp = client.similarity(req).await.unwrap().into_inner();
        let rows = embed_texts(&server, &prompts).await;
        let goal = ensemble(rows.iter().map(|r| &r[..])).unwrap();
        assert!(
            (resp.similarities[0] - dot(&x[0], &goal)).abs() < 1e-5,
            "{set:?}"
        );
        assert!(
            (resp.similarities[1] - dot(&x[1], &goal)).abs() < 1e-5,
            "{set:?}"
        );
    }

    // Goal-baseline: the VLM-RM reward with the baseline's embedding.
    let req = SimilarityRequest {
        baseline: "a snake".into(),
        alpha: 0.5,
        ..similarity(images.clone(), text)
    };
    let resp = client.similarity(req).await.unwrap().into_inner();
    let b = &embed_texts(&server, &["a snake".to_string()]).await[0];
    let gb = GoalBaseline::new(t, b, 0.5);
    for (i, xi) in x.iter().enumerate() {
        assert!((resp.rewards[i] - gb.reward(xi)).abs() < 1e-5);
        assert!((resp.similarities[i] - dot(xi, t)).abs() < 1e-5);
    }
}

/// An item's result must not depend on who else shared its batch.
#[tokio::test]
async fn results_are_identical_alone_and_in_a_batch_of_64() {
    let server = Arc::new(TestServer::start(&[
        "--max-batch",
        "64",
        "--max-delay",
        "50ms",
    ]));
    let mut client = server.client().await;
    let frames: Vec<_> = (0..64).map(|i| frame(48, 48, i)).collect();
    let mut alone = Vec::new();
    for f in &frames[..4] {
        let r = client
            .embed(EmbedRequest {
                images: vec![f.clone()],
                texts: vec![],
            })
            .await
            .unwrap();
        alone.push(r.into_inner().images.remove(0).values);
    }
    let runs_before = server.metric("reward_batch_size_count{tower=\"vision\"}");
    let together = client
        .embed(EmbedRequest {
            images: frames,
            texts: vec![],
        })
        .await
        .unwrap()
        .into_inner();
    let runs = server.metric("reward_batch_size_count{tower=\"vision\"}") - runs_before;
    assert!(
        runs < 64.0,
        "64 images took {runs} ONNX runs: nothing was batched"
    );
    for (i, a) in alone.iter().enumerate() {
        let d = max_diff(a, &together.images[i].values);
        assert!(d <= 1e-5, "image {i}: {d}");
    }
}

#[tokio::test]
async fn thirty_two_concurrent_callers_each_get_their_own_answer() {
    let server = Arc::new(TestServer::start(&["--max-batch", "32"]));
    let mut client = server.client().await;
    let text = "a red snake";
    let mut expected = Vec::new();
    for i in 0..32 {
        let r = client
            .similarity(similarity(vec![frame(32, 32, i)], text))
            .await
            .unwrap();
        expected.push(r.into_inner().similarities[0]);
    }
    let channel = server.channel().await;
    let tasks: Vec<_> = (0..32u32)
        .map(|i| {
            let mut c = reward_server::proto::reward_service_client::RewardServiceClient::new(
                channel.clone(),
            );
            tokio::spawn(async move {
                c.similarity(similarity(vec![frame(32, 32, i)], text))
                    .await
                    .map(|r| r.into_inner())
            })
        })
        .collect();
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap().unwrap();
        assert!((r.similarities[0] - expected[i]).abs() < 1e-5, "caller {i}");
    }
    let runs = server.metric("reward_batch_size_count{tower=\"vision\"}");
    let items = server.metric("reward_batch_size_sum{tower=\"vision\"}");
    assert!(
        items > runs,
        "no vision batch held more than one image ({items} items in {runs} runs)"
    );
}

#[tokio::test]
async fn a_repeated_instruction_does_not_touch_the_text_model() {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    let req = || SimilarityRequest {
        templates: TemplateSet::Imagenet80 as i32,
        ..similarity(vec![frame(32, 32, 0)], "a rainbow")
    };
    let first = client.similarity(req()).await.unwrap().into_inner();
    let text_runs = server.metric("reward_batch_size_count{tower=\"text\"}");
    let hits = server.metric("reward_text_cache_hits_total");
    assert!(text_runs >= 1.0);
    for _ in 0..3 {
        let again = client.similarity(req()).await.unwrap().into_inner();
        assert_eq!(again.similarities, first.similarities);
    }
    assert_eq!(
        server.metric("reward_batch_size_count{tower=\"text\"}"),
        text_runs
    );
    assert_eq!(server.metric("reward_text_cache_hits_total") - hits, 240.0);
}

#[tokio::test]
async fn metrics_endpoint_exposes_histograms_for_every_stage() {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    client
        .similarity(similarity(vec![frame(32, 32, 0)], "a red W"))
        .await
        .unwrap();
    let _ = client.similarity(similarity(vec![], "a red W")).await;
    let text = server.metrics();
    for series in [
        "reward_requests_total{rpc=\"Similarity\",status=\"ok\"} 1",
        "reward_requests_total{rpc=\"Similarity\",status=\"invalid_argument\"} 1",
        "reward_request_duration_seconds_bucket{rpc=\"Similarity\",status=\"ok\",le=\"0.005\"}",
        "reward_batch_size_bucket{tower=\"vision\",le=\"32\"}",
        "reward_queue_time_seconds_bucket{tower=\"text\",le=\"0.001\"}",
        "reward_inference_duration_seconds_bucket{tower=\"vision\",le=\"0.1\"}",
        "reward_preprocess_duration_seconds_bucket{le=\"0.01\"}",
        "reward_queue_depth{tower=\"vision\"}",
        "reward_text_cache_misses_total",
        "# TYPE reward_request_duration_seconds histogram",
    ] {
        assert!(text.contains(series), "/metrics lacks {series}:\n{text}");
    }
}

/// Compressed requests are read; answers are never compressed, even for a caller that accepts
/// gzip (grpcio sometimes hands a compressed answer over undecompressed: docs/api.md#compression).
#[tokio::test]
async fn gzip_compressed_requests_give_the_same_results_and_replies_are_not_compressed() {
    use tonic::codec::CompressionEncoding::Gzip;
    let server = TestServer::start(&[]);
    let request = || similarity(vec![frame(64, 64, 5), frame(30, 40, 6)], "a blue circle");
    let plain = server
        .client()
        .await
        .similarity(request())
        .await
        .unwrap()
        .into_inner();
    let mut gz = server
        .client()
        .await
        .send_compressed(Gzip)
        .accept_compressed(Gzip);
    let zipped = gz.similarity(request()).await.unwrap();
    assert_eq!(zipped.metadata().get("grpc-encoding"), None);
    assert_eq!(zipped.into_inner().similarities, plain.similarities);
}

#[tokio::test]
async fn quantized_graphs_serve_unit_embeddings() {
    let server = TestServer::start(&["--quantized"]);
    let mut client = server.client().await;
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    assert!(info.quantized);
    assert!(
        info.vision
            .unwrap()
            .onnx_file
            .ends_with("vision_model_quantized.onnx")
    );
    let r = client
        .embed(EmbedRequest {
            images: vec![encoded(fixture("franz-kafka.jpg"))],
            texts: vec!["a cat".into()],
        })
        .await
        .unwrap()
        .into_inner();
    assert!((norm(&r.images[0].values) - 1.0).abs() < 1e-5);
    assert!((norm(&r.texts[0].values) - 1.0).abs() < 1e-5);
}
