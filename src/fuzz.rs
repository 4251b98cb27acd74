//! Property tests of everything that reads bytes from outside: image inspection and decoding,
//! each RPC's validation, the head and prompt files (safetensors), and the model-config JSON.
//!
//! Every input so far was written by someone; these try what nobody thought of. The properties:
//! no panic; an answer is either a value within the documented bounds or a refusal that names
//! what was wrong (INVALID_ARGUMENT for a request). `make test` runs each with proptest's 256
//! cases; `make fuzz` runs them with `PROPTEST_CASES` in the tens of thousands, in release.
//! What they find becomes a named regression test beside the code it breaks.

use std::path::Path;

use proptest::prelude::*;
use prost::Message;
use tonic::Code;

use crate::api::validate::{self, Bounds};
use crate::input::preprocess::{ImageConfig, ImageData, Preprocessor};
use crate::limits::Limits;
use crate::proto::{
    EmbedRequest, Image, RawImage, ScoreTrajectoryRequest, SimilarityRequest, Trajectory,
    image::Data,
};

/// A 1x1 PNG and a 2x2 JPEG: seeds the mutations start from.
fn seeds() -> Vec<Vec<u8>> {
    let png = {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(3, 2, image::Rgb([10, 200, 30]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    };
    let jpeg = {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(8, 8, image::Rgb([200, 10, 30]))
            .write_to(
                &mut std::io::Cursor::new(&mut out),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        out
    };
    vec![png, jpeg]
}

/// A seed with some bytes overwritten, some cut off, or some appended.
fn mutated() -> impl Strategy<Value = Vec<u8>> {
    (
        0..2usize,
        proptest::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        any::<Option<usize>>(),
        proptest::collection::vec(any::<u8>(), 0..16),
    )
        .prop_map(|(which, writes, cut, tail)| {
            let mut bytes = seeds()[which].clone();
            for (at, value) in writes {
                let n = bytes.len();
                bytes[at % n] = value;
            }
            if let Some(cut) = cut {
                bytes.truncate(cut % (bytes.len() + 1));
            }
            bytes.extend(tail);
            bytes
        })
}

/// Bytes from nowhere, or a mutated real image.
fn image_bytes() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![proptest::collection::vec(any::<u8>(), 0..256), mutated()]
}

/// Any image message: encoded bytes, raw pixels of any claimed size, or nothing.
fn image() -> impl Strategy<Value = Image> {
    prop_oneof![
        image_bytes().prop_map(|b| Image {
            data: Some(Data::Encoded(b))
        }),
        (
            0..70u32,
            0..70u32,
            proptest::collection::vec(any::<u8>(), 0..64)
        )
            .prop_map(|(width, height, rgb)| Image {
                data: Some(Data::Raw(RawImage { width, height, rgb }))
            }),
        Just(Image { data: None }),
    ]
}

/// Small limits, so that the bounds are reached.
fn bounds() -> Bounds {
    Bounds {
        limits: Limits {
            max_images_per_request: 4,
            max_texts_per_request: 4,
            max_pixels_per_image: 64 * 64,
            ..Limits::default()
        },
        embedding_dim: 8,
    }
}

/// A refusal of a request: INVALID_ARGUMENT with a message.
fn assert_named(error: crate::error::ServiceError) -> Result<(), TestCaseError> {
    let status = tonic::Status::from(error);
    prop_assert_eq!(status.code(), Code::InvalidArgument, "{}", status.message());
    prop_assert!(!status.message().is_empty());
    Ok(())
}

proptest! {
    /// Any bytes as an image: a header within the pixel budget and a tensor of the model's size,
    /// or an error that says what is wrong; never a panic, never an image over the budget.
    #[test]
    fn images_decode_within_the_budget_or_are_refused(bytes in image_bytes()) {
        let pre = Preprocessor::new(ImageConfig { shortest_edge: 16, crop_size: 16, ..ImageConfig::default() }, 64 * 64);
        let image = ImageData::Encoded(bytes);
        match pre.inspect(&image) {
            Ok(header) => prop_assert!(u64::from(header.width) * u64::from(header.height) <= 64 * 64),
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
        match pre.preprocess(&image) {
            Ok(tensor) => prop_assert_eq!(tensor.len(), 3 * 16 * 16),
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    /// Any Embed request, built or decoded from arbitrary bytes: valid, or INVALID_ARGUMENT.
    #[test]
    fn embed_requests_are_valid_or_refused_by_name(
        images in proptest::collection::vec(image(), 0..6),
        texts in proptest::collection::vec(".{0,12}", 0..6),
        junk in proptest::collection::vec(any::<u8>(), 0..64),
    ) {
        for request in [EmbedRequest { images, texts }, EmbedRequest::decode(&junk[..]).unwrap_or_default()] {
            if let Err(e) = validate::embed(request, &bounds()) {
                assert_named(e)?;
            }
        }
    }

    /// Any Similarity request: valid, or INVALID_ARGUMENT.
    #[test]
    fn similarity_requests_are_valid_or_refused_by_name(
        images in proptest::collection::vec(image(), 0..6),
        text in ".{0,12}",
        prompt in "[a-z]{0,4}",
        alpha in any::<f32>(),
        baseline in ".{0,8}",
        junk in proptest::collection::vec(any::<u8>(), 0..64),
    ) {
        let built = SimilarityRequest { images, text, prompt, alpha, baseline, ..Default::default() };
        for request in [built, SimilarityRequest::decode(&junk[..]).unwrap_or_default()] {
            if let Err(e) = validate::similarity(request, &bounds()) {
                assert_named(e)?;
            }
        }
    }

    /// Any ScoreTrajectory request: valid, or INVALID_ARGUMENT.
    #[test]
    fn trajectory_requests_are_valid_or_refused_by_name(
        trajectories in proptest::collection::vec(
            (proptest::collection::vec(image(), 0..4), ".{0,12}")
                .prop_map(|(frames, instruction)| Trajectory { frames, instruction }),
            0..4,
        ),
        num_frames in any::<Option<u32>>(),
        junk in proptest::collection::vec(any::<u8>(), 0..64),
    ) {
        let built = ScoreTrajectoryRequest { trajectories, head: String::new(), num_frames };
        for request in [built, ScoreTrajectoryRequest::decode(&junk[..]).unwrap_or_default()] {
            if let Err(e) = validate::score_trajectory(request) {
                assert_named(e)?;
            }
        }
    }

    /// Any bytes, or a real head file with bytes changed, as a head or a prompt file: parsed,
    /// or refused with a reason; never a panic.
    #[test]
    fn head_and_prompt_files_parse_or_are_refused(
        seed in prop_oneof![
            Just("models/snake-clip/heads/synth/head.safetensors"),
            Just("models/snake-clip/prompts/a_rainbow.safetensors"),
        ],
        writes in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        junk in proptest::collection::vec(any::<u8>(), 0..128),
    ) {
        let mut file = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(seed)).unwrap();
        let n = file.len();
        for (at, value) in writes {
            // In the header (its length and JSON), where the parser works.
            file[at % n.min(512)] = value;
        }
        for bytes in [&file[..], &junk[..]] {
            if let Err(reason) = crate::recipe::head::RewardHead::from_bytes(bytes) {
                prop_assert!(!reason.is_empty());
            }
            if let Err(reason) = crate::recipe::prompts::LearnedPrompt::from_bytes(bytes) {
                prop_assert!(!reason.is_empty());
            }
        }
    }

    /// Any JSON as config.json or preprocessor_config.json: read, or refused naming the file.
    #[test]
    fn model_configs_parse_or_are_refused_naming_the_file(json in json_value()) {
        let path = Path::new("model/config.json");
        if let Err(e) = crate::onnx::model_dir::parse_config(path, &json) {
            prop_assert!(e.to_string().contains("config.json"), "{}", e);
        }
        let path = Path::new("model/preprocessor_config.json");
        if let Err(e) = crate::onnx::model_dir::parse_preprocessor(path, &json) {
            prop_assert!(e.to_string().contains("preprocessor_config.json"), "{}", e);
        }
    }
}

/// JSON values shaped like the configs: their keys, with values of any type.
fn json_value() -> impl Strategy<Value = serde_json::Value> {
    let leaf = prop_oneof![
        Just(serde_json::Value::Null),
        any::<bool>().prop_map(serde_json::Value::from),
        any::<i64>().prop_map(serde_json::Value::from),
        any::<f64>().prop_map(serde_json::Value::from),
        ".{0,6}".prop_map(serde_json::Value::from),
    ];
    leaf.prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..4).prop_map(serde_json::Value::from),
            proptest::collection::btree_map(key(), inner, 0..5)
                .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
        ]
    })
}

/// The keys the config parsers look for, and some they do not.
fn key() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("size".to_string()),
        Just("shortest_edge".to_string()),
        Just("crop_size".to_string()),
        Just("height".to_string()),
        Just("image_mean".to_string()),
        Just("image_std".to_string()),
        Just("rescale_factor".to_string()),
        Just("projection_dim".to_string()),
        Just("text_config".to_string()),
        Just("vision_config".to_string()),
        Just("max_position_embeddings".to_string()),
        Just("image_size".to_string()),
        "[a-z_]{1,8}",
    ]
}
