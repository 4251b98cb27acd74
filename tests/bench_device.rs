//! `reward-bench --device`: the real binaries, on tiny-clip. With OpenVINO (the
//! `onnxruntime-openvino` wheel's library, which has the CPU provider too) the report has raw
//! vision on the device beside the CPU provider's, the ratios between them, and the server serving
//! on the device; `--device cpu` reports none of that; a device the library lacks ends the run
//! with its one start-up line, not a panic; `--compare-io-binding` reports bound / plain.

mod common;

use std::path::Path;
use std::process::Command;

use common::{last_line, openvino_lib, repo, server_binary, tiny_clip};

/// Runs a short reward-bench (one round, half-second windows, one caller) with `extra` flags;
/// returns whether it succeeded, its stdout and its stderr.
fn bench(extra: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_reward-bench"))
        .arg("--model")
        .arg(tiny_clip())
        .arg("--server-binary")
        .arg(server_binary())
        .args(["--seconds", "0.5", "--rounds", "1", "--callers", "1"])
        .args(["--no-python", "--threads", "1"])
        .args(extra)
        .current_dir(repo())
        .env_remove("REWARD_DEVICE")
        .env_remove("REWARD_OPENVINO_PRECISION")
        .env_remove("REWARD_TRT_FP16")
        .env_remove("REWARD_TRT_ENGINE_CACHE")
        .env_remove("REWARD_IO_BINDING")
        .env_remove("REWARD_PRECISION")
        .env("RUST_LOG", "warn,reward_server::engine=info")
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    (out.status.success(), stdout, stderr)
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn items_per_second(report: &serde_json::Value, name: &str) -> f64 {
    report["raw"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["name"] == name)
        .unwrap_or_else(|| panic!("no raw run {name:?} in {report}"))["items_per_second"]
        .as_f64()
        .unwrap()
}

#[test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
fn openvino_runs_beside_the_cpu_provider_and_the_ratios_are_reported() {
    let lib = openvino_lib();
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let (ok, stdout, stderr) = bench(&[
        "--device",
        "openvino",
        "--openvino-precision",
        "bf16",
        "--ort-lib",
        lib.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    // The server it started serves on the device, with the precision passed through.
    assert!(
        stderr.contains("execution provider device=openvino:CPU precision=fp32 inference=bf16"),
        "{stderr}"
    );
    let r = report(&json);
    assert_eq!(r["device"], "openvino:CPU");
    for name in [
        "raw vision batch 1",
        "raw vision batch 32",
        "raw vision batch 1 on openvino:CPU",
        "raw vision batch 32 on openvino:CPU",
    ] {
        assert!(items_per_second(&r, name) > 0.0, "{name}: {r}");
    }
    let d = &r["device_vs_cpu"];
    assert_eq!(d["provider"], "openvino:CPU");
    for key in ["raw_batch1", "raw_batch32"] {
        assert!(d[key].as_f64().unwrap() > 0.0, "{key}: {r}");
    }
    let ratio = &r["ratios"][0];
    assert_eq!(ratio["name"], "server, 1 callers");
    for key in [
        "of_raw_batch32",
        "of_device_raw_batch32",
        "of_device_raw_batch1",
    ] {
        assert!(ratio[key].as_f64().unwrap() > 0.0, "{key}: {r}");
    }
    // The lone caller is held against a batch-1 loop on the provider it is served on.
    assert!(
        stdout.contains("1 caller: ") && stdout.contains(" of openvino:CPU raw batch-1 throughput"),
        "{stdout}"
    );
    assert!(
        stdout
            .contains("openvino:CPU vs the CPU provider, same library, same rounds: raw batch 1 "),
        "{stdout}"
    );
    assert!(
        stdout.contains("of openvino:CPU raw batch-32 throughput, ")
            && stdout.contains("% of the CPU provider's"),
        "{stdout}"
    );
}

#[test]
fn on_the_cpu_the_report_has_no_device_figures() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let (ok, stdout, stderr) = bench(&["--device", "cpu", "--json", json.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    let r = report(&json);
    assert_eq!(r["device"], "cpu");
    assert!(r.get("device_vs_cpu").is_none(), "{r}");
    for key in ["of_device_raw_batch32", "of_device_raw_batch1"] {
        assert!(r["ratios"][0].get(key).is_none(), "{key}: {r}");
    }
    let names: Vec<&str> = r["raw"]
        .as_array()
        .unwrap()
        .iter()
        .map(|run| run["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "raw vision batch 1",
            "raw vision batch 32",
            "raw text batch 16, padded to longest",
            "raw text batch 16, padded to context"
        ]
    );
    assert!(
        stdout.contains("server, 1 callers: ") && stdout.contains("% of raw batch-32 throughput"),
        "{stdout}"
    );
    assert!(!stdout.contains("vs the CPU provider"), "{stdout}");
}

#[test]
fn a_device_the_library_lacks_ends_the_run_with_its_start_up_line() {
    let (ok, stdout, stderr) = bench(&["--device", "cuda"]);
    assert!(!ok, "cuda ran on the CPU-only library: {stdout}");
    let line = last_line(&stderr);
    assert!(
        line.starts_with("Error: --device cuda:0: ")
            && line.contains("CUDAExecutionProvider")
            && line.contains("onnxruntime-gpu"),
        "{stderr}"
    );
    assert!(!stderr.to_lowercase().contains("backtrace"), "{stderr}");
    assert!(stdout.is_empty(), "measured before failing: {stdout}");
}

#[test]
fn reward_bench_compares_bound_and_plain_in_the_same_rounds() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let (ok, stdout, stderr) = bench(&[
        "--compare-io-binding",
        "--io-binding",
        "on",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "reward-bench failed: {stderr}");
    let r = report(&json);
    let ratio = &r["io_binding_vs_plain"];
    assert_eq!(ratio["provider"], "cpu", "{r}");
    assert_eq!(ratio["memory"], "ordinary");
    for key in ["raw_batch1", "raw_batch32"] {
        let x = ratio[key].as_f64().unwrap();
        assert!(x > 0.0 && x.is_finite(), "{key} = {x}");
    }
    assert!(
        items_per_second(&r, "raw vision batch 32 on cpu, bound (ordinary)") > 0.0,
        "{r}"
    );
    assert!(
        stdout.contains("I/O binding (ordinary memory) on cpu vs plain Session::run"),
        "{stdout}"
    );
    // The server it started was bound too.
    assert!(stderr.contains("io_binding=ordinary"), "{stderr}");
}

/// `--also-auto` serves a second server on `--device auto` (its own library and path) in the same
/// rounds, and reports what auto chose, why, the fidelity it measured, and its throughput beside
/// the `--device cpu` server's; the 1-caller window reports the lone caller's stages.
#[test]
fn also_auto_reports_what_auto_chose_and_the_lone_caller_its_stages() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("report.json");
    let (ok, stdout, stderr) = bench(&["--also-auto", "--json", json.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    let report = report(&json);
    let auto = &report["auto"];
    let reason = auto["path"]["reason"].as_str().unwrap();
    assert!(reason.starts_with("auto:"), "{reason}");
    let fidelity = auto["path"]["fidelity"].as_f64().unwrap();
    assert!(fidelity > 0.99 && fidelity <= 1.0, "{fidelity}");
    let runs = auto["server"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert!(runs[0]["items_per_second"].as_f64().unwrap() > 0.0);
    assert!(auto["vs_configured"][0].as_f64().unwrap() > 0.0);
    assert!(stdout.contains("--device auto chose"), "{stdout}");
    assert!(stdout.contains("of raw batch-1 throughput"), "{stdout}");
    // The 1-caller window also says where the lone caller's time went, from the server's metrics:
    // the stages inside the server fit in its request time, which fits in the call.
    let lone = &report["lone_caller"];
    let ms = |k: &str| {
        lone[k]
            .as_f64()
            .unwrap_or_else(|| panic!("no {k} in {lone}"))
    };
    assert!(
        ms("inference_ms") > 0.0 && ms("preprocess_ms") > 0.0,
        "{lone}"
    );
    let inside = ms("admission_ms") + ms("preprocess_ms") + ms("queue_ms") + ms("inference_ms");
    assert!(inside <= ms("server_ms") * 1.05, "{lone}");
    assert!(ms("server_ms") <= ms("call_ms") * 1.05, "{lone}");
    assert!(stdout.contains("stage by stage"), "{stdout}");
    // The floor, a Health/Check round trip through the same stack, costs something and less than
    // a call that also runs the model.
    assert!(
        ms("floor_ms") > 0.0 && ms("floor_ms") < ms("call_ms"),
        "{lone}"
    );
    assert!(
        stdout.contains("over that floor a lone caller can reach at most"),
        "{stdout}"
    );
}
