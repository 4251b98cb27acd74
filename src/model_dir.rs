//! The model directory: the Hugging Face ONNX layout of a CLIP checkpoint.
//!
//! `--model DIR` accepts what many published CLIP exports look like: `onnx/vision_model.onnx`,
//! `onnx/text_model.onnx` (optionally `_quantized` twins), `tokenizer.json`,
//! `preprocessor_config.json` (old form `"size": 224` or new form `{"shortest_edge": 224}`) and
//! `config.json`. Every missing or malformed file is a start-up error that names it.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::error::StartupError;
use crate::preprocess::ImageConfig;

/// The files of one model directory.
#[derive(Debug, Clone)]
pub struct ModelDir {
    /// The directory itself.
    pub root: PathBuf,
    /// The vision tower's ONNX graph in use.
    pub vision_onnx: PathBuf,
    /// The text tower's ONNX graph in use.
    pub text_onnx: PathBuf,
    /// `tokenizer.json`.
    pub tokenizer: PathBuf,
    /// The image transform from `preprocessor_config.json`.
    pub image: ImageConfig,
    /// Embedding size from `config.json` (`projection_dim`).
    pub projection_dim: usize,
    /// Longest token sequence from `config.json` (`text_config.max_position_embeddings`).
    pub context_length: usize,
    /// Whether the `_quantized` graphs are in use.
    pub quantized: bool,
    /// Whether `config.json` says the weights are random (`"random_weights": true`, as the test
    /// model tiny-clip does): its rewards mean nothing.
    pub random_weights: bool,
}

impl ModelDir {
    /// Checks that every file of the layout exists and parses the JSON configs.
    pub fn open(root: &Path, quantized: bool) -> Result<Self, StartupError> {
        if !root.is_dir() {
            return Err(StartupError::MissingModelDir {
                path: root.to_path_buf(),
            });
        }
        let suffix = if quantized { "_quantized" } else { "" };
        let vision_onnx = required(root.join(format!("onnx/vision_model{suffix}.onnx")))?;
        let text_onnx = required(root.join(format!("onnx/text_model{suffix}.onnx")))?;
        let tokenizer = required(root.join("tokenizer.json"))?;
        let preprocessor = required(root.join("preprocessor_config.json"))?;
        let config = required(root.join("config.json"))?;
        let image = parse_preprocessor(&preprocessor, &read_json(&preprocessor)?)?;
        let config_json = read_json(&config)?;
        let (projection_dim, context_length) = parse_config(&config, &config_json)?;
        let random_weights = match config_json.get("random_weights") {
            None | Some(Value::Null) => false,
            Some(Value::Bool(b)) => *b,
            Some(v) => {
                return Err(StartupError::malformed(
                    &config,
                    format!("random_weights is {v}, expected true or false"),
                ));
            }
        };
        Ok(Self {
            root: root.to_path_buf(),
            vision_onnx,
            text_onnx,
            tokenizer,
            image,
            projection_dim,
            context_length,
            quantized,
            random_weights,
        })
    }

    /// SHA-256 (hex) over the ONNX graphs in use and the tokenizer: what a trained head records
    /// to prove it was trained on this very model.
    pub fn fingerprint(&self) -> Result<String, StartupError> {
        let mut hasher = Sha256::new();
        for path in [&self.vision_onnx, &self.text_onnx, &self.tokenizer] {
            let mut file =
                std::fs::File::open(path).map_err(|e| StartupError::malformed(path, e))?;
            let mut buf = vec![0u8; 1 << 20];
            loop {
                let n = file
                    .read(&mut buf)
                    .map_err(|e| StartupError::malformed(path, e))?;
                if n == 0 {
                    break;
                }
                hasher.update(&buf[..n]);
            }
        }
        Ok(format!("{:x}", hasher.finalize()))
    }
}

fn required(path: PathBuf) -> Result<PathBuf, StartupError> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(StartupError::MissingFile { path })
    }
}

fn read_json(path: &Path) -> Result<Value, StartupError> {
    let text = std::fs::read_to_string(path).map_err(|e| StartupError::malformed(path, e))?;
    serde_json::from_str(&text).map_err(|e| StartupError::malformed(path, e))
}

/// Largest image side accepted from a config (no CLIP takes more than a few hundred pixels).
pub const MAX_IMAGE_SIDE: u64 = 4096;

