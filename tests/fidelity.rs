//! Fidelity to OpenAI's CLIP: preprocessing against golden tensors, tokenization against golden ids.

use std::path::Path;

use ndarray::Array4;
use ndarray_npy::read_npy;
use reward_server::preprocess::{ImageConfig, ImageData, Preprocessor};
use reward_server::tokenize::ClipTokenizer;

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn max_abs_diff(image: &str, expected: &str) -> f32 {
    let bytes = std::fs::read(fixture(image)).unwrap();
    let pre = Preprocessor::new(ImageConfig::default(), 100_000_000);
    let ours = pre.preprocess(&ImageData::Encoded(bytes)).unwrap();
    let golden: Array4<f32> = read_npy(fixture(expected)).unwrap();
    assert_eq!(golden.shape(), &[1, 3, 224, 224]);
    let golden = golden.as_standard_layout();
    let golden = golden.as_slice().unwrap();
    assert_eq!(ours.len(), golden.len());
    ours.iter()
        .zip(golden)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

#[test]
fn jpeg_preprocessing_matches_openai_golden_tensor() {
    let diff = max_abs_diff("franz-kafka.jpg", "expected_preprocessed_image.npy");
    assert!(diff <= 0.02, "max abs difference {diff} > 0.02");
}

/// JPEG decoders differ in their IDCT: the `image` crate and PIL's libjpeg decode this small file up
/// to 2 grey levels apart (measured), and the 3.4x upscale spreads that, so this fixture gets
/// 0.05 (about 3 levels) instead of 0.02. Ignoring or misreading the orientation costs > 0.5.
#[test]
fn exif_orientation_is_applied_like_pil() {
    let diff = max_abs_diff("exif_rotated.jpg", "exif_rotated_expected.npy");
    assert!(diff <= 0.05, "max abs difference {diff} > 0.05");

    // The control: the same pixels without the rotation are far from the golden tensor.
    let pre = Preprocessor::new(ImageConfig::default(), 100_000_000);
    let img = image::load_from_memory(&std::fs::read(fixture("exif_rotated.jpg")).unwrap())
        .unwrap()
        .into_rgb8();
    let (w, h) = img.dimensions();
    assert!(w > h, "stored sideways");
    let unrotated = pre
        .preprocess(&ImageData::Raw {
            width: w,
            height: h,
            rgb: img.into_raw(),
        })
        .unwrap();
    let golden: Array4<f32> = read_npy(fixture("exif_rotated_expected.npy")).unwrap();
    let golden = golden.as_standard_layout();
    let far = unrotated
        .iter()
        .zip(golden.as_slice().unwrap())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(far > 0.5, "unrotated pixels should not match: {far}");
}

#[derive(serde::Deserialize)]
struct Golden {
    text: String,
    ids: Vec<i64>,
}

#[test]
fn tokenizer_matches_openai_on_golden_texts() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tok = ClipTokenizer::from_file(&root.join("models/tiny-clip/tokenizer.json"), 77).unwrap();
    let golden: Vec<Golden> =
        serde_json::from_str(&std::fs::read_to_string(fixture("tokenizer_golden.json")).unwrap())
            .unwrap();
    assert!(golden.len() >= 20);
    let mut failures = Vec::new();
    for g in &golden {
        let mut ids = tok.encode(&g.text).unwrap();
        assert!(ids.len() <= 77);
        ids.resize(77, 0);
        if ids != g.ids {
            failures.push(format!(
                "{:?}\n  ours:   {:?}\n  openai: {:?}",
                g.text, ids, g.ids
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} texts differ:\n{}",
        failures.len(),
        golden.len(),
        failures.join("\n")
    );
}

#[test]
fn overlong_text_is_truncated_keeping_the_end_token() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tok = ClipTokenizer::from_file(&root.join("models/tiny-clip/tokenizer.json"), 77).unwrap();
    let ids = tok.encode(&"robot ".repeat(200)).unwrap();
    assert_eq!(ids.len(), 77);
    assert_eq!(ids[0], 49406);
    assert_eq!(ids[76], 49407);
}

/// The source pattern of `tools/make_crop_fixtures.py`.
fn crop_pattern(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((x * 37 + y * 11) % 256) as u8,
            ((x ^ y) * 5 % 256) as u8,
            ((x * x + 3 * y) % 251) as u8,
        ])
    })
}

/// Resizing only the region the centre crop keeps matches PIL, from square to 1:10000.
#[test]
fn crop_resize_matches_pil_at_every_aspect_ratio() {
    use reward_server::resize::CropPlan;
    let shapes = [
        (112, 107),
        (640, 480),
        (97, 1003),
        (3, 2000),
        (2000, 7),
        (1, 10000),
        (10000, 1),
    ];
    for (w, h) in shapes {
        let source = crop_pattern(w, h);
        let plan = CropPlan::new(w, h, 224, 224).unwrap();
        let ours = plan.run(source.as_raw()).unwrap();
        let pil = image::open(fixture(&format!("crop_{w}x{h}.png")))
            .unwrap()
            .into_rgb8();
        let diffs: Vec<u8> = ours
            .iter()
            .zip(pil.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .collect();
        let worst = diffs.iter().copied().max().unwrap();
        let off_by_two = diffs.iter().filter(|&&d| d > 1).count();
        // The literal full resize lands here too: this high-frequency pattern puts a handful
        // of its 150,528 values 2 levels from PIL (measured: 2 at 640x480, 5 at 112x107).
        assert!(
            worst <= 2 && off_by_two <= 10,
            "{w}x{h}: {worst} grey levels from PIL, {off_by_two} values more than 1 off"
        );
    }
}
