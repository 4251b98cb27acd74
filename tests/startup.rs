//! Start-up failures: one clear line on stderr, a non-zero exit, never a panic.

mod common;

use std::process::Command;

use common::{copy_tiny_clip, last_line, repo, tiny_clip};

fn run(args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let (ok, _, stderr) = common::run_to_exit(args, env);
    (ok, stderr)
}

#[test]
fn a_missing_model_directory_is_named_with_where_it_was_looked_for() {
    let (ok, err) = run(&["--model", "models/no-such-model"], &[]);
    assert!(!ok);
    let line = last_line(&err);
    assert!(line.contains("models/no-such-model"), "{err}");
    assert!(line.contains("relative to the working directory"), "{err}");
}

#[tokio::test]
async fn without_model_the_shipped_snake_clip_and_its_head_serve_from_any_folder() {
    // Started from a folder that is not the repository's: the default is found next to the
    // executable, with its head.
    let elsewhere = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_reward-server"))
        .args(["--listen", "127.0.0.1:0", "--no-metrics", "--threads", "1"])
        .current_dir(elsewhere.path())
        .env_remove("REWARD_MODEL")
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stdout.take().unwrap()));
    let addr = lines
        .find_map(|l| {
            l.ok()?
                .strip_prefix("reward-server listening on ")
                .map(String::from)
        })
        .expect("the server listens");
    let mut client = reward_server::proto::reward_service_client::RewardServiceClient::connect(
        format!("http://{addr}"),
    )
    .await
    .unwrap();
    let info = client
        .info(reward_server::proto::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        info.model_path.ends_with("models/snake-clip"),
        "{}",
        info.model_path
    );
    assert!(!info.random_weights);
    let heads: Vec<_> = info.heads.iter().map(|h| h.name.as_str()).collect();
    assert_eq!(heads, ["synth"]);
}

#[tokio::test]
async fn a_random_weight_model_says_so_at_start_and_in_info() {
    let server = common::TestServer::start(&[]);
    let mut client = server.client().await;
    let info = client
        .info(reward_server::proto::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(
        info.random_weights,
        "tiny-clip's config.json says random_weights"
    );
    assert!(
        server.stderr().iter().any(|l| l.contains("random weights")),
        "no warning at start"
    );
}

#[test]
fn a_missing_or_malformed_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    copy_tiny_clip(dir.path());
    let model = dir.path().to_str().unwrap();

    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    let (ok, err) = run(&["--model", model], &[]);
    assert!(!ok);
    assert!(
        last_line(&err).contains("tokenizer.json is missing"),
        "{err}"
    );
    std::fs::copy(
        tiny_clip().join("tokenizer.json"),
        dir.path().join("tokenizer.json"),
    )
    .unwrap();

    std::fs::write(dir.path().join("preprocessor_config.json"), "{ not json").unwrap();
    let (ok, err) = run(&["--model", model], &[]);
    assert!(!ok);
    assert!(
        last_line(&err).contains("preprocessor_config.json is malformed"),
        "{err}"
    );
    std::fs::copy(
        tiny_clip().join("preprocessor_config.json"),
        dir.path().join("preprocessor_config.json"),
    )
    .unwrap();

    std::fs::write(dir.path().join("onnx/text_model.onnx"), b"garbage").unwrap();
    let (ok, err) = run(&["--model", model], &[]);
    assert!(!ok);
    assert!(
        last_line(&err).contains("onnx/text_model.onnx is malformed"),
        "{err}"
    );

    let (ok, err) = run(&["--model", model, "--quantized"], &[]);
    assert!(!ok);
    assert!(
        last_line(&err).contains("vision_model_quantized.onnx is missing"),
        "{err}"
    );
}

