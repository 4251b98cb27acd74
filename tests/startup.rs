//! Start-up of the real binary. A refusal (a missing or malformed model file or config, a device
//! the library or machine lacks, bad flags, a prompt or head made for another CLIP, unusable TLS
//! files) is one clear line on stderr naming what is at fault, and a non-zero exit, never a
//! panic; a flag that does not apply is a warning. And what a start says: the default model
//! found from any folder, random weights, a listed device fallback, JSON logs and build info.

#[path = "common/certs.rs"]
mod certs;
mod common;
#[path = "common/tls_files.rs"]
mod tls_files;

use std::process::Command;

use certs::{Ca, write_atomically};
use common::{
    TestServer, copy_tiny_clip, goal_vector as vector, last_line, repo, run_to_exit, server_binary,
    snake_clip, tiny_clip, write_prompt,
};
use tls_files::Files;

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
    let heads: Vec<_> = info
        .heads
        .iter()
        .map(|h| (h.name.as_str(), h.pooling.as_str()))
        .collect();
    assert_eq!(
        heads,
        [
            ("order", "attention"),
            ("order-env", "attention"),
            ("synth", "mean")
        ]
    );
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

#[tokio::test]
async fn auto_on_the_plain_library_serves_on_the_cpu_provider_and_says_why() {
    let lib = reward_server::runtime::in_virtualenv(&repo().join(".venv"))
        .expect("the plain onnxruntime wheel in .venv (make venv)");
    let server = TestServer::start(&["--device", "auto", "--ort-lib", lib.to_str().unwrap()]);
    let mut client = server.client().await;
    let info = client
        .info(reward_server::proto::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.device, "cpu");
    assert_eq!(
        info.device_reason,
        "auto: the ONNX Runtime library has only the CPU provider: cpu"
    );
    assert_eq!(info.fidelity, 1.0);
    assert_eq!(server.metric("reward_fidelity{tower=\"vision\"}"), 1.0);
}

#[test]
fn a_min_fidelity_outside_zero_to_one_is_refused_naming_the_flag() {
    for bad in ["1.5", "-0.1", "high"] {
        let (ok, err) = run(&[&format!("--min-fidelity={bad}")], &[]);
        assert!(!ok, "{bad} was accepted");
        assert!(err.contains("--min-fidelity"), "{err}");
    }
}

#[tokio::test]
async fn the_mmap_threshold_is_refused_over_glibcs_ceiling_and_served_up_to_it() {
    for bad in ["33554433", "1MiB", "-1"] {
        let (ok, err) = run(&[&format!("--malloc-mmap-threshold={bad}")], &[]);
        assert!(!ok, "{bad} was accepted");
        assert!(err.contains("--malloc-mmap-threshold"), "{err}");
    }
    let (_, over) = run(&["--malloc-mmap-threshold", "33554433"], &[]);
    assert!(over.contains("32 MiB"), "{over}");
    // The ceiling itself and 0 (glibc's own threshold) serve.
    for good in ["33554432", "0"] {
        let server = TestServer::start(&["--malloc-mmap-threshold", good]);
        let mut client = server.client().await;
        let info = client.info(reward_server::proto::InfoRequest {}).await;
        assert!(info.is_ok(), "--malloc-mmap-threshold {good}: {info:?}");
    }
}

#[test]
fn counts_of_zero_are_refused_with_the_flags_name_not_raised_silently() {
    for flag in [
        "--max-batch",
        "--queue-size",
        "--threads",
        "--decode-threads",
        "--blocking-threads",
    ] {
        let (ok, err) = run(&["--model", "models/tiny-clip", flag, "0"], &[]);
        assert!(!ok, "{flag} 0 was accepted");
        assert!(
            err.contains(flag) && err.contains("at least 1"),
            "{flag}: {err}"
        );
    }
}

