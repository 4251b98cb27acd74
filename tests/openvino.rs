//! `--device openvino` with the `onnxruntime-openvino` wheel's library (`make openvino-venv`):
//! the real binary serving snake-clip on OpenVINO, at its default f32 and with bf16 inference,
//! against the same model on ONNX Runtime's CPU provider; the start-up of a device OpenVINO
//! does not have; and `--openvino-cache-dir`. Every test here needs that library, so a bare
//! `cargo test` lists them as ignored; `make test` installs it and runs them with `--ignored`.
//! The OpenVINO flags on the CPU provider, and a bad cache folder, are in `startup.rs`.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::SystemTime;

use common::{
    TestServer, cosine, encoded, frame, last_line, openvino_lib, repo, run_to_exit as run,
    snake_clip,
};
use reward_server::proto::{EmbedRequest, InfoRequest};

/// Least cosine of an OpenVINO f32 row to the CPU provider's (the same arithmetic, other kernels).
const MIN_COSINE_F32: f32 = 0.9999;
/// Least cosine of a bf16-inference row to the CPU provider's fp32 row (the fp16 twins' bound).
const MIN_COSINE_BF16: f32 = 0.999;

/// The 50 reference pictures of the five CLIP Snake goals, and each one's goal.
fn references() -> (Vec<Vec<u8>>, Vec<String>, Vec<usize>) {
    let root = repo().join("assets/prompt_references");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("manifest.json")).unwrap())
            .unwrap();
    let goals = manifest["goals"].as_object().unwrap();
    let (mut pictures, mut labels) = (Vec::new(), Vec::new());
    for (i, goal) in goals.values().enumerate() {
        for reference in goal["references"].as_array().unwrap() {
            let file = root.join(reference["file"].as_str().unwrap());
            pictures.push(std::fs::read(file).unwrap());
            labels.push(i);
        }
    }
    (pictures, goals.keys().cloned().collect(), labels)
}

/// What one server makes of the references: image rows, goal-text rows, `Info.device`.
async fn embed(server: &TestServer) -> (Vec<Vec<f32>>, Vec<Vec<f32>>, String) {
    let (pictures, goals, _) = references();
    let mut client = server.client().await;
    let r = client
        .embed(EmbedRequest {
            images: pictures.into_iter().map(encoded).collect(),
            texts: goals,
        })
        .await
        .unwrap()
        .into_inner();
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    let rows = |e: Vec<reward_server::proto::Embedding>| e.into_iter().map(|e| e.values).collect();
    (rows(r.images), rows(r.texts), info.device)
}

/// Each picture's goal: the goal text its embedding is most similar to (CLIP's zero-shot pick).
fn picks(images: &[Vec<f32>], texts: &[Vec<f32>]) -> Vec<usize> {
    images
        .iter()
        .map(|image| {
            (0..texts.len())
                .max_by(|&a, &b| cosine(image, &texts[a]).total_cmp(&cosine(image, &texts[b])))
                .unwrap()
        })
        .collect()
}

