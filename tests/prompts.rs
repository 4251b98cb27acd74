//! Learned prompts (`--prompt NAME=PATH`) and client goal vectors (`goal_embedding`) against the
//! real binary: the similarities are the cosines with the stored vector, names and exclusivity
//! are checked, and files reload (a prompt tuned on another CLIP is refused at start: `startup.rs`).

mod common;

use std::time::{Duration, Instant};

use common::{TestServer, cosine, frame, goal_vector as vector, write_prompt};
use reward_server::proto::{
    EmbedRequest, Embedding, InfoRequest, SimilarityRequest,
    reward_service_client::RewardServiceClient,
};
use tonic::Code;
use tonic::transport::Channel;

/// The model's fingerprint and embedding size, and the embeddings of `images`, from a server
/// without prompts.
async fn reference(images: &[reward_server::proto::Image]) -> (String, Vec<Vec<f32>>) {
    let server = TestServer::start(&[]);
    let mut client = server.client().await;
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    let rows = client
        .embed(EmbedRequest {
            images: images.to_vec(),
            texts: vec![],
        })
        .await
        .unwrap()
        .into_inner()
        .images
        .into_iter()
        .map(|e| e.values)
        .collect();
    (info.model_fingerprint, rows)
}

async fn similarities(
    client: &mut RewardServiceClient<Channel>,
    request: SimilarityRequest,
) -> Result<Vec<f32>, tonic::Status> {
    Ok(client.similarity(request).await?.into_inner().similarities)
}

#[tokio::test]
async fn learned_prompts_and_goal_vectors_score_as_their_cosines() {
    let images: Vec<_> = (0..3).map(|i| frame(32, 24, i)).collect();
    let (fingerprint, rows) = reference(&images).await;
    let dim = rows[0].len();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("red_W.safetensors");
    let v = vector(dim, 1.0);
    write_prompt(&file, &v, "a red W", &fingerprint);
    let spec = format!("red_W={}", file.display());
    let server = TestServer::start(&["--prompt", &spec, "--head-reload-interval", "100ms"]);
    let mut client = server.client().await;

    // Info lists it.
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    let listed: Vec<_> = info
        .prompts
        .iter()
        .map(|p| (p.name.as_str(), p.goal.as_str()))
        .collect();
    assert_eq!(listed, [("red_W", "a red W")]);
    assert_eq!(
        (info.prompts[0].context_vectors, info.prompts[0].references),
        (4, 10)
    );

    let by_prompt = similarities(
        &mut client,
        SimilarityRequest {
            images: images.clone(),
            prompt: "red_W".into(),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let by_vector = similarities(
        &mut client,
        SimilarityRequest {
            images: images.clone(),
            goal_embedding: Some(Embedding { values: v.clone() }),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    for (i, row) in rows.iter().enumerate() {
        let expected = cosine(row, &v);
        assert!((by_prompt[i] - expected).abs() < 1e-5, "prompt, image {i}");
        assert!(
            (by_vector[i] - expected).abs() < 1e-5,
            "goal_embedding, image {i}"
        );
    }

    // Unknown names say which are loaded; two goals at once are refused.
    let e = similarities(
        &mut client,
        SimilarityRequest {
            images: images.clone(),
            prompt: "blue_O".into(),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("red_W"), "{}", e.message());
    let e = similarities(
        &mut client,
        SimilarityRequest {
            images: images.clone(),
            text: "a red W".into(),
            prompt: "red_W".into(),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().contains("text and prompt are both set"),
        "{}",
        e.message()
    );
    let e = similarities(
        &mut client,
        SimilarityRequest {
            images: images.clone(),
            goal_embedding: Some(Embedding {
                values: vec![1.0; dim + 1],
            }),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().contains(&format!("{} values", dim + 1)),
        "{}",
        e.message()
    );

    // A retuned prompt swaps in without a restart; a broken file keeps the old one.
    let w = vector(dim, 5.0);
    write_prompt(&file, &w, "a red W", &fingerprint);
    let expected = cosine(&rows[0], &w);
    let deadline = Instant::now() + Duration::from_secs(10);
    let score = |client: &mut RewardServiceClient<Channel>| {
        let request = SimilarityRequest {
            images: vec![images[0].clone()],
            prompt: "red_W".into(),
            ..Default::default()
        };
        let mut client = client.clone();
        async move { similarities(&mut client, request).await.unwrap()[0] }
    };
    while (score(&mut client).await - expected).abs() > 1e-5 {
        assert!(
            Instant::now() < deadline,
            "the retuned prompt was not reloaded"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    std::fs::write(&file, b"half a file").unwrap();
    server
        .wait_for_metric(
            "reward_prompt_reloads_total{prompt=\"red_W\",result=\"error\"}",
            |n| n >= 1.0,
            Duration::from_secs(10),
        )
        .await;
    assert!((score(&mut client).await - expected).abs() < 1e-5);
}
