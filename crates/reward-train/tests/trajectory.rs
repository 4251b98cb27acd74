//! The RoboReward pipeline end to end against real servers on `models/snake-clip`: a small
//! synthetic benchmark is embedded through `Embed`, a head is trained, and the served
//! `ScoreTrajectory` must give exactly the trainer's own predictions; changed head files are
//! swapped in, and bad manifests and requests are named (a head for another model is refused at
//! start: the server crate's `tests/startup.rs`). Videos need ffmpeg: that test is ignored by a
//! bare `cargo test`, and `make test` runs it where ffmpeg is installed.

mod cli;
#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use cli::{jsonl, ok, reward_head, s};
use common::{TestServer, encoded, repo, snake_clip};
use reward_server::proto::{
    InfoRequest, ScoreTrajectoryRequest, ScoreTrajectoryResponse, Trajectory,
};
use serde_json::Value;

/// The trajectory of a manifest line as a request message (every frame, PNG bytes).
fn trajectory(root: &Path, line: &Value) -> Trajectory {
    Trajectory {
        frames: line["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| encoded(std::fs::read(root.join(f.as_str().unwrap())).unwrap()))
            .collect(),
        instruction: line["instruction"].as_str().unwrap().to_string(),
    }
}

fn train(cache: &Path, out: &Path, seed: &str) {
    ok(&[
        "train",
        s(cache),
        "--out",
        s(out),
        "--epochs",
        "3",
        "--lr",
        "1e-3",
        "--hidden",
        "64",
        "--seed",
        seed,
    ]);
}

/// `reward-head eval --split all` predictions, by manifest line.
fn predictions(cache: &Path, head: &Path, out: &Path) -> Vec<Value> {
    ok(&[
        "eval",
        s(cache),
        "--head",
        s(head),
        "--split",
        "all",
        "--predictions",
        s(out),
    ]);
    jsonl(out)
}

#[tokio::test]
async fn served_trajectory_rewards_equal_the_trainers_and_heads_reload() {
    let dir = tempfile::tempdir().unwrap();
    let synth = dir.path().join("synth");
    ok(&["synth", "--out", s(&synth), "--count", "120", "--seed", "3"]);
    let manifest = synth.join("manifest.jsonl");
    let lines = jsonl(&manifest);
    assert_eq!(lines.len(), 120);

    let embedder = TestServer::start_with_model(&snake_clip(), &[]);
    let cache = dir.path().join("cache");
    let url = format!("http://{}", embedder.addr);
    let out = ok(&["embed", s(&manifest), "--server", &url, "--out", s(&cache)]);
    assert!(
        out.contains("960 frames"),
        "8 frames of 120 trajectories: {out}"
    );
    // A second run finds every chunk done and embeds nothing.
    let again = ok(&["embed", s(&manifest), "--server", &url, "--out", s(&cache)]);
    assert!(again.contains(": 0 frames"), "{again}");
    drop(embedder);

    let head_a = dir.path().join("a");
    train(&cache, &head_a, "1");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(head_a.join("report.json")).unwrap())
            .unwrap();
    let epochs = report["epochs"].as_array().unwrap();
    assert_eq!(epochs.len(), 3);
    let loss = |e: &Value, k: &str| e[k].as_f64().unwrap();
    assert!(
        loss(&epochs[2], "train") < loss(&epochs[0], "train"),
        "training loss does not fall: {epochs:?}"
    );
    assert!(
        loss(&epochs[2], "eval") < loss(&epochs[0], "eval"),
        "{epochs:?}"
    );
    assert!(head_a.join("loss_curve.png").is_file());
    // The study's settings on 96 training trajectories leave the head at its random start:
    // `train` says so at the end, loudly, and so does the report.
    let study = dir.path().join("study");
    let (success, stdout, stderr) =
        reward_head(&["train", s(&cache), "--out", s(&study), "--study"], None);
    assert!(success, "{stderr}");
    assert!(stdout.contains("(study settings)"), "{stdout}");
    assert!(
        stderr.contains("WARNING: the trained head is WORSE than zero-shot CLIP"),
        "{stderr}"
    );
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(study.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["beats_zero_shot"], false, "{report}");
    assert_eq!(report["config"]["lr"], 5e-5);
    assert!(report["warnings"][0].as_str().unwrap().contains("--study"));
    let head_b = dir.path().join("b");
    train(&cache, &head_b, "2");
    let pred_a = predictions(
        &cache,
        &head_a.join("head.safetensors"),
        &dir.path().join("pa"),
    );
    let pred_b = predictions(
        &cache,
        &head_b.join("head.safetensors"),
        &dir.path().join("pb"),
    );

    // Serve a copy of head a, under the name "synth".
    let served = dir.path().join("served.safetensors");
    std::fs::copy(head_a.join("head.safetensors"), &served).unwrap();
    let spec = format!("synth={}", s(&served));
    let server = TestServer::start_with_model(
        &snake_clip(),
        &["--head", &spec, "--head-reload-interval", "100ms"],
    );
    let mut client = server.client().await;
    let picked = [0usize, 7, 42, 119];
    let request = || ScoreTrajectoryRequest {
        trajectories: picked
            .iter()
            .map(|&i| trajectory(&synth, &lines[i]))
            .collect(),
        head: "synth".into(),
        num_frames: None,
    };
    let check = |resp: ScoreTrajectoryResponse, preds: &[Value]| {
        let (rewards, normalized) = (resp.rewards, resp.normalized);
        for (k, &i) in picked.iter().enumerate() {
            let p = &preds[i];
            assert_eq!(p["line"].as_u64().unwrap() as usize, i + 1);
            let want = p["predicted"].as_f64().unwrap() as f32;
            let want_n = p["normalized"].as_f64().unwrap() as f32;
            assert!(
                (rewards[k] - want).abs() <= 1e-5 && (normalized[k] - want_n).abs() <= 1e-5,
                "trajectory {i}: served {} / {}, trainer {want} / {want_n}",
                rewards[k],
                normalized[k]
            );
        }
    };
    let vision = |m: &str| server.metric(&format!("reward_batch_size_{m}{{tower=\"vision\"}}"));
    let (runs, items) = (vision("count"), vision("sum"));
    check(
        client
            .score_trajectory(request())
            .await
            .unwrap()
            .into_inner(),
        &pred_a,
    );
    // The 4 x 8 sampled frames went to the vision batcher together, not one run each.
    let (runs, items) = (vision("count") - runs, vision("sum") - items);
    assert_eq!(items, 32.0);
    assert!(runs <= 4.0, "32 frames took {runs} ONNX runs");
    // The empty head name picks the only head.
    let mut anon = request();
    anon.head.clear();
    check(
        client.score_trajectory(anon).await.unwrap().into_inner(),
        &pred_a,
    );

    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.heads.len(), 1);
    let h = &info.heads[0];
    assert_eq!((h.name.as_str(), h.num_frames, h.hidden), ("synth", 8, 64));
    assert_eq!(h.clip_fingerprint, info.model_fingerprint);
    let sha_a = h.sha256.clone();

    // Replace the file atomically with head b: the server swaps it in.
    let tmp = dir.path().join("incoming.safetensors");
    std::fs::copy(head_b.join("head.safetensors"), &tmp).unwrap();
    std::fs::rename(&tmp, &served).unwrap();
    server
        .wait_for_metric(
            "reward_head_reloads_total{head=\"synth\",result=\"ok\"}",
            |n| n >= 1.0,
            Duration::from_secs(20),
        )
        .await;
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    assert_ne!(info.heads[0].sha256, sha_a, "the changed head is served");
    check(
        client
            .score_trajectory(request())
            .await
            .unwrap()
            .into_inner(),
        &pred_b,
    );

    // A broken file keeps the head that works, once the server has tried it, and is logged.
    std::fs::write(&served, b"not a head").unwrap();
    server
        .wait_for_metric(
            "reward_head_reloads_total{head=\"synth\",result=\"error\"}",
            |n| n >= 1.0,
            Duration::from_secs(20),
        )
        .await;
    check(
        client
            .score_trajectory(request())
            .await
            .unwrap()
            .into_inner(),
        &pred_b,
    );
    server
        .wait_for_log("cannot be used; keeping the old", Duration::from_secs(10))
        .await;

    // Bad requests are named and the server stays up.
    let edited = |edit: &dyn Fn(&mut ScoreTrajectoryRequest)| {
        let mut r = request();
        edit(&mut r);
        r
    };
    use tonic::Code::{InvalidArgument, NotFound};
    let bad = [
        (
            edited(&|r| r.head = "nope".into()),
            NotFound,
            "no head named \"nope\"; loaded reward heads: synth",
        ),
        (
            ScoreTrajectoryRequest::default(),
            InvalidArgument,
            "trajectories is empty",
        ),
        (
            edited(&|r| r.trajectories[1].frames.clear()),
            InvalidArgument,
            "trajectories[1].frames is empty",
        ),
        (
            edited(&|r| r.trajectories[0].frames[29] = encoded(b"not an image".to_vec())),
            InvalidArgument,
            "trajectories[0].frames[29]",
        ),
        (
            edited(&|r| r.trajectories[2].instruction.clear()),
            InvalidArgument,
            "trajectories[2].instruction is empty",
        ),
        (
            edited(&|r| r.num_frames = Some(1 << 30)),
            InvalidArgument,
            "num_frames is 1073741824, more than the limit",
        ),
    ];
    for (req, want, needle) in bad {
        let e = client.score_trajectory(req).await.unwrap_err();
        assert_eq!(e.code(), want, "{}", e.message());
        assert!(e.message().contains(needle), "{needle}: {}", e.message());
    }
    let resp = client
        .score_trajectory(request())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.rewards.len(), picked.len());

    // Another N than the head's own is honoured (the first and last frames only, here).
    let mut two = request();
    two.num_frames = Some(2);
    let r2 = client.score_trajectory(two).await.unwrap().into_inner();
    assert_ne!(r2.rewards, resp.rewards);

    // 0 is every frame: for one trajectory of T frames that is N = T (index i samples frame i),
    // and not the head's own 8.
    let one = |n: Option<u32>| {
        let mut r = request();
        r.trajectories.truncate(1);
        r.num_frames = n;
        r
    };
    let frames = one(None).trajectories[0].frames.len() as u32;
    assert!(
        frames > 8,
        "the test needs a trajectory longer than the head's N"
    );
    let score = |r| {
        let mut client = client.clone();
        async move {
            client
                .score_trajectory(r)
                .await
                .unwrap()
                .into_inner()
                .rewards
        }
    };
    let all = score(one(Some(0))).await;
    assert_eq!(all, score(one(Some(frames))).await);
    assert_ne!(all, score(one(None)).await);
}

