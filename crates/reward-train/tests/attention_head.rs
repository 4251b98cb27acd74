//! An order-aware (attention) reward head end to end against a real server on
//! `models/snake-clip`: order pairs of the synthetic benchmark are embedded, a head is trained
//! with `--pooling attention`, and the served `ScoreTrajectory` must give the trainer's own
//! predictions, and the plain-Rust head's score of the server's own embeddings for trajectories
//! of 1 frame, N frames and more than N frames.

mod cli;
#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;

use cli::{jsonl, ok, s};
use common::{TestServer, encoded, snake_clip};
use reward_server::head::RewardHead;
use reward_server::proto::{EmbedRequest, InfoRequest, ScoreTrajectoryRequest, Trajectory};
use reward_server::trajectory::sample_indices;
use serde_json::Value;

/// The PNG bytes of a manifest line's frames.
fn frames(root: &Path, line: &Value) -> Vec<Vec<u8>> {
    line["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| std::fs::read(root.join(f.as_str().unwrap())).unwrap())
        .collect()
}

#[tokio::test]
async fn an_attention_head_serves_the_trainers_scores_over_one_n_and_more_than_n_frames() {
    let dir = tempfile::tempdir().unwrap();
    let synth = dir.path().join("synth");
    ok(&[
        "synth",
        "--out",
        s(&synth),
        "--count",
        "40",
        "--seed",
        "2",
        "--tasks",
        "order",
    ]);
    let manifest = synth.join("manifest.jsonl");
    let manifest_lines = jsonl(&manifest);
    let embedder = TestServer::start_with_model(&snake_clip(), &[]);
    let cache = dir.path().join("cache");
    let url = format!("http://{}", embedder.addr);
    ok(&["embed", s(&manifest), "--server", &url, "--out", s(&cache)]);
    drop(embedder);

    let out = dir.path().join("head");
    let stdout = ok(&[
        "train",
        s(&cache),
        "--out",
        s(&out),
        "--pooling",
        "attention",
        "--attention-width",
        "16",
        "--attention-heads",
        "2",
        "--epochs",
        "3",
        "--hidden",
        "32",
    ]);
    assert!(stdout.contains("attention pooling"), "{stdout}");
    let head_path = out.join("head.safetensors");
    let (head, _) = RewardHead::load(&head_path).unwrap();
    assert_eq!(head.pooling.name(), "attention");
    assert_eq!(head.meta.num_frames, 8);
    let preds_path = dir.path().join("preds.jsonl");
    ok(&[
        "eval",
        s(&cache),
        "--head",
        s(&head_path),
        "--split",
        "all",
        "--predictions",
        s(&preds_path),
    ]);
    let preds = jsonl(&preds_path);
    // --by-task adds each task's figures, the tasks read from the manifest's meta.task.
    let by_task = ok(&[
        "eval",
        s(&cache),
        "--head",
        s(&head_path),
        "--split",
        "all",
        "--by-task",
    ]);
    let counted: usize = ["order-color", "order-shape", "order-swing"]
        .iter()
        .filter_map(|task| {
            let row = by_task.lines().find(|l| l.starts_with(task))?;
            row.split_whitespace().nth(1)?.parse::<usize>().ok()
        })
        .sum();
    assert_eq!(counted, manifest_lines.len(), "{by_task}");
    assert!(by_task.contains("order-swing"), "{by_task}");

    let spec = format!("order={}", s(&head_path));
    let server = TestServer::start_with_model(&snake_clip(), &["--head", &spec]);
    let mut client = server.client().await;
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.heads[0].pooling, "attention");
    assert_eq!(info.heads[0].num_frames, 8);

    // 30-frame trajectories (more than the head's 8): the trainer's own predictions.
    let picked = [0usize, 1, 6, 7];
    let request = ScoreTrajectoryRequest {
        trajectories: picked
            .iter()
            .map(|&i| Trajectory {
                frames: frames(&synth, &manifest_lines[i])
                    .into_iter()
                    .map(encoded)
                    .collect(),
                instruction: manifest_lines[i]["instruction"]
                    .as_str()
                    .unwrap()
                    .to_string(),
            })
            .collect(),
        head: "order".into(),
        num_frames: None,
    };
    let resp = client.score_trajectory(request).await.unwrap().into_inner();
    for (k, &i) in picked.iter().enumerate() {
        let want = preds[i]["normalized"].as_f64().unwrap() as f32;
        assert!(
            (resp.normalized[k] - want).abs() <= 1e-5,
            "trajectory {i}: served {}, trainer {want}",
            resp.normalized[k]
        );
    }
    // A forward episode and its reversal get different scores (a mean head cannot).
    assert_ne!(resp.normalized[0], resp.normalized[1]);

    // 1, 8 and 13 frames: the served reward is the head's score of the server's embeddings of
    // the sampled frames.
    let all = frames(&synth, &manifest_lines[2]);
    let instruction = manifest_lines[2]["instruction"]
        .as_str()
        .unwrap()
        .to_string();
    for t in [1usize, 8, 13] {
        let picked: Vec<Vec<u8>> = all[..t].to_vec();
        let embedded = client
            .embed(EmbedRequest {
                images: picked.iter().cloned().map(encoded).collect(),
                texts: vec![instruction.clone()],
            })
            .await
            .unwrap()
            .into_inner();
        let rows: Vec<Vec<f32>> = embedded.images.into_iter().map(|e| e.values).collect();
        let sampled: Vec<&[f32]> = sample_indices(t, 8)
            .into_iter()
            .map(|f| &rows[f][..])
            .collect();
        let want = head
            .score(&sampled, &embedded.texts[0].values)
            .expect("frames");
        let resp = client
            .score_trajectory(ScoreTrajectoryRequest {
                trajectories: vec![Trajectory {
                    frames: picked.into_iter().map(encoded).collect(),
                    instruction: instruction.clone(),
                }],
                head: "order".into(),
                num_frames: None,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(
            (resp.normalized[0] - want).abs() <= 1e-5,
            "{t} frames: served {}, head {want}",
            resp.normalized[0]
        );
        assert!((resp.rewards[0] - head.denormalize(want)).abs() <= 1e-5);
    }
}
