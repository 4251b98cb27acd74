//! The model directory: the Hugging Face ONNX layout of a CLIP checkpoint.
//!
//! `--model DIR` accepts what many published CLIP exports look like: `onnx/vision_model.onnx`,
//! `onnx/text_model.onnx` (optionally `_fp16` and `_quantized` twins, chosen by [`Precision`]),
//! `tokenizer.json`,
//! `preprocessor_config.json` (old form `"size": 224` or new form `{"shortest_edge": 224}`) and
//! `config.json`. Every missing or malformed file is a start-up error that names it.

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::error::StartupError;
use crate::input::preprocess::ImageConfig;

/// Which twin of the two ONNX graphs is served (`--precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// `onnx/vision_model.onnx` and `onnx/text_model.onnx`: the exported float32 graphs.
    #[default]
    Fp32,
    /// `onnx/*_fp16.onnx`: float16 weights and arithmetic, float32 inputs and outputs
    /// (`tools/export_clip.py --fp16`).
    Fp16,
    /// `onnx/*_quantized.onnx`: int8 dynamic quantisation of the weights
    /// (`tools/export_clip.py --quantize`).
    Int8,
}

impl Precision {
    /// Every precision, in the order the command line lists them.
    pub const ALL: [Precision; 3] = [Precision::Fp32, Precision::Fp16, Precision::Int8];

    /// What the graphs' file names end with before `.onnx`.
    pub fn suffix(self) -> &'static str {
        match self {
            Precision::Fp32 => "",
            Precision::Fp16 => "_fp16",
            Precision::Int8 => "_quantized",
        }
    }

    /// The name used on the command line, in `Info` and in logs.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Fp16 => "fp16",
            Precision::Int8 => "int8",
        }
    }

    /// The precision of `--precision` and its alias `--quantized` (int8) together: `--quantized`
    /// with a `--precision` other than int8 is refused, naming both flags.
    pub fn from_flags(precision: Option<Precision>, quantized: bool) -> Result<Precision, String> {
        match (precision, quantized) {
            (Some(p), true) if p != Precision::Int8 => Err(format!(
                "--quantized (REWARD_QUANTIZED) means --precision int8 and cannot be used with \
                 --precision {p} (REWARD_PRECISION): pass only one of them"
            )),
            (_, true) => Ok(Precision::Int8),
            (p, false) => Ok(p.unwrap_or_default()),
        }
    }

    /// The command that adds this precision's graphs to the model directory `root`.
    pub fn make_command(self, root: &Path) -> String {
        let root = root.display();
        match self {
            Precision::Fp32 => {
                format!("tools/.venv/bin/python tools/export_clip.py CHECKPOINT {root}")
            }
            Precision::Fp16 => {
                format!("tools/.venv/bin/python tools/export_clip.py --fp16-only {root}")
            }
            Precision::Int8 => {
                format!("tools/.venv/bin/python tools/export_clip.py CHECKPOINT {root} --quantize")
            }
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim().to_ascii_lowercase();
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown precision {s:?}: use fp32, fp16 or int8"))
    }
}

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
    /// Which twin of the graphs is in use.
    pub precision: Precision,
    /// Whether `config.json` says the weights are random (`"random_weights": true`, as the test
    /// model tiny-clip does): its rewards mean nothing.
    pub random_weights: bool,
}