#[tokio::test]
async fn the_shipped_head_serves_out_of_the_box_and_a_server_without_heads_says_so() {
    let head = repo().join("models/snake-clip/heads/synth/head.safetensors");
    let spec = format!("synth={}", s(&head));
    let server = TestServer::start_with_model(
        &snake_clip(),
        &["--head", &spec, "--max-images-per-request", "512"],
    );
    let mut client = server.client().await;
    let dir = tempfile::tempdir().unwrap();
    ok(&[
        "synth",
        "--out",
        s(dir.path()),
        "--count",
        "60",
        "--seed",
        "11",
    ]);
    let lines = jsonl(&dir.path().join("manifest.jsonl"));
    let resp = client
        .score_trajectory(ScoreTrajectoryRequest {
            trajectories: lines.iter().map(|l| trajectory(dir.path(), l)).collect(),
            head: "synth".into(),
            num_frames: None,
        })
        .await
        .unwrap()
        .into_inner();
    let truth: Vec<f32> = lines
        .iter()
        .map(|l| l["reward"].as_f64().unwrap() as f32)
        .collect();
    let r = reward_train::roboreward::stats::pearson(&resp.rewards, &truth).unwrap();
    assert!(
        r > 0.6,
        "the shipped head's rewards correlate with the truth: r = {r}"
    );

    let bare = TestServer::start_with_model(&snake_clip(), &[]);
    let mut client = bare.client().await;
    let e = client
        .score_trajectory(ScoreTrajectoryRequest {
            trajectories: vec![trajectory(dir.path(), &lines[0])],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert!(e.message().contains("--head NAME=PATH"), "{}", e.message());
}

#[test]
fn a_malformed_manifest_line_is_named_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    image::RgbImage::new(2, 2)
        .save(dir.path().join("f.png"))
        .unwrap();
    let manifest = dir.path().join("m.jsonl");
    std::fs::write(
        &manifest,
        "{\"instruction\": \"turn red\", \"reward\": 1, \"frames\": [\"f.png\"]}\n\
         {\"instruction\": \"turn blue\", \"frames\": [\"f.png\"]}\n",
    )
    .unwrap();
    let cache = dir.path().join("cache");
    // No server is needed: the manifest is checked before anything else.
    let (success, _, stderr) = reward_head(
        &[
            "embed",
            s(&manifest),
            "--server",
            "http://127.0.0.1:9",
            "--out",
            s(&cache),
        ],
        None,
    );
    assert!(!success);
    assert!(
        stderr.contains("m.jsonl:2: \"reward\" is missing"),
        "{stderr}"
    );
    assert!(!cache.exists(), "nothing is written for a bad manifest");
}

#[test]
fn synth_order_tasks_start_at_the_environments_reset_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("reset");
    let args = [
        "synth", "--tasks", "order", "--start", "reset", "--count", "8",
    ];
    let printed = ok(&[&args[..], &["--seed", "1", "--out", s(&out)]].concat());
    assert!(printed.contains("wrote 8 trajectories"), "{printed}");
    let lines = jsonl(&out.join("manifest.jsonl"));
    let policies: Vec<&str> = lines
        .iter()
        .map(|l| l["meta"]["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        policies,
        ["forward", "reversed", "distractor", "distractor-reversed"].repeat(2)
    );
    // Only the goal's own clip, played forward, succeeds.
    let successes: Vec<bool> = lines
        .iter()
        .map(|l| l["success"].as_bool().unwrap())
        .collect();
    assert_eq!(successes, [true, false, false, false].repeat(2));
    // The standard tasks start from the reset already: --start is refused for them.
    let (success, _, stderr) = reward_head(
        &[
            "synth",
            "--start",
            "reset",
            "--count",
            "2",
            "--out",
            s(&out),
        ],
        None,
    );
    assert!(!success);
    assert!(
        stderr.contains("--start applies to --tasks order"),
        "{stderr}"
    );
}

#[test]
fn synth_writes_the_order_tasks_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("swing");
    let args = ["synth", "--tasks", "order", "--order-tasks", "swing"];
    ok(&[
        &args[..],
        &["--count", "6", "--seed", "1", "--out", s(&out)],
    ]
    .concat());
    let lines = jsonl(&out.join("manifest.jsonl"));
    assert_eq!(lines.len(), 6);
    for l in &lines {
        assert_eq!(l["meta"]["task"], "order-swing", "{l}");
        let instruction = l["instruction"].as_str().unwrap();
        assert!(instruction.contains("the tail to the"), "{instruction}");
    }
    // The standard tasks have no kinds to pick: --order-tasks is refused for them.
    let (success, _, stderr) = reward_head(
        &[
            "synth",
            "--order-tasks",
            "color",
            "--count",
            "2",
            "--out",
            s(&out),
        ],
        None,
    );
    assert!(!success);
    assert!(
        stderr.contains("--order-tasks applies to --tasks order"),
        "{stderr}"
    );
}