/// A positive integer no larger than `max`, or a message naming `key`.
fn bounded_int(key: &str, v: &Value, max: u64) -> Result<u64, String> {
    match v.as_u64() {
        Some(n) if (1..=max).contains(&n) => Ok(n),
        _ => Err(format!("{key} is {v}, expected an integer from 1 to {max}")),
    }
}

/// A finite number, or a message naming `key`.
fn finite(key: &str, v: &Value) -> Result<f64, String> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| format!("{key} is {v}, expected a finite number"))
}

/// Reads the CLIP image transform, accepting both forms of `size` and `crop_size`.
///
/// Every field the server uses is type- and range-checked; the error names the field.
pub fn parse_preprocessor(path: &Path, json: &Value) -> Result<ImageConfig, StartupError> {
    let bad = |reason: &str| StartupError::malformed(path, reason);
    let Some(json) = json.as_object() else {
        return Err(bad("not a JSON object"));
    };
    let defaults = ImageConfig::default();
    let side = |key: &str| -> Result<Option<u32>, StartupError> {
        let int = |k: String, v: &Value| {
            bounded_int(&k, v, MAX_IMAGE_SIDE)
                .map(|n| n as u32)
                .map_err(|e| bad(&e))
        };
        match json.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(v @ Value::Number(_)) => int(key.to_string(), v).map(Some),
            Some(Value::Object(o)) => {
                if let Some(s) = o.get("shortest_edge") {
                    Ok(Some(int(format!("{key}.shortest_edge"), s)?))
                } else if let (Some(h), Some(w)) = (o.get("height"), o.get("width")) {
                    let (h, w) = (
                        int(format!("{key}.height"), h)?,
                        int(format!("{key}.width"), w)?,
                    );
                    if h != w {
                        return Err(bad(&format!("{key} {h}x{w} is not square")));
                    }
                    Ok(Some(h))
                } else {
                    Err(bad(&format!(
                        "{key} has neither shortest_edge nor height/width"
                    )))
                }
            }
            Some(_) => Err(bad(&format!("{key} is neither a number nor an object"))),
        }
    };
    let triple = |key: &str, default: [f32; 3]| -> Result<[f32; 3], StartupError> {
        match json.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(Value::Array(a)) if a.len() == 3 => {
                let mut out = [0.0; 3];
                for (i, (o, v)) in out.iter_mut().zip(a).enumerate() {
                    *o = finite(&format!("{key}[{i}]"), v).map_err(|e| bad(&e))? as f32;
                }
                Ok(out)
            }
            Some(_) => Err(bad(&format!("{key} is not a list of 3 numbers"))),
        }
    };
    let shortest_edge = side("size")?.unwrap_or(defaults.shortest_edge);
    let crop_size = side("crop_size")?.unwrap_or(shortest_edge);
    if crop_size > shortest_edge {
        return Err(bad(&format!(
            "size {shortest_edge} and crop_size {crop_size} do not make a centre crop"
        )));
    }
    match json.get("resample") {
        None | Some(Value::Null) => {}
        Some(v) => match v.as_u64() {
            Some(3) => {}
            Some(r) => {
                tracing::warn!(resample = r, file = %path.display(), "resample is not bicubic (3); using bicubic as CLIP does")
            }
            None => return Err(bad(&format!("resample is {v}, expected an integer"))),
        },
    }
    let rescale_factor = match json.get("rescale_factor") {
        None | Some(Value::Null) => defaults.rescale_factor,
        Some(v) => {
            let r = finite("rescale_factor", v).map_err(|e| bad(&e))?;
            if !(r > 0.0 && r <= 1.0) {
                return Err(bad(&format!(
                    "rescale_factor is {r}, expected a number in (0, 1] (1/255 for 8-bit pixels)"
                )));
            }
            r as f32
        }
    };
    let std = triple("image_std", defaults.std)?;
    if std.iter().any(|&s| s <= 0.0) {
        return Err(bad("image_std has a value that is not positive"));
    }
    Ok(ImageConfig {
        shortest_edge,
        crop_size,
        rescale_factor,
        mean: triple("image_mean", defaults.mean)?,
        std,
    })
}

/// Longest context accepted from `config.json`.
pub const MAX_CONTEXT: u64 = 4096;