fn start_openvino(lib: &Path, extra: &[&str]) -> TestServer {
    let lib = lib.to_str().unwrap();
    let mut args = vec!["--device", "openvino", "--ort-lib", lib];
    args.extend_from_slice(extra);
    TestServer::start_with_model(&snake_clip(), &args)
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn openvino_serves_the_cpu_providers_embeddings_and_zero_shot_picks() {
    let lib = openvino_lib();
    let cpu = TestServer::start_with_model(&snake_clip(), &[]);
    let f32 = start_openvino(&lib, &[]);
    let bf16 = start_openvino(&lib, &["--openvino-precision", "bf16"]);
    let (images, texts, device) = embed(&cpu).await;
    assert_eq!(device, "cpu");
    let (_, _, labels) = references();
    let cpu_picks = picks(&images, &texts);
    let right = cpu_picks
        .iter()
        .zip(&labels)
        .filter(|(p, l)| p == l)
        .count();
    assert!(
        right >= 45,
        "snake-clip picks {right} of 50 goals right on the CPU"
    );

    let mut served = Vec::new();
    for (name, server, least_allowed) in [
        ("f32", &f32, MIN_COSINE_F32),
        ("bf16", &bf16, MIN_COSINE_BF16),
    ] {
        let (ov_images, ov_texts, device) = embed(server).await;
        assert_eq!(device, "openvino:CPU", "{name}: Info.device");
        assert_eq!(
            server.metric("reward_device_info{provider=\"openvino:CPU\"}"),
            1.0,
            "{name}"
        );
        for (kind, ov, reference) in [("image", &ov_images, &images), ("text", &ov_texts, &texts)] {
            assert_eq!(ov.len(), reference.len());
            let mut least = f32::INFINITY;
            for (i, (a, b)) in ov.iter().zip(reference).enumerate() {
                assert!(
                    (common::norm(a) - 1.0).abs() < 1e-5,
                    "{name} {kind} {i} is not unit"
                );
                least = least.min(cosine(a, b));
            }
            eprintln!(
                "openvino {name}: least cosine of a {kind} row to the CPU provider's {least}"
            );
            assert!(
                least >= least_allowed,
                "openvino {name}: a {kind} row at cosine {least} to the CPU provider's"
            );
        }
        assert_eq!(
            picks(&ov_images, &ov_texts),
            cpu_picks,
            "openvino {name} picks other goals than the CPU provider"
        );
        served.push(ov_images);
    }
    // bf16 is really in use: its rows are not the f32 ones.
    let (f32_images, bf16_images) = (&served[0], &served[1]);
    let moved = bf16_images
        .iter()
        .zip(f32_images)
        .map(|(a, b)| common::max_diff(a, b))
        .fold(0.0, f32::max);
    assert!(
        moved > 1e-4,
        "bf16 rows within {moved} of f32's: was the hint applied?"
    );
    let logged = bf16.execution_provider_line();
    assert!(
        logged.contains("inference=bf16"),
        "the start log names the inference precision: {logged}"
    );
}

#[test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
fn an_openvino_device_the_machine_lacks_stops_startup_in_one_line() {
    let lib = openvino_lib();
    let model = snake_clip();
    let (model, lib) = (model.to_str().unwrap(), lib.to_str().unwrap());
    // No Intel GPU or NPU on a CI machine (this test assumes as much; it fails, saying so, on
    // one that has them).
    for device in ["openvino:GPU", "openvino:NPU"] {
        let (ok, code, stderr) = run(
            &["--model", model, "--device", device, "--ort-lib", lib],
            &[],
        );
        assert!(!ok, "{device} started: does this machine have one?");
        assert_eq!(code, Some(1), "{stderr}");
        let line = last_line(&stderr);
        for part in [
            device,
            "OpenVINOExecutionProvider",
            "could not start on this machine",
        ] {
            assert!(line.contains(part), "{part:?} missing from {line:?}");
        }
    }
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn a_missing_openvino_device_falls_back_to_the_cpu_when_listed() {
    let lib = openvino_lib();
    let server = TestServer::start_with_model(
        &snake_clip(),
        &[
            "--device",
            "openvino:GPU,cpu",
            "--ort-lib",
            lib.to_str().unwrap(),
        ],
    );
    let (_, _, device) = embed(&server).await;
    assert_eq!(device, "cpu");
    assert!(
        server
            .stderr()
            .iter()
            .any(|l| l.contains("trying the next one of --device") && l.contains("openvino:GPU")),
        "the fallback is logged"
    );
}

/// The files in `dir`, by name, with their modification times.
fn cache_files(dir: &Path) -> BTreeMap<String, SystemTime> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|entry| {
            let entry = entry.unwrap();
            let modified = entry.metadata().unwrap().modified().unwrap();
            (entry.file_name().into_string().unwrap(), modified)
        })
        .collect()
}