#[test]
fn a_missing_onnx_runtime_says_how_to_install_it() {
    let model = tiny_clip();
    let (ok, err) = run(
        &[
            "--model",
            model.to_str().unwrap(),
            "--ort-lib",
            "/nonexistent/libonnxruntime.so",
        ],
        &[],
    );
    assert!(!ok);
    let line = last_line(&err);
    assert!(
        line.contains("/nonexistent/libonnxruntime.so") && line.contains("pip install onnxruntime"),
        "{err}"
    );
}

#[test]
fn an_address_in_use_is_reported() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let model = tiny_clip();
    let out = Command::new(env!("CARGO_BIN_EXE_reward-server"))
        .args([
            "--model",
            model.to_str().unwrap(),
            "--listen",
            &addr,
            "--no-metrics",
        ])
        .current_dir(repo())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        last_line(&err).contains(&format!("cannot listen on {addr}")),
        "{err}"
    );
}

#[test]
fn a_device_the_library_lacks_stops_start_up_naming_what_to_install() {
    for (device, provider, wheel) in [
        ("cuda", "CUDAExecutionProvider", "onnxruntime-gpu"),
        ("tensorrt:1", "TensorrtExecutionProvider", "onnxruntime-gpu"),
        (
            "openvino:GPU",
            "OpenVINOExecutionProvider",
            "onnxruntime-openvino",
        ),
    ] {
        let (ok, err) = run(&["--model", "models/tiny-clip", "--device", device], &[]);
        assert!(!ok, "{device} started on the CPU-only library");
        let line = last_line(&err);
        assert!(
            line.contains(provider) && line.contains(wheel),
            "{device}: {err}"
        );
    }
    let (ok, err) = run(&["--model", "models/tiny-clip", "--device", "tpu"], &[]);
    assert!(!ok);
    assert!(err.contains("cuda[:ID]"), "{err}");
}

#[tokio::test]
async fn a_listed_fallback_is_used_and_reported() {
    let server = common::TestServer::start(&["--device", "cuda,cpu"]);
    let mut client = server.client().await;
    let info = client
        .info(reward_server::proto::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.device, "cpu");
    // The CPU default batch, not the GPU one.
    assert_eq!(info.vision.unwrap().max_batch, 32);
    assert_eq!(server.metric("reward_device_info{provider=\"cpu\"}"), 1.0);
    assert!(
        server
            .stderr()
            .iter()
            .any(|l| l.contains("trying the next one of --device")),
        "the fallback was silent"
    );
}

#[test]
fn counts_of_zero_are_refused_with_the_flags_name_not_raised_silently() {
    for flag in [
        "--max-batch",
        "--queue-size",
        "--threads",
        "--decode-threads",
    ] {
        let (ok, err) = run(&["--model", "models/tiny-clip", flag, "0"], &[]);
        assert!(!ok, "{flag} 0 was accepted");
        assert!(
            err.contains(flag) && err.contains("at least 1"),
            "{flag}: {err}"
        );
    }
}

#[tokio::test]
async fn json_logs_parse_and_build_info_names_version_and_model() {
    let server = common::TestServer::start(&["--log-format", "json"]);
    let _ = server.client().await;
    let lines = server.stderr();
    let parsed: Vec<serde_json::Value> = lines
        .iter()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert!(
        parsed
            .iter()
            .any(|v| v["fields"]["message"] == "execution provider"),
        "{lines:?}"
    );
    let metrics = server.metrics();
    let build = metrics
        .lines()
        .find(|l| l.starts_with("reward_build_info{"))
        .expect("reward_build_info is exported");
    assert!(
        build.contains(&format!("version=\"{}\"", env!("CARGO_PKG_VERSION"))),
        "{build}"
    );
    assert!(build.contains("model_fingerprint=\""), "{build}");
    // The standard process series, from the metrics-process crate's snapshot.
    assert!(
        server.metric("process_resident_memory_bytes") > 1e6,
        "{metrics}"
    );
    assert!(server.metric("process_open_fds") >= 3.0, "{metrics}");
}
