//! Runs this crate's `reward-head` binary for the tests, and reads the JSON lines it writes.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

use serde_json::Value;

use crate::common::repo;

/// Runs `reward-head` with `args` from the repository root (with `PATH` replaced when given);
/// returns success, stdout and stderr. A panic fails the test, whatever the exit.
pub fn reward_head(args: &[&str], path_env: Option<&str>) -> (bool, String, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_reward-head"));
    command.args(args).current_dir(repo());
    if let Some(path) = path_env {
        command.env("PATH", path);
    }
    let out = command.output().expect("run reward-head");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        stderr,
    )
}

/// Runs `reward-head` with `args`, which must succeed; returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let (success, stdout, stderr) = reward_head(args, None);
    assert!(success, "reward-head {args:?} failed: {stderr}");
    stdout
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The JSON values of a JSON-lines file (a manifest, predictions).
pub fn jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