impl ModelDir {
    /// Checks that every file of the layout exists and parses the JSON configs.
    ///
    /// The graphs are those of `precision`; a missing fp16 or int8 twin is an error that names
    /// the file and the command that makes it.
    pub fn open(root: &Path, precision: Precision) -> Result<Self, StartupError> {
        if !root.is_dir() {
            return Err(StartupError::MissingModelDir {
                path: root.to_path_buf(),
            });
        }
        let graph = |tower: &str| {
            let path = root.join(format!("onnx/{tower}_model{}.onnx", precision.suffix()));
            match precision {
                Precision::Fp32 => required(path),
                _ if path.is_file() => Ok(path),
                _ => Err(StartupError::MissingVariant {
                    path,
                    precision: precision.name(),
                    command: precision.make_command(root),
                }),
            }
        };
        let vision_onnx = graph("vision")?;
        let text_onnx = graph("text")?;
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
            precision,
            random_weights,
        })
    }

    /// Whether the int8 (`_quantized`) graphs are in use.
    pub fn quantized(&self) -> bool {
        self.precision == Precision::Int8
    }

    /// SHA-256 (hex) over the model's fp32 ONNX graphs and the tokenizer: what a trained head
    /// or learned prompt records to prove it was made on this very model.
    ///
    /// The fp16 and int8 twins are the same model at another precision (`tools/export_clip.py`
    /// checks them against fp32 before writing them), so the fingerprint is the fp32 graphs'
    /// whichever twin is served, and a head trained on the model works at every precision. Only
    /// a directory that ships no fp32 graphs is fingerprinted by the twins in use.
    pub fn fingerprint(&self) -> Result<String, StartupError> {
        let fp32 = |tower: &str| {
            let path = self.root.join(format!("onnx/{tower}_model.onnx"));
            path.is_file().then_some(path)
        };
        let (vision, text) = match (fp32("vision"), fp32("text")) {
            (Some(vision), Some(text)) => (vision, text),
            _ => (self.vision_onnx.clone(), self.text_onnx.clone()),
        };
        let mut hasher = Sha256::new();
        for path in [&vision, &text, &self.tokenizer] {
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
pub(crate) const MAX_IMAGE_SIDE: u64 = 4096;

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
pub(crate) fn parse_preprocessor(path: &Path, json: &Value) -> Result<ImageConfig, StartupError> {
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
pub(crate) const MAX_CONTEXT: u64 = 4096;

/// Reads `(projection_dim, context_length)` from `config.json`, with CLIP's defaults (512, 77).
pub(crate) fn parse_config(path: &Path, json: &Value) -> Result<(usize, usize), StartupError> {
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
        let err = ModelDir::open(dir.path(), Precision::Fp32)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("onnx/vision_model.onnx") && err.contains("missing"),
            "{err}"
        );
        let err = ModelDir::open(&dir.path().join("nope"), Precision::Fp32)
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope"), "{err}");
    }

    #[test]
    fn precisions_parse_and_name_their_files() {
        for p in Precision::ALL {
            assert_eq!(p.name().parse::<Precision>().unwrap(), p);
            assert_eq!(p.to_string(), p.name());
        }
        assert_eq!(" FP16 ".parse::<Precision>().unwrap(), Precision::Fp16);
        let err = "bf16".parse::<Precision>().unwrap_err();
        assert!(err.contains("fp32, fp16 or int8"), "{err}");
        assert_eq!(Precision::default(), Precision::Fp32);
        assert_eq!(Precision::from_flags(None, false), Ok(Precision::Fp32));
        assert_eq!(Precision::from_flags(None, true), Ok(Precision::Int8));
        assert_eq!(
            Precision::from_flags(Some(Precision::Int8), true),
            Ok(Precision::Int8)
        );
        assert_eq!(
            Precision::from_flags(Some(Precision::Fp16), false),
            Ok(Precision::Fp16)
        );
        let err = Precision::from_flags(Some(Precision::Fp16), true).unwrap_err();
        assert!(
            err.contains("--quantized") && err.contains("--precision fp16"),
            "{err}"
        );
        assert_eq!(
            [Precision::Fp32, Precision::Fp16, Precision::Int8].map(Precision::suffix),
            ["", "_fp16", "_quantized"]
        );
    }

    #[test]
    fn a_missing_twin_names_the_file_and_the_command_that_makes_it() {
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny-clip");
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("onnx")).unwrap();
        for f in [
            "config.json",
            "preprocessor_config.json",
            "tokenizer.json",
            "onnx/vision_model.onnx",
            "onnx/text_model.onnx",
        ] {
            std::fs::copy(tiny.join(f), dir.path().join(f)).unwrap();
        }
        let model = ModelDir::open(dir.path(), Precision::Fp32).unwrap();
        assert_eq!(model.precision, Precision::Fp32);
        assert!(!model.quantized());
        for (precision, file, command) in [
            (
                Precision::Fp16,
                "onnx/vision_model_fp16.onnx",
                "--fp16-only",
            ),
            (
                Precision::Int8,
                "onnx/vision_model_quantized.onnx",
                "--quantize",
            ),
        ] {
            let err = ModelDir::open(dir.path(), precision)
                .unwrap_err()
                .to_string();
            assert!(err.contains(file) && err.contains("is missing"), "{err}");
            assert!(
                err.contains(&format!("--precision {precision}"))
                    && err.contains("tools/export_clip.py")
                    && err.contains(command),
                "{err}"
            );
        }
        let fp16 = ModelDir::open(&tiny, Precision::Fp16).unwrap();
        assert!(fp16.vision_onnx.ends_with("onnx/vision_model_fp16.onnx"));
        assert!(fp16.text_onnx.ends_with("onnx/text_model_fp16.onnx"));
        assert!(ModelDir::open(&tiny, Precision::Int8).unwrap().quantized());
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
