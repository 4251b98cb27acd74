//! The Snake trainer as a client: `snake-ppo` against a real `reward-server` on loopback.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::process::Command;

use common::TestServer;

#[test]
fn snake_ppo_trains_against_the_server_with_batched_calls() {
    let server = TestServer::start(&[]);
    let out = tempfile::tempdir().unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_snake-ppo"))
        .args(["--server", &format!("http://{}", server.addr)])
        .args([
            "--steps",
            "2000",
            "--envs",
            "4",
            "--quiet",
            "--prompt",
            "a red snake",
        ])
        .arg("--out")
        .arg(out.path())
        .status()
        .unwrap();
    assert!(status.success());
    for file in [
        "policy.safetensors",
        "learning_curve.png",
        "final_frame.png",
        "best_frame.png",
        "summary.json",
        "updates.jsonl",
    ] {
        let path = out.path().join(file);
        assert!(
            path.is_file() && std::fs::metadata(&path).unwrap().len() > 0,
            "{file} missing"
        );
    }
    let frame = image::open(out.path().join("final_frame.png")).unwrap();
    assert_eq!((frame.width(), frame.height()), (64, 64));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["prompt"], "a red snake");
    assert!(summary["episodes"].as_u64().unwrap() >= 60, "{summary}");
    // All four envs are due on the same steps, so every call carries four frames.
    assert_eq!(
        summary["frames_per_call"].as_f64().unwrap(),
        4.0,
        "{summary}"
    );
    // One line of CleanRL's diagnostics per update (2,000 steps of 4 envs x 120: 5 updates).
    let updates: Vec<serde_json::Value> = std::fs::read_to_string(out.path().join("updates.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(updates.len(), 5);
    for u in &updates {
        let share = u["clip_fraction"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&share), "{u}");
        assert!(u["explained_variance"].as_f64().unwrap() <= 1.0, "{u}");
    }
    let calls = server.metric("reward_requests_total{rpc=\"Similarity\",status=\"ok\"}");
    assert_eq!(calls, summary["server_calls"].as_f64().unwrap());
    let runs = server.metric("reward_batch_size_count{tower=\"vision\"}");
    let images = server.metric("reward_batch_size_sum{tower=\"vision\"}");
    assert!(
        images > runs,
        "the server never saw more than one image per run ({images} in {runs})"
    );
}

#[test]
fn snake_ppo_fails_clearly_without_a_server() {
    let out = tempfile::tempdir().unwrap();
    let result = Command::new(env!("CARGO_BIN_EXE_snake-ppo"))
        .args([
            "--server",
            "http://127.0.0.1:9",
            "--steps",
            "100",
            "--quiet",
        ])
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert!(!result.status.success());
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(
        err.contains("cannot reach the reward server at http://127.0.0.1:9"),
        "{err}"
    );
}

#[test]
fn a_misspelt_colour_or_a_removed_flag_is_refused_by_name() {
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_snake-ppo"))
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = run(&[
        "eval",
        "--policy",
        "p.safetensors",
        "--prompt",
        "a red snake",
        "--color-check",
        "purpel",
    ]);
    assert!(
        err.contains("unknown colour \"purpel\"") && err.contains("purple") && err.contains("none"),
        "{err}"
    );
    // The Snake has no reward of its own, so there is nothing to weigh.
    let err = run(&["--env-reward-weight", "0.5"]);
    assert!(err.contains("--env-reward-weight"), "{err}");
}
