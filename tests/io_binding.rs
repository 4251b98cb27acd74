//! `--io-binding`: the vision tower run through ONNX Runtime's I/O binding gives the rows plain
//! `Session::run` gives, at every batch size, in process and through the real binary (on the CPU
//! provider, and on OpenVINO when its library is installed); `auto` binds nothing on the CPU; the
//! start log says what is bound (a bad mode is refused by name: `tests/startup.rs`;
//! `reward-bench --compare-io-binding` is in `tests/bench_device.rs`). The page-locked memory that CUDA and
//! TensorRT bind to needs an NVIDIA GPU: `scripts/gpu-check.sh` runs that path.

mod common;

use common::{TestServer, frame, max_diff, openvino_lib, repo};
use reward_server::batcher::BatchModel;
use reward_server::clip_model::{SessionOptions, VisionTower};
use reward_server::io_binding::{HostMemory, IoBindingMode};
use reward_server::model_dir::{ModelDir, Precision};
use reward_server::proto::{EmbedRequest, Embedding, Image};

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

#[tokio::test]
async fn the_bound_server_serves_the_plain_servers_rows_and_logs_what_it_binds() {
    let bound = TestServer::start(&["--io-binding", "on", "--max-batch", "8"]);
    let plain = TestServer::start(&["--io-binding", "off", "--max-batch", "8"]);
    let auto = TestServer::start(&[]);
    let (a, b) = (served_rows(&bound, 40).await, served_rows(&plain, 40).await);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(max_diff(x, y) <= 1e-6, "frame {i}: bound and plain differ");
    }
    assert!(
        bound
            .execution_provider_line()
            .contains("io_binding=ordinary")
    );
    assert!(plain.execution_provider_line().contains("io_binding=off"));
    assert!(
        auto.execution_provider_line().contains("io_binding=off"),
        "auto binds nothing on the CPU"
    );
}

#[tokio::test]
#[ignore = "needs the onnxruntime-openvino wheel (make openvino-venv); make test runs it"]
async fn openvino_bound_serves_openvinos_plain_rows() {
    let lib = openvino_lib();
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
    assert!(
        bound
            .execution_provider_line()
            .contains("io_binding=ordinary")
    );
}
