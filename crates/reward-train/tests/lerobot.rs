//! LeRobot datasets into the RoboReward pipeline: the shipped fixtures (written by the real
//! `lerobot` package, `tools/make_lerobot_fixture.py`, in the v3.0 and the v2.1 layout) become
//! manifests, are embedded through a real server on `models/tiny-clip` and train a head; broken
//! copies are refused, naming the file, before any manifest is written. The tests that read video
//! need ffmpeg: they are ignored by a bare `cargo test`, and `make test` runs them where ffmpeg is
//! installed.

mod cli;
#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use cli::{jsonl, ok, reward_head, s};
use common::{TestServer, repo, tiny_clip};
use reward_train::roboreward::video;
use serde_json::Value;

/// Episodes in each fixture.
const EPISODES: usize = 8;
/// Frames in each episode.
const FRAMES: u64 = 10;

fn fixture(layout: &str) -> PathBuf {
    repo()
        .join("crates/reward-train/tests/fixtures/lerobot")
        .join(layout)
}

/// `reward-head manifest --lerobot DIR --out OUT EXTRA...`, which must succeed.
fn manifest(dir: &Path, out: &Path, extra: &[&str]) -> Vec<Value> {
    let mut args = vec!["manifest", "--lerobot", s(dir), "--out", s(out)];
    args.extend(extra);
    let stdout = ok(&args);
    assert!(stdout.contains(&format!("{EPISODES} episodes")), "{stdout}");
    jsonl(out)
}

/// A copy of a fixture to break.
fn copy(layout: &str, into: &Path) -> PathBuf {
    let to = into.join(layout);
    let status = Command::new("cp")
        .args(["-r", s(&fixture(layout)), s(&to)])
        .status()
        .unwrap();
    assert!(status.success());
    to
}

/// Runs `manifest` on `dir`, which must fail naming `file` and saying `reason`, and write nothing.
fn refused(dir: &Path, extra: &[&str], file: &str, reason: &str) {
    let out = dir.parent().unwrap().join("refused.jsonl");
    let mut args = vec!["manifest", "--lerobot", s(dir), "--out", s(&out)];
    args.extend(extra);
    let (success, _, stderr) = reward_head(&args, None);
    assert!(!success, "{args:?} was accepted");
    assert!(
        stderr.contains(file) && stderr.contains(reason),
        "{args:?}: wanted {file:?} and {reason:?} in: {stderr}"
    );
    assert!(
        !out.exists(),
        "a manifest was written for a refused dataset"
    );
}

#[test]
#[ignore = "needs ffmpeg"]
fn a_v3_dataset_becomes_a_manifest_that_embeds_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m/pusht.jsonl");
    let m = manifest(&fixture("v3.0"), &out, &[]);
    assert_eq!(m.len(), EPISODES);
    let mut end = 0.0;
    for (i, line) in m.iter().enumerate() {
        assert_eq!(line["meta"]["episode_index"], i as u64);
        assert_eq!(line["meta"]["camera"], "observation.images.top");
        assert_eq!(line["meta"]["lerobot"], "v3.0");
        assert_eq!(line["meta"]["frames"], FRAMES);
        assert!(!line["instruction"].as_str().unwrap().is_empty());
        let reward = line["reward"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&reward), "{line}");
        // next.success at the last frame: the synthetic benchmark's success, reward >= 0.8.
        assert_eq!(line["success"].as_bool().unwrap(), reward >= 0.8, "{line}");
        // The episodes share one video, one after the other, 10 frames at 10 fps each.
        let video = line["video"].as_str().unwrap();
        assert!(
            video.ends_with("v3.0/videos/observation.images.top/chunk-000/file-000.mp4")
                && !Path::new(video).is_absolute(),
            "{line}"
        );
        let (from, to) = (
            line["video_from"].as_f64().unwrap(),
            line["video_to"].as_f64().unwrap(),
        );
        assert!(
            (from - end).abs() < 1e-3 && (to - from - 1.0).abs() < 1e-3,
            "{line}"
        );
        end = to;
    }
    // The spans' frames are the shared video's frames at the same places, not the file's first.
    let line = &m[3];
    let video_path = out.parent().unwrap().join(line["video"].as_str().unwrap());
    let span = video::Span {
        from: line["video_from"].as_f64().unwrap(),
        to: line["video_to"].as_f64().unwrap(),
    };
    let times = video::frame_times(&video_path, Some(span)).unwrap();
    assert_eq!(times.len(), FRAMES as usize);
    let seeked = video::decode_at(&video_path, &[times[0], times[9]]).unwrap();
    let whole = video::decode_frames(&video_path, &[30, 39]).unwrap();
    assert_eq!(seeked, whole, "seeking to a span gives other frames");
    let other = video::decode_frames(&video_path, &[0]).unwrap();
    assert_ne!(seeked[0], other[0]);

    let server = TestServer::start_with_model(&tiny_clip(), &[]);
    let url = format!("http://{}", server.addr);
    let cache = dir.path().join("cache");
    let stdout = ok(&[
        "embed",
        s(&out),
        "--server",
        &url,
        "--out",
        s(&cache),
        "--frames",
        "all",
    ]);
    assert!(
        stdout.contains(&format!("{} frames", EPISODES as u64 * FRAMES)),
        "every frame of every episode: {stdout}"
    );
    drop(server);
    let head = dir.path().join("head");
    ok(&[
        "train",
        s(&cache),
        "--out",
        s(&head),
        "--epochs",
        "3",
        "--hidden",
        "16",
        "--lr",
        "1e-3",
        "--frames",
        "4",
    ]);
    assert!(head.join("head.safetensors").is_file());
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(head.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["epochs"].as_array().unwrap().len(), 3, "{report}");
}