/// OpenVINO on snake-clip with `dir` as its model cache, the text cache off (every text runs).
fn start_cached(lib: &Path, dir: &Path) -> TestServer {
    let dir = dir.to_str().unwrap();
    start_openvino(lib, &["--openvino-cache-dir", dir, "--text-cache", "0"])
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn openvino_caches_each_tower_once_not_once_per_input_shape() {
    let lib = openvino_lib();
    let root = tempfile::tempdir().unwrap();
    // Not there yet: the server makes it.
    let dir = root.path().join("openvino-cache");
    let server = start_cached(&lib, &dir);
    let filled = cache_files(&dir);
    assert_eq!(
        filled.len(),
        2,
        "one compiled model per tower after start-up: {filled:?}"
    );
    assert!(
        filled.keys().all(|name| name.ends_with(".blob")),
        "{filled:?}"
    );

    // Texts of 45 shapes (1 to 9 rows of up to 1 to 70 words: the text tower pads each batch to
    // its longest row) and images at 8 batch sizes (1 to 40, over --max-batch 32).
    let words = [
        "a", "snake", "eats", "the", "red", "apple", "near", "green", "wall",
    ];
    let mut client = server.client().await;
    let mut shapes = 0;
    for rows in 1..=9usize {
        for longest in [1, 4, 11, 30, 70] {
            let texts: Vec<String> = (0..rows)
                .map(|r| {
                    let n = if r == 0 {
                        longest
                    } else {
                        1 + (r * 7) % longest
                    };
                    (0..n)
                        .map(|w| words[(w + r) % words.len()])
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .collect();
            let r = client
                .embed(EmbedRequest {
                    images: vec![],
                    texts,
                })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(r.texts.len(), rows);
            shapes += 1;
        }
    }
    assert_eq!(shapes, 45);
    for batch in [1u32, 2, 3, 5, 8, 13, 32, 40] {
        let r = client
            .embed(EmbedRequest {
                images: (0..batch).map(|i| frame(48 + i, 40, i)).collect(),
                texts: vec![],
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.images.len(), batch as usize);
    }
    let after = cache_files(&dir);
    assert_eq!(
        after, filled,
        "serving new input shapes changed the cache: OpenVINO compiled again"
    );
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn a_warm_openvino_cache_serves_the_same_embeddings() {
    let lib = openvino_lib();
    let dir = tempfile::tempdir().unwrap();
    let cold = start_cached(&lib, dir.path());
    let (images, texts, _) = embed(&cold).await;
    drop(cold);
    let filled = cache_files(dir.path());
    assert_eq!(filled.len(), 2, "{filled:?}");

    let warm = start_cached(&lib, dir.path());
    let (warm_images, warm_texts, device) = embed(&warm).await;
    assert_eq!(device, "openvino:CPU");
    for (kind, a, b) in [
        ("image", &warm_images, &images),
        ("text", &warm_texts, &texts),
    ] {
        assert_eq!(a.len(), b.len());
        let least = a
            .iter()
            .zip(b)
            .map(|(a, b)| cosine(a, b))
            .fold(f32::INFINITY, f32::min);
        assert!(
            least >= 0.99999,
            "a {kind} row at cosine {least} to the cold start's"
        );
    }
    let after = cache_files(dir.path());
    assert_eq!(
        after.keys().collect::<Vec<_>>(),
        filled.keys().collect::<Vec<_>>(),
        "a warm start added or removed cache files"
    );
    // The start-up warning says whether this wheel's OpenVINO can read its cache back; what it did
    // agrees: blobs rewritten when it cannot, left as they were when it can.
    let warned = warm
        .stderr()
        .iter()
        .any(|l| l.contains("--openvino-cache-dir") && l.contains("no IR frontend"));
    let rewritten = after.iter().any(|(name, time)| filled[name] != *time);
    eprintln!(
        "warm start: warned the cache cannot be read back: {warned}; blobs rewritten: {rewritten}"
    );
    assert_eq!(
        warned, rewritten,
        "the warning about the missing IR frontend is {warned}, yet the blobs were rewritten: {rewritten}"
    );
}

/// Info's device, reason and fidelity.
async fn placement(server: &TestServer) -> (String, String, f32) {
    let mut client = server.client().await;
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    (info.device, info.device_reason, info.fidelity)
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn auto_picks_openvino_from_its_library_and_reports_why_and_how_faithfully() {
    let lib = openvino_lib();
    let server = TestServer::start_with_model(
        &snake_clip(),
        &["--device", "auto", "--ort-lib", lib.to_str().unwrap()],
    );
    let (device, reason, fidelity) = placement(&server).await;
    assert_eq!(device, "openvino:CPU");
    assert!(
        reason.starts_with("auto: ") && reason.contains("OpenVINO"),
        "{reason}"
    );
    // bf16 only where the CPU has it in hardware, and the reason says which.
    let bf16 = reward_server::device::cpu_bf16()
        .is_some_and(|b| b != reward_server::device::CpuBf16::None);
    let precision = if bf16 { "in bf16" } else { "in fp32" };
    assert!(reason.ends_with(precision), "{reason}");
    assert!(
        (0.999..=1.0).contains(&fidelity),
        "fidelity {fidelity} is reported and passed the default bar"
    );
    for tower in ["vision", "text"] {
        let measured = server.metric(&format!("reward_fidelity{{tower=\"{tower}\"}}"));
        assert!((0.999..=1.0).contains(&measured), "{tower}: {measured}");
    }
    // What it serves is CLIP's answer: the zero-shot picks of the CPU provider.
    let cpu = TestServer::start_with_model(&snake_clip(), &["--device", "cpu"]);
    let (served, texts, _) = embed(&server).await;
    let (reference, reference_texts, _) = embed(&cpu).await;
    assert_eq!(picks(&served, &texts), picks(&reference, &reference_texts));
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn auto_falls_back_to_the_cpu_provider_when_the_fast_path_is_not_faithful() {
    let lib = openvino_lib();
    // bf16 is never exact: a bar of 1 fails it.
    let server = TestServer::start_with_model(
        &snake_clip(),
        &[
            "--device",
            "auto",
            "--ort-lib",
            lib.to_str().unwrap(),
            "--openvino-precision",
            "bf16",
            "--min-fidelity",
            "1",
        ],
    );
    let (device, reason, fidelity) = placement(&server).await;
    assert_eq!(device, "cpu");
    assert!(
        reason.contains("fell back to cpu") && reason.contains("below --min-fidelity 1"),
        "{reason}"
    );
    assert_eq!(fidelity, 1.0, "the CPU provider is the reference");
    assert!(
        server
            .stderr()
            .iter()
            .any(|l| l.contains("WARN") && l.contains("falling back to the CPU provider")),
        "the fallback is a warning in the log"
    );
}

#[test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
fn an_explicit_device_below_min_fidelity_refuses_to_start_naming_both_figures() {
    let lib = openvino_lib();
    let model = snake_clip();
    let (ok, code, stderr) = run(
        &[
            "--model",
            model.to_str().unwrap(),
            "--device",
            "openvino",
            "--openvino-precision",
            "bf16",
            "--min-fidelity",
            "1",
            "--ort-lib",
            lib.to_str().unwrap(),
        ],
        &[],
    );
    assert!(!ok);
    assert_eq!(code, Some(1), "{stderr}");
    let line = last_line(&stderr);
    for part in [
        "--device openvino:CPU",
        "fidelity vision 0.9",
        "below --min-fidelity 1",
    ] {
        assert!(line.contains(part), "{part:?} missing from {line:?}");
    }
}
