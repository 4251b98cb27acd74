//! The learned reward inside PPO: `snake-ppo --reward head:NAME` against a real `reward-server`
//! serving `models/snake-clip` and its shipped heads.
//!
//! What the learner gets must be what the server served, mixed as documented: with alpha 0 and
//! beta 1 an episode's logged return is the head's score of the episode, which the test scores
//! again itself from the episode's frames; with other weights and `--head-every` every reward is
//! `alpha r_env + beta r_learned` and an episode's return is the sum of its rewards.

#[path = "cli/mod.rs"]
mod cli;
#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::Command;

use cli::jsonl;
use common::{TestServer, raw, snake_clip};
use reward_server::proto::{ScoreTrajectoryRequest, Trajectory};
use serde_json::Value;

/// The order task's instruction, verbatim from `reward-head synth --tasks order`.
const INSTRUCTION: &str = "turn the snake green";

fn server() -> TestServer {
    TestServer::start_with_model(&snake_clip(), &["--model-heads"])
}

/// Runs `snake-ppo train` against `server` with `args` (2 envs, 30-step rollouts) into `out`;
/// returns success and stderr.
fn train(server: &TestServer, out: &Path, args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_snake-ppo"))
        .args(["train", "--server", &format!("http://{}", server.addr)])
        .args(["--prompt", INSTRUCTION, "--envs", "2", "--rollout", "30"])
        .args(["--quiet", "--out"])
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (o.status.success(), stderr)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// Each logged episode (in `episodes.jsonl` order) and the lines of `rewards.jsonl` given in it.
fn episodes_with_rewards(out: &Path, envs: usize) -> Vec<(Value, Vec<Value>)> {
    let episodes = jsonl(&out.join("episodes.jsonl"));
    let rewards = jsonl(&out.join("rewards.jsonl"));
    episodes
        .into_iter()
        .enumerate()
        .map(|(k, e)| {
            // Episodes end together: global step = vector steps x envs, env = place in the group.
            let end = e["global_step"].as_u64().unwrap() as usize / envs;
            let env = k % envs;
            let lines = rewards
                .iter()
                .filter(|r| {
                    let step = r["step"].as_u64().unwrap() as usize;
                    r["env"].as_u64().unwrap() as usize == env && step > end - 30 && step <= end
                })
                .cloned()
                .collect();
            (e, lines)
        })
        .collect()
}

#[tokio::test]
async fn the_learner_gets_the_heads_served_score_of_each_episode() {
    let server = server();
    let out = tempfile::tempdir().unwrap();
    let (ok, stderr) = train(
        &server,
        out.path(),
        &[
            "--reward",
            "head:order",
            "--env-weight",
            "0",
            "--head-weight",
            "1",
            "--steps",
            "120",
        ],
    );
    assert!(ok, "{stderr}");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["reward"], "head:order");
    assert_eq!(
        summary["n_eval"], 30,
        "rewards land on the episode's last step"
    );
    assert_eq!(summary["server_calls"], 0, "alpha 0: no Similarity calls");
    let calls = &summary["learned"]["calls"];
    // 2 envs x 2 episodes, ended together: 2 calls of 2 trajectories of 31 frames.
    assert_eq!(
        (&calls["calls"], &calls["trajectories"], &calls["frames"]),
        (&Value::from(2), &Value::from(4), &Value::from(124)),
        "{summary}"
    );

    let episodes = episodes_with_rewards(out.path(), 2);
    assert_eq!(episodes.len(), 4);
    for (e, lines) in &episodes {
        assert_eq!(lines.len(), 1, "one learned reward an episode: {lines:?}");
        let r = &lines[0];
        assert_eq!(r["step"].as_u64().unwrap() % 30, 0, "on the last step");
        assert_eq!(f(&r["r_env"]), 0.0);
        assert_eq!(f(&r["reward"]), f(&r["r_learned"]));
        assert!(
            (f(&e["episode_return"]) - f(&r["r_learned"])).abs() < 1e-6,
            "{e} {r}"
        );
        assert!(
            (-0.5..1.5).contains(&f(&r["r_learned"])),
            "the data's 0..1 scale: {r}"
        );
    }

    // Env 0's last episode, scored again here from its frames, is what the learner got.
    let dir = out.path().join("last_trajectory");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    assert_eq!(paths.len(), 31, "the reset frame and one frame a step");
    let frames = paths
        .iter()
        .map(|p| raw(64, 64, image::open(p).unwrap().into_rgb8().into_raw()))
        .collect();
    let mut client = server.client().await;
    let served = client
        .score_trajectory(ScoreTrajectoryRequest {
            trajectories: vec![Trajectory {
                frames,
                instruction: INSTRUCTION.into(),
            }],
            head: "order".into(),
            num_frames: None,
        })
        .await
        .unwrap()
        .into_inner()
        .rewards[0];
    let (last, _) = episodes
        .iter()
        .rev()
        .find(|(_, l)| l[0]["env"] == 0)
        .unwrap();
    assert!(
        (f(&last["episode_return"]) - f64::from(served)).abs() < 1e-6,
        "{last} vs served {served}"
    );
}

#[test]
fn the_weights_and_the_clock_combine_as_documented() {
    let server = server();
    let out = tempfile::tempdir().unwrap();
    let (ok, stderr) = train(
        &server,
        out.path(),
        &[
            "--reward",
            "head:synth",
            "--env-weight",
            "0.5",
            "--head-weight",
            "2",
            "--head-every",
            "10",
            "--steps",
            "60",
        ],
    );
    assert!(ok, "{stderr}");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["n_eval"], 10);
    assert_eq!(summary["server_calls"], 3, "r_env on the head's clock");
    let episodes = episodes_with_rewards(out.path(), 2);
    assert_eq!(episodes.len(), 2);
    for (e, lines) in &episodes {
        let steps: Vec<u64> = lines.iter().map(|r| r["step"].as_u64().unwrap()).collect();
        assert_eq!(
            steps,
            vec![10, 20, 30],
            "every 10 steps, the last on the last step"
        );
        let mut sum = 0.0;
        for r in lines {
            assert_ne!(f(&r["r_env"]), 0.0, "the CLIP reward was computed: {r}");
            let mixed = 0.5 * f(&r["r_env"]) + 2.0 * f(&r["r_learned"]);
            assert!((f(&r["reward"]) - mixed).abs() < 1e-5, "{r}");
            sum += f(&r["reward"]);
        }
        assert!(
            (f(&e["episode_return"]) - sum).abs() < 1e-4,
            "{e} {lines:?}"
        );
    }
}

#[test]
fn a_head_the_server_lacks_and_a_clock_off_the_episode_are_refused() {
    let server = server();
    let out = tempfile::tempdir().unwrap();
    let (ok, stderr) = train(
        &server,
        out.path(),
        &["--reward", "head:nope", "--steps", "60"],
    );
    assert!(!ok);
    assert!(
        stderr.contains("no head named \"nope\"") && stderr.contains("order, order-env, synth"),
        "{stderr}"
    );
    let (ok, stderr) = train(
        &server,
        out.path(),
        &[
            "--reward",
            "head:order",
            "--head-every",
            "7",
            "--steps",
            "60",
        ],
    );
    assert!(!ok);
    assert!(
        stderr.contains("--head-every 7 does not divide"),
        "{stderr}"
    );
}