/// Whether the ffmpeg tools are installed (CI installs them; see `.ci/run`).
fn have_ffmpeg() -> bool {
    ["ffmpeg", "ffprobe"].iter().all(|t| {
        Command::new(t)
            .arg("-version")
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

#[test]
fn without_ffmpeg_a_video_manifest_gets_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let synth = dir.path().join("synth");
    ok(&["synth", "--out", s(&synth), "--count", "3", "--seed", "5"]);

    // Without ffmpeg on PATH, a video manifest gets a clear error.
    let video_manifest = synth.join("video.jsonl");
    std::fs::write(synth.join("0.mkv"), b"placeholder").unwrap();
    std::fs::write(
        &video_manifest,
        "{\"instruction\": \"turn red\", \"reward\": 1, \"video\": \"0.mkv\"}\n",
    )
    .unwrap();
    let server = TestServer::start_with_model(&snake_clip(), &[]);
    let url = format!("http://{}", server.addr);
    let empty_path = dir.path().join("empty-path");
    std::fs::create_dir_all(&empty_path).unwrap();
    let (success, _, stderr) = reward_head(
        &[
            "embed",
            s(&video_manifest),
            "--server",
            &url,
            "--out",
            s(&dir.path().join("c0")),
        ],
        Some(s(&empty_path)),
    );
    assert!(!success);
    assert!(
        stderr.contains("line 1") && stderr.contains("`ffprobe` command-line tool"),
        "{stderr}"
    );
}

#[test]
#[ignore = "needs ffmpeg and ffprobe (apt-get install ffmpeg); make test runs it where they are installed"]
fn videos_are_sampled_with_ffmpeg_like_their_frames() {
    assert!(
        have_ffmpeg(),
        "ffmpeg and ffprobe are not installed (apt-get install ffmpeg)"
    );
    let dir = tempfile::tempdir().unwrap();
    let synth = dir.path().join("synth");
    ok(&["synth", "--out", s(&synth), "--count", "3", "--seed", "5"]);
    let lines = jsonl(&synth.join("manifest.jsonl"));
    let video_manifest = synth.join("video.jsonl");
    let server = TestServer::start_with_model(&snake_clip(), &[]);
    let url = format!("http://{}", server.addr);
    // Lossless videos of the same frames embed exactly as the frames do.
    let mut video_lines = String::new();
    for (i, line) in lines.iter().enumerate() {
        let video = format!("{i}.mkv");
        let status = Command::new("ffmpeg")
            .args(["-v", "error", "-y", "-framerate", "10", "-i"])
            .arg(synth.join(format!("frames/{i:05}/%02d.png")))
            .args(["-c:v", "ffv1", "-pix_fmt", "bgr0"])
            .arg(synth.join(&video))
            .status()
            .unwrap();
        assert!(status.success());
        let mut v = line.clone();
        v.as_object_mut().unwrap().remove("frames");
        v["video"] = Value::String(video);
        video_lines.push_str(&format!("{v}\n"));
    }
    std::fs::write(&video_manifest, video_lines).unwrap();
    let (from_frames, from_video) = (dir.path().join("c1"), dir.path().join("c2"));
    let manifest = synth.join("manifest.jsonl");
    ok(&[
        "embed",
        s(&manifest),
        "--server",
        &url,
        "--out",
        s(&from_frames),
    ]);
    ok(&[
        "embed",
        s(&video_manifest),
        "--server",
        &url,
        "--out",
        s(&from_video),
    ]);
    let a = reward_train::roboreward::cache::Cache::open(&from_frames).unwrap();
    let b = reward_train::roboreward::cache::Cache::open(&from_video).unwrap();
    for (x, y) in a.trajectories.iter().zip(&b.trajectories) {
        assert_eq!(x.record.total_frames, 30);
        assert_eq!(x.record.frame_indices, y.record.frame_indices);
        for (fx, fy) in x.frames.iter().zip(&y.frames) {
            assert!(
                common::max_diff(fx, fy) < 1e-5,
                "video frames differ from image frames"
            );
        }
    }
}