#[test]
fn a_blocking_pool_smaller_than_the_decode_threads_is_refused_naming_both() {
    let (ok, err) = run(
        &[
            "--model",
            "models/tiny-clip",
            "--decode-threads",
            "4",
            "--blocking-threads",
            "3",
        ],
        &[],
    );
    assert!(!ok, "3 blocking threads for 4 decode threads was accepted");
    assert!(
        err.contains("--blocking-threads 3") && err.contains("--decode-threads 4"),
        "{err}"
    );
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

fn start_with_config(edit: impl Fn(&std::path::Path)) -> (bool, String) {
    let dir = tempfile::tempdir().unwrap();
    copy_tiny_clip(dir.path());
    edit(dir.path());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_reward-server"))
        .args(["--listen", "127.0.0.1:0", "--no-metrics", "--model"])
        .arg(dir.path())
        .current_dir(repo())
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

fn set_json(dir: &std::path::Path, file: &str, edit: impl Fn(&mut serde_json::Value)) {
    let path = dir.join(file);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(path, json.to_string()).unwrap();
}

/// Malformed model configs used to start and fail later, or silently serve wrong tensors.
#[test]
fn malformed_model_configs_refuse_to_start() {
    const PRE: &str = "preprocessor_config.json";
    type Edit = Box<dyn Fn(&std::path::Path)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "size 2^32 + 64",
            Box::new(|d| set_json(d, PRE, |j| j["size"] = serde_json::json!(4_294_967_360u64))),
            "size",
        ),
        (
            "rescale_factor \"x\"",
            Box::new(|d| set_json(d, PRE, |j| j["rescale_factor"] = serde_json::json!("x"))),
            "rescale_factor",
        ),
        (
            "rescale_factor 0",
            Box::new(|d| set_json(d, PRE, |j| j["rescale_factor"] = serde_json::json!(0))),
            "rescale_factor",
        ),
        (
            "an array",
            Box::new(|d| std::fs::write(d.join(PRE), "[224]").unwrap()),
            "not a JSON object",
        ),
        (
            "max_position_embeddings 200",
            Box::new(|d| {
                set_json(d, "config.json", |j| {
                    j["text_config"]["max_position_embeddings"] = serde_json::json!(200)
                })
            }),
            "max_position_embeddings",
        ),
    ];
    for (name, edit, field) in cases {
        let (ok, stderr) = start_with_config(edit);
        assert!(!ok, "{name}: started");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        let last = stderr.lines().last().unwrap_or_default();
        assert!(
            last.contains(field) && (last.contains(".json")),
            "{name}: {last:?} (stderr {stderr:?})"
        );
    }
}

#[test]
fn a_missing_twin_stops_start_up_naming_the_file_and_the_command_that_makes_it() {
    let dir = tempfile::tempdir().unwrap();
    copy_tiny_clip(dir.path()); // the fp32 graphs only
    let model = dir.path().to_str().unwrap();
    for (args, env, file, command) in [
        (
            vec!["--model", model, "--precision", "fp16"],
            vec![],
            "onnx/vision_model_fp16.onnx",
            format!("tools/export_clip.py --fp16-only {model}"),
        ),
        (
            vec!["--model", model],
            vec![("REWARD_PRECISION", "fp16")],
            "onnx/vision_model_fp16.onnx",
            format!("tools/export_clip.py --fp16-only {model}"),
        ),
        (
            vec!["--model", model, "--precision", "int8"],
            vec![],
            "onnx/vision_model_quantized.onnx",
            "--quantize".to_string(),
        ),
    ] {
        let (ok, _, err) = run_to_exit(&args, &env);
        assert!(!ok, "{args:?} {env:?} started");
        let line = last_line(&err);
        assert!(
            line.contains(file) && line.contains("is missing") && line.contains(&command),
            "{args:?} {env:?}: {err}"
        );
    }
    // With only the text twin missing, that is the file named.
    std::fs::copy(
        common::tiny_clip().join("onnx/vision_model_fp16.onnx"),
        dir.path().join("onnx/vision_model_fp16.onnx"),
    )
    .unwrap();
    let (ok, _, err) = run_to_exit(&["--model", model, "--precision", "fp16"], &[]);
    assert!(!ok);
    assert!(
        last_line(&err).contains("onnx/text_model_fp16.onnx is missing"),
        "{err}"
    );
}

#[test]
fn quantized_with_another_precision_is_refused_naming_both_flags() {
    let tiny = common::tiny_clip();
    let model = tiny.to_str().unwrap();
    for (args, env) in [
        (
            vec!["--model", model, "--quantized", "--precision", "fp16"],
            vec![],
        ),
        (
            vec!["--model", model, "--precision", "fp32"],
            vec![("REWARD_QUANTIZED", "true")],
        ),
    ] {
        let (ok, code, err) = run_to_exit(&args, &env);
        assert!(!ok && code == Some(2), "{args:?} {env:?}: {code:?} {err}");
        assert!(
            err.contains("--quantized") && err.contains("--precision"),
            "{args:?}: {err}"
        );
    }
    let (ok, code, err) = run_to_exit(&["--model", model, "--precision", "bf16"], &[]);
    assert!(!ok && code == Some(2), "{err}");
    assert!(err.contains("fp32, fp16 or int8"), "{err}");
}

#[test]
fn a_bad_mode_is_refused_by_name() {
    let model = tiny_clip();
    let (ok, code, stderr) = run_to_exit(
        &["--model", model.to_str().unwrap(), "--io-binding", "pinned"],
        &[],
    );
    assert!(!ok);
    assert_eq!(code, Some(2));
    assert!(stderr.contains("auto, on or off"), "{stderr}");
    let (ok, code, stderr) = run_to_exit(
        &["--model", model.to_str().unwrap()],
        &[("REWARD_IO_BINDING", "sometimes")],
    );
    assert!(!ok && code == Some(2), "{}", last_line(&stderr));
}