#[test]
#[ignore = "needs ffmpeg"]
fn v2_1_and_v3_0_give_the_same_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let options = [
        "--camera",
        "observation.images.top",
        "--reward",
        "sum:next.reward",
        "--reward-map",
        "0:10",
    ];
    let v3 = manifest(&fixture("v3.0"), &dir.path().join("v3.jsonl"), &options);
    let v2 = manifest(&fixture("v2.1"), &dir.path().join("v2.jsonl"), &options);
    for (a, b) in v3.iter().zip(&v2) {
        assert_eq!(a["instruction"], b["instruction"]);
        assert_eq!(a["success"], b["success"]);
        let (ra, rb) = (
            a["meta"]["raw_reward"].as_f64().unwrap(),
            b["meta"]["raw_reward"].as_f64().unwrap(),
        );
        assert!((ra - rb).abs() < 1e-5, "{a} {b}");
        assert!(
            (b["reward"].as_f64().unwrap() - rb / 10.0).abs() < 1e-6,
            "{b}"
        );
        assert_eq!(b["meta"]["lerobot"], "v2.1");
        // v2.1: a video per episode, the whole of it.
        let (from, to) = (
            b["video_from"].as_f64().unwrap(),
            b["video_to"].as_f64().unwrap(),
        );
        assert!(from.abs() < 1e-9 && (to - 1.0).abs() < 1e-3, "{b}");
        assert!(b["video"].as_str().unwrap().contains("episode_"), "{b}");
    }
    // v2.1's one-video-per-episode spans embed too.
    let server = TestServer::start_with_model(&tiny_clip(), &[]);
    let url = format!("http://{}", server.addr);
    let cache = dir.path().join("cache");
    let stdout = ok(&[
        "embed",
        s(&dir.path().join("v2.jsonl")),
        "--server",
        &url,
        "--out",
        s(&cache),
        "--frames",
        "4",
    ]);
    assert!(
        stdout.contains(&format!("{} frames", EPISODES * 4)),
        "{stdout}"
    );
    drop(server);
    // Summed over 10 frames the rewards leave [0, 1]: without a map that is refused.
    let broken = copy("v3.0", dir.path());
    refused(
        &broken,
        &["--reward", "sum:next.reward"],
        "data/chunk-000/file-000.parquet",
        "is outside [0, 1] (the rewards run from 0 to",
    );
}

/// Refusals found in the metadata, before any video is read: these need no ffmpeg.
#[test]
fn broken_metadata_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    for layout in ["v3.0", "v2.1"] {
        let d = copy(layout, dir.path());
        refused(
            &d,
            &["--camera", "wrist"],
            "meta/info.json",
            "observation.images.top, observation.images.side",
        );
        refused(
            &d,
            &["--reward", "next.score"],
            "meta/info.json",
            "no feature \"next.score\"",
        );
        let info = d.join("meta/info.json");
        let text = std::fs::read_to_string(&info).unwrap();
        std::fs::write(&info, text.replace(&format!("\"{layout}\""), "\"v1.6\"")).unwrap();
        refused(
            &d,
            &[],
            "meta/info.json",
            "codebase_version \"v1.6\" is not supported",
        );
        std::fs::write(&info, &text).unwrap();
        let (tasks, data, video) = match layout {
            "v3.0" => (
                "meta/tasks.parquet",
                "data/chunk-000/file-000.parquet",
                "videos/observation.images.top/chunk-000/file-000.mp4",
            ),
            _ => (
                "meta/tasks.jsonl",
                "data/chunk-000/episode_000005.parquet",
                "videos/chunk-000/observation.images.top/episode_000005.mp4",
            ),
        };
        for missing in [video, data, tasks] {
            let path = d.join(missing);
            let kept = dir.path().join("kept");
            std::fs::rename(&path, &kept).unwrap();
            refused(&d, &[], missing, "does not exist");
            std::fs::rename(&kept, &path).unwrap();
        }
        std::fs::write(d.join(data), b"not parquet").unwrap();
        refused(&d, &[], data, "not a readable parquet file");
        std::fs::remove_file(&info).unwrap();
        refused(&d, &[], "meta/info.json", "cannot read");
        std::fs::remove_dir_all(&d).unwrap();
    }
}

/// A video shorter than the episodes say: the spans past its end are refused.
#[test]
#[ignore = "needs ffmpeg"]
fn timestamps_outside_the_video_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (layout, video) in [
        (
            "v3.0",
            "videos/observation.images.top/chunk-000/file-000.mp4",
        ),
        (
            "v2.1",
            "videos/chunk-000/observation.images.top/episode_000002.mp4",
        ),
    ] {
        let d = copy(layout, dir.path());
        let path = d.join(video);
        let cut = dir.path().join("cut.mp4");
        let status = Command::new("ffmpeg")
            .args([
                "-v",
                "error",
                "-i",
                s(&path),
                "-frames:v",
                "25",
                "-c",
                "copy",
                s(&cut),
            ])
            .status()
            .unwrap();
        assert!(status.success());
        // v2.1's episode video is 10 frames: 25 keeps it whole, so cut that one to 5.
        if layout == "v2.1" {
            let status = Command::new("ffmpeg")
                .args([
                    "-v",
                    "error",
                    "-y",
                    "-i",
                    s(&path),
                    "-frames:v",
                    "5",
                    "-c",
                    "copy",
                    s(&cut),
                ])
                .status()
                .unwrap();
            assert!(status.success());
        }
        std::fs::rename(&cut, &path).unwrap();
        refused(&d, &[], video, "video frames, but the episode has 10");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