/// Reads `(projection_dim, context_length)` from `config.json`, with CLIP's defaults (512, 77).
pub fn parse_config(path: &Path, json: &Value) -> Result<(usize, usize), StartupError> {
    if !json.is_object() {
        return Err(StartupError::malformed(path, "not a JSON object"));
    }
    let field =
        |pointer: &str, name: &str, default: u64, min: u64, max: u64| match json.pointer(pointer) {
            None | Some(Value::Null) => Ok(default),
            Some(v) => match v.as_u64() {
                Some(n) if (min..=max).contains(&n) => Ok(n),
                _ => Err(StartupError::malformed(
                    path,
                    format!("{name} is {v}, expected an integer from {min} to {max}"),
                )),
            },
        };
    let projection = field("/projection_dim", "projection_dim", 512, 1, 65_536)?;
    let context = field(
        "/text_config/max_position_embeddings",
        "text_config.max_position_embeddings",
        77,
        2,
        MAX_CONTEXT,
    )?;
    Ok((projection as usize, context as usize))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn both_forms_of_the_preprocessor_config_parse_alike() {
        let p = Path::new("preprocessor_config.json");
        let old = json!({"size": 224, "crop_size": 224, "do_center_crop": true, "resample": 3,
            "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711]});
        let new = json!({"size": {"shortest_edge": 224}, "crop_size": {"height": 224, "width": 224},
            "rescale_factor": 0.00392156862745098,
            "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711]});
        let a = parse_preprocessor(p, &old).unwrap();
        let b = parse_preprocessor(p, &new).unwrap();
        assert_eq!(a.shortest_edge, 224);
        assert_eq!(a.crop_size, 224);
        assert_eq!(a, b);
        assert_eq!(a, ImageConfig::default());
    }

    #[test]
    fn bad_preprocessor_configs_name_the_problem() {
        let p = Path::new("dir/preprocessor_config.json");
        let err = parse_preprocessor(p, &json!({"size": "big"}))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("dir/preprocessor_config.json") && err.contains("size"),
            "{err}"
        );
        let err =
            parse_preprocessor(p, &json!({"crop_size": {"height": 3, "width": 4}})).unwrap_err();
        assert!(err.to_string().contains("not square"));
        let err = parse_preprocessor(p, &json!({"image_std": [1, 0, 1]})).unwrap_err();
        assert!(err.to_string().contains("image_std"));
    }

    #[test]
    fn config_json_defaults_and_values() {
        let p = Path::new("config.json");
        assert_eq!(parse_config(p, &json!({})).unwrap(), (512, 77));
        let c = json!({"projection_dim": 32, "text_config": {"max_position_embeddings": 40}});
        assert_eq!(parse_config(p, &c).unwrap(), (32, 40));
        assert!(parse_config(p, &json!([1])).is_err());
    }

    #[test]
    fn missing_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let err = ModelDir::open(dir.path(), false).unwrap_err().to_string();
        assert!(
            err.contains("onnx/vision_model.onnx") && err.contains("missing"),
            "{err}"
        );
        let err = ModelDir::open(&dir.path().join("nope"), false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope"), "{err}");
    }

    #[test]
    fn out_of_range_and_mistyped_fields_are_refused() {
        let p = Path::new("preprocessor_config.json");
        let cases = [
            (json!({"size": 4_294_967_360u64}), "size"),
            (json!({"size": {"shortest_edge": 0}}), "size.shortest_edge"),
            (json!({"rescale_factor": "x"}), "rescale_factor"),
            (json!({"rescale_factor": 0}), "rescale_factor"),
            (json!({"image_mean": [0.5, "a", 0.5]}), "image_mean[1]"),
            (json!({"resample": "bicubic"}), "resample"),
            (json!([224]), "not a JSON object"),
        ];
        for (config, needle) in cases {
            let err = parse_preprocessor(p, &config).unwrap_err().to_string();
            assert!(err.contains(needle), "{config}: {err}");
        }
        let c = Path::new("config.json");
        for (config, needle) in [
            (json!({"projection_dim": -1}), "projection_dim"),
            (json!({"projection_dim": "512"}), "projection_dim"),
            (
                json!({"text_config": {"max_position_embeddings": 1e9}}),
                "max_position_embeddings",
            ),
        ] {
            let err = parse_config(c, &config).unwrap_err().to_string();
            assert!(err.contains(needle), "{config}: {err}");
        }
    }
}