#[test]
fn a_bad_openvino_cache_dir_stops_startup_in_one_line() {
    // The folder is checked before the provider is looked for: this runs on any library.
    let root = tempfile::tempdir().unwrap();
    let file = root.path().join("a-file");
    std::fs::write(&file, "not a folder").unwrap();
    let below_file = file.join("cache");
    let model = snake_clip();
    for (path, problem) in [
        (&file, "not a folder".to_string()),
        (&below_file, "cannot create the folder: ".to_string()),
    ] {
        let path = path.to_str().unwrap();
        let (ok, code, stderr) = run_to_exit(
            &[
                "--model",
                model.to_str().unwrap(),
                "--device",
                "openvino",
                "--openvino-cache-dir",
                path,
            ],
            &[],
        );
        assert!(!ok && code == Some(1), "{stderr}");
        let line = last_line(&stderr);
        let expected = format!("reward-server: --openvino-cache-dir {path}: {problem}");
        assert!(line.starts_with(&expected), "{line:?}, not {expected:?}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    }
    assert!(file.is_file(), "the file is left alone");
}

#[test]
fn openvino_precision_without_openvino_is_ignored_with_a_warning() {
    let model = snake_clip();
    let model = model.to_str().unwrap();
    let (ok, code, stderr) = run_to_exit(&["--model", model, "--openvino-precision", "int8"], &[]);
    assert!(!ok && code == Some(2), "{stderr}");
    assert!(
        stderr.contains("unknown OpenVINO precision \"int8\": use fp32, fp16, bf16 or accuracy"),
        "{stderr}"
    );
    let server = TestServer::start_with_model(&snake_clip(), &["--openvino-precision", "bf16"]);
    assert!(
        server
            .stderr()
            .iter()
            .any(|l| l.contains("--openvino-precision only applies to --device openvino")),
        "{:?}",
        server.stderr()
    );
}

#[test]
fn an_openvino_cache_dir_without_openvino_is_ignored_with_a_warning() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("never-made");
    let server = TestServer::start_with_model(
        &snake_clip(),
        &["--openvino-cache-dir", dir.to_str().unwrap()],
    );
    let logged = server.stderr();
    assert!(
        logged
            .iter()
            .any(|l| l.contains("--openvino-cache-dir only applies to --device openvino: ignored")),
        "{logged:?}"
    );
    assert!(
        !dir.exists(),
        "the CPU provider made an OpenVINO cache folder"
    );
}

#[test]
fn a_prompt_tuned_on_another_clip_is_refused_at_start_with_both_fingerprints() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p.safetensors");
    let foreign = "ab".repeat(32);
    write_prompt(&file, &vector(32, 0.0), "a green L", &foreign);
    let out = std::process::Command::new(server_binary())
        .arg("--model")
        .arg(tiny_clip())
        .args(["--listen", "127.0.0.1:0", "--no-metrics", "--threads", "1"])
        .arg("--prompt")
        .arg(format!("green_L={}", file.display()))
        .current_dir(repo())
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("green_L") && last.contains(&foreign),
        "{stderr}"
    );
    assert!(last.contains("the loaded model's is"), "{stderr}");
}

#[test]
fn a_head_for_another_model_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    // A committed head is trained on snake-clip; tiny-clip must refuse it.
    let head = repo().join("models/snake-clip/heads/synth/head.safetensors");
    let copy = dir.path().join("h.safetensors");
    std::fs::copy(&head, &copy).unwrap();
    let out = Command::new(common::server_binary())
        .args([
            "--model",
            "models/tiny-clip",
            "--listen",
            "127.0.0.1:0",
            "--no-metrics",
        ])
        .args([
            "--threads",
            "1",
            "--head",
            &format!("synth={}", copy.display()),
        ])
        .current_dir(repo())
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("cannot load head synth") && last.contains("does not match the loaded model"),
        "{stderr}"
    );
}

#[test]
fn unusable_tls_files_refuse_to_start() {
    let ca = Ca::new("test CA");
    let files = Files::new(&ca.issue(false));
    // A key that belongs to another certificate.
    write_atomically(&files.dir.path().join("tls.key"), &ca.issue(false).1);
    let out = std::process::Command::new(common::server_binary())
        .args(["--model", "models/tiny-clip"])
        .args(["--listen", "127.0.0.1:0", "--no-metrics"])
        .args([
            "--tls-cert",
            &files.path("tls.crt"),
            "--tls-key",
            &files.path("tls.key"),
        ])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(last.contains("TLS") && last.contains("tls.crt"), "{stderr}");
}
