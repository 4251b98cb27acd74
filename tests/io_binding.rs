//! `--io-binding`: the vision tower run through ONNX Runtime's I/O binding gives the rows plain
//! `Session::run` gives, at every batch size, in process and through the real binary (on the CPU
//! provider, and on OpenVINO when its library is installed); `auto` binds nothing on the CPU; the
//! start log says what is bound; a bad mode is refused by name; `reward-bench
//! --compare-io-binding` measures both paths in the same rounds. The page-locked memory that
//! CUDA and TensorRT bind to needs an NVIDIA GPU: `scripts/gpu-check.sh` runs that path.

mod common;

use std::process::Command;

use common::{
    TestServer, frame, last_line, max_diff, openvino_lib, repo, run_to_exit, server_binary,
    tiny_clip,
};
use reward_server::batcher::BatchModel;
use reward_server::io_binding::{HostMemory, IoBindingMode};
use reward_server::model_dir::{ModelDir, Precision};
use reward_server::proto::{EmbedRequest, Embedding, Image};
use reward_server::tower::{SessionOptions, VisionTower};

/// Pseudo-random pixels in CLIP's normalised range, different for every `seed`.
fn pixels(len: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 4001) as f32 / 1000.0 - 2.0
        })
        .collect()
}

#[test]
fn bound_and_plain_sessions_give_the_same_rows_at_every_batch_size() {
    let model = ModelDir::open(&repo().join("models/snake-clip"), Precision::Fp32).unwrap();
    let env = reward_server::runtime::environment(None).unwrap();
    let load = |mode| {
        let options = SessionOptions {
            io_binding: mode,
            ..SessionOptions::cpu(1)
        };
        VisionTower::load(&env, &model.vision_onnx, &options, model.image.crop_size).unwrap()
    };
    let mut plain = load(IoBindingMode::Off);
    let mut bound = load(IoBindingMode::On);
    assert_eq!(plain.io_binding(), None);
    assert_eq!(bound.io_binding(), Some(HostMemory::Ordinary));
    assert_eq!(
        load(IoBindingMode::Auto).io_binding(),
        None,
        "auto binds nothing on the CPU provider"
    );
    let len = plain.input_len();
    let mut seed = 0;
    // Growing, shrinking and odd sizes: each batch gets a fresh input tensor, and the bound output
    // of a bigger batch must not leak into a smaller one's rows.
    for n in [1usize, 2, 7, 32, 3, 33, 1, 16] {
        let batch: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                seed += 1;
                pixels(len, seed)
            })
            .collect();
        let want = plain.run(&batch).unwrap();
        let got = bound.run(&batch).unwrap();
        assert_eq!(got.len(), n, "batch {n}: rows");
        for (i, (a, b)) in got.iter().zip(&want).enumerate() {
            let diff = max_diff(a, b);
            assert!(
                diff <= 1e-6,
                "batch {n} row {i}: bound differs from plain by {diff}"
            );
        }
    }
    // A wrong-sized row is refused before anything is copied, as on the plain path.
    let short = vec![vec![0.0; len - 1]];
    assert!(bound.run(&short).unwrap_err().contains("floats"));
}

/// Rows a server gives for `count` distinct frames, sent by 8 callers at once so that the batcher
/// makes batches of several sizes.
async fn served_rows(server: &TestServer, count: u32) -> Vec<Vec<f32>> {
    let outcomes = common::concurrent_embeds(server, count, |i| vec![frame(48, 40, i)]).await;
    outcomes
        .into_iter()
        .map(|o| o.expect("embed").images.remove(0).values)
        .collect()
}

fn execution_provider_line(server: &TestServer) -> String {
    let lines = server.stderr();
    lines
        .iter()
        .find(|l| l.contains("execution provider"))
        .unwrap_or_else(|| panic!("no execution provider line: {lines:?}"))
        .clone()
}

#[tokio::test]
async fn the_bound_server_serves_the_plain_servers_rows_and_logs_what_it_binds() {
    let bound = TestServer::start(&["--io-binding", "on", "--max-batch", "8"]);
    let plain = TestServer::start(&["--io-binding", "off", "--max-batch", "8"]);
    let auto = TestServer::start(&[]);
    let (a, b) = (served_rows(&bound, 40).await, served_rows(&plain, 40).await);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(max_diff(x, y) <= 1e-6, "frame {i}: bound and plain differ");
    }
    assert!(execution_provider_line(&bound).contains("io_binding=ordinary"));
    assert!(execution_provider_line(&plain).contains("io_binding=off"));
    assert!(
        execution_provider_line(&auto).contains("io_binding=off"),
        "auto binds nothing on the CPU"
    );
}

#[tokio::test]
async fn openvino_bound_serves_openvinos_plain_rows() {
    let Some(lib) = openvino_lib() else { return };
    let lib = lib.to_str().unwrap();
    let start = |mode: &str| {
        TestServer::start(&[
            "--device",
            "openvino",
            "--ort-lib",
            lib,
            "--io-binding",
            mode,
        ])
    };
    let (bound, plain) = (start("on"), start("off"));
    let pictures: Vec<_> = (0..12u32).map(|i| frame(32 + i, 24 + 2 * i, i)).collect();
    async fn embed(server: &TestServer, images: Vec<Image>) -> Vec<Embedding> {
        let mut client = server.client().await;
        let request = EmbedRequest {
            images,
            texts: vec![],
        };
        client.embed(request).await.unwrap().into_inner().images
    }
    let (a, b) = (
        embed(&bound, pictures.clone()).await,
        embed(&plain, pictures).await,
    );
    assert_eq!(a.len(), 12);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            max_diff(&x.values, &y.values) <= 1e-5,
            "picture {i}: OpenVINO bound and plain differ"
        );
    }
    assert!(execution_provider_line(&bound).contains("io_binding=ordinary"));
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
fn reward_bench_compares_bound_and_plain_in_the_same_rounds() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let out = Command::new(env!("CARGO_BIN_EXE_reward-bench"))
        .arg("--model")
        .arg(tiny_clip())
        .arg("--server-binary")
        .arg(server_binary())
        .args(["--seconds", "0.5", "--rounds", "2", "--callers", "1"])
        .args(["--no-python", "--threads", "1", "--compare-io-binding"])
        .args(["--io-binding", "on"])
        .arg("--json")
        .arg(&json)
        .current_dir(repo())
        .env_remove("REWARD_DEVICE")
        .env_remove("REWARD_IO_BINDING")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "reward-bench failed: {stderr}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let ratio = &report["io_binding_vs_plain"];
    assert_eq!(ratio["provider"], "cpu", "{report}");
    assert_eq!(ratio["memory"], "ordinary");
    for key in ["raw_batch1", "raw_batch32"] {
        let x = ratio[key].as_f64().unwrap();
        assert!(x > 0.0 && x.is_finite(), "{key} = {x}");
    }
    let names: Vec<&str> = report["raw"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"raw vision batch 32 on cpu, bound (ordinary)"),
        "{names:?}"
    );
    assert!(
        stdout.contains("I/O binding (ordinary memory) on cpu vs plain Session::run"),
        "{stdout}"
    );
}
