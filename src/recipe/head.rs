//! A trained trajectory reward head: the RoboReward MLP, its file format and its forward pass.
//!
//! A head file is safetensors: `fc1.weight` [hidden, I], `fc1.bias` [hidden], `fc2.weight`
//! [1, hidden], `fc2.bias` [1] (PyTorch's `nn.Linear` layout, so the file also loads in torch),
//! plus string metadata that says how to use it: N frames, pooling, the training rewards' mean and
//! std, the embedding size and the fingerprint of the CLIP it was trained on. A head is only valid
//! with that CLIP; [`RewardHead::check_model`] refuses any other. The forward pass is plain Rust
//! over slices, shared by the server and the trainer's evaluation.
//!
//! Pooling `"mean"` (every head before order-aware ones, loaded unchanged) reads `I = 2D`: the
//! mean-pooled frames and the instruction. Pooling `"attention"` adds the `attn.*` tensors of an
//! [`AttentionPool`] and the metadata `attention_width`, `attention_heads`, `attention_layers`,
//! `attention_ffn` and `attention_positions`; its MLP reads `I = width + D`. A file whose pooling
//! is unknown or whose tensors do not have the shapes its metadata implies is refused with one
//! line naming the file and what is wrong.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use safetensors::SafeTensors;
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::recipe::attention::{self, AttentionPool, AttentionShape, param_specs};
use crate::recipe::f32_tensors::{read, to_le_bytes, view};
use crate::recipe::trajectory::features;

/// The `format` metadata value of head files this version reads and writes.
pub(crate) const FORMAT: &str = "reward-head/1";

/// Why a head file cannot be read, written or used.
#[derive(Debug, Error)]
pub enum HeadError {
    /// The file could not be read or written.
    #[error("head file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid head.
    #[error("head file {path} is malformed: {reason}")]
    Malformed {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The head was trained on another CLIP than the one loaded.
    #[error("head file {path} does not match the loaded model: {reason}")]
    Mismatch {
        /// The file.
        path: String,
        /// What differs.
        reason: String,
    },
}

/// How a head is used: everything but its weights.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadMeta {
    /// Frames sampled per trajectory (0 = every frame).
    pub num_frames: usize,
    /// Mean of the training rewards.
    pub reward_mean: f32,
    /// Standard deviation of the training rewards (positive).
    pub reward_std: f32,
    /// Size of one CLIP embedding (the head reads twice this).
    pub embedding_dim: usize,
    /// Fingerprint of the CLIP the head was trained on ([`crate::onnx::model_dir::ModelDir::fingerprint`]).
    pub clip_fingerprint: String,
    /// Free-form provenance (training data, seed, epochs), kept in the file as is.
    pub extra: HashMap<String, String>,
}

/// How a head pools the sampled frames' embeddings into the vector its MLP reads.
#[derive(Debug, Clone, PartialEq)]
pub enum Pooling {
    /// The normalised mean of the normalised frames (order-blind; the RoboReward study's).
    Mean,
    /// A small transformer over the frames in time order ([`crate::attention`]).
    Attention(AttentionPool),
}

impl Pooling {
    /// Its name in head files and in `Info`.
    pub fn name(&self) -> &'static str {
        match self {
            Pooling::Mean => "mean",
            Pooling::Attention(_) => "attention",
        }
    }
}

/// The MLP `[z_v ; z_l] -> Linear(I, H) -> ReLU -> Linear(H, 1)` with its pooling and metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardHead {
    /// How to use it.
    pub meta: HeadMeta,
    /// How `z_v` is made from the frames.
    pub pooling: Pooling,
    /// Hidden width H.
    pub hidden: usize,
    /// First layer weights, row-major [H, I].
    pub w1: Vec<f32>,
    /// First layer bias `[H]`.
    pub b1: Vec<f32>,
    /// Second layer weights `[H]`.
    pub w2: Vec<f32>,
    /// Second layer bias.
    pub b2: f32,
}

impl RewardHead {
    /// Input size of the MLP: the pooled frames' size plus the embedding size.
    pub fn input_dim(&self) -> usize {
        let pooled = match &self.pooling {
            Pooling::Mean => self.meta.embedding_dim,
            Pooling::Attention(a) => a.shape.width,
        };
        pooled + self.meta.embedding_dim
    }

    /// The row a trainer fits for one trajectory: for mean pooling the features
    /// ([`features`]), for attention the tokens and instruction ([`attention::input`]).
    ///
    /// `frames` are the embeddings of the sampled frames in time order, repeats included;
    /// `None` when there are none.
    pub fn input(&self, frames: &[&[f32]], instruction: &[f32]) -> Option<Vec<f32>> {
        match &self.pooling {
            Pooling::Mean => features(frames.iter().copied(), instruction),
            Pooling::Attention(a) => attention::input(frames, instruction, a.shape.positions),
        }
    }

    /// The MLP's input for a row from [`RewardHead::input`] (the pooling applied).
    pub fn features_of<'a>(&self, row: &'a [f32]) -> Cow<'a, [f32]> {
        match &self.pooling {
            Pooling::Mean => Cow::Borrowed(row),
            Pooling::Attention(a) => Cow::Owned(a.features(row)),
        }
    }

    /// The normalised reward of a trajectory from its sampled frames' embeddings and its
    /// instruction's: what `ScoreTrajectory` serves and what the trainer evaluates.
    pub fn score(&self, frames: &[&[f32]], instruction: &[f32]) -> Option<f32> {
        let row = self.input(frames, instruction)?;
        Some(self.forward(&self.features_of(&row)))
    }

    /// The normalised reward predicted for one MLP input ([`RewardHead::features_of`]).
    pub fn forward(&self, z: &[f32]) -> f32 {
        assert_eq!(z.len(), self.input_dim(), "head input has the wrong size");
        let mut out = self.b2 as f64;
        for (h, row) in self.w1.chunks_exact(z.len()).enumerate() {
            let pre: f32 = self.b1[h] + row.iter().zip(z).map(|(w, x)| w * x).sum::<f32>();
            if pre > 0.0 {
                out += (self.w2[h] * pre) as f64;
            }
        }
        out as f32
    }

    /// A normalised reward on the training data's scale.
    pub fn denormalize(&self, normalized: f32) -> f32 {
        normalized * self.meta.reward_std + self.meta.reward_mean
    }

    /// A reward z-scored with the training data's mean and std.
    pub fn normalize(&self, reward: f32) -> f32 {
        (reward - self.meta.reward_mean) / self.meta.reward_std
    }

    /// Refuses a head trained on another CLIP than the one with `fingerprint` and `embedding_dim`.
    pub fn check_model(
        &self,
        path: &Path,
        fingerprint: &str,
        embedding_dim: usize,
    ) -> Result<(), HeadError> {
        let mismatch = |reason: String| HeadError::Mismatch {
            path: path.display().to_string(),
            reason,
        };
        if self.meta.embedding_dim != embedding_dim {
            return Err(mismatch(format!(
                "it reads {}-value embeddings but the model's have {embedding_dim}",
                self.meta.embedding_dim
            )));
        }
        if self.meta.clip_fingerprint != fingerprint {
            return Err(mismatch(format!(
                "it was trained on the CLIP with fingerprint {} but the loaded model's is {fingerprint}",
                short(&self.meta.clip_fingerprint)
            )));
        }
        Ok(())
    }

    /// The file's bytes: safetensors with the weights and metadata.
    pub fn to_bytes(&self) -> Vec<u8> {
        let (w1, b1) = (to_le_bytes(&self.w1), to_le_bytes(&self.b1));
        let (w2, b2) = (to_le_bytes(&self.w2), to_le_bytes(&[self.b2]));
        let (h, d) = (self.hidden, self.input_dim());
        let mut tensors = vec![
            ("fc1.weight".to_string(), view(&w1, vec![h, d])),
            ("fc1.bias".to_string(), view(&b1, vec![h])),
            ("fc2.weight".to_string(), view(&w2, vec![1, h])),
            ("fc2.bias".to_string(), view(&b2, vec![1])),
        ];
        let m = &self.meta;
        let mut meta = m.extra.clone();
        let attn_bytes: Vec<Vec<u8>> = match &self.pooling {
            Pooling::Mean => Vec::new(),
            Pooling::Attention(a) => a.params.iter().map(to_le_bytes).collect(),
        };
        if let Pooling::Attention(a) = &self.pooling {
            let s = &a.shape;
            for ((name, dims), bytes) in param_specs(s).into_iter().zip(&attn_bytes) {
                tensors.push((name, view(bytes, dims)));
            }
            for (k, v) in [
                ("attention_width", s.width),
                ("attention_heads", s.heads),
                ("attention_layers", s.layers),
                ("attention_ffn", s.ffn),
                ("attention_positions", s.positions),
            ] {
                meta.insert(k.to_string(), v.to_string());
            }
        }
        for (k, v) in [
            ("format", FORMAT.to_string()),
            ("num_frames", m.num_frames.to_string()),
            ("pooling", self.pooling.name().to_string()),
            ("reward_mean", m.reward_mean.to_string()),
            ("reward_std", m.reward_std.to_string()),
            ("embedding_dim", m.embedding_dim.to_string()),
            ("hidden", self.hidden.to_string()),
            ("clip_fingerprint", m.clip_fingerprint.clone()),
            ("instruction", "verbatim".to_string()),
        ] {
            meta.insert(k.to_string(), v);
        }
        safetensors::serialize(tensors, Some(meta)).expect("a head serialises")
    }

    /// Writes the head to `path` atomically (a temporary file renamed over it).
    pub fn save(&self, path: &Path) -> Result<(), HeadError> {
        crate::recipe::atomic_file::write(path, &self.to_bytes()).map_err(|source| HeadError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Reads a head file.
    pub fn load(path: &Path) -> Result<(Self, String), HeadError> {
        let bytes = std::fs::read(path).map_err(|source| HeadError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let head = Self::from_bytes(&bytes).map_err(|reason| HeadError::Malformed {
            path: path.display().to_string(),
            reason,
        })?;
        Ok((head, hex_sha256(&bytes)))
    }

    /// Parses a head from safetensors bytes; the error says what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
        let mut extra = header.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
        let mut take = |key: &str| {
            extra
                .remove(key)
                .ok_or_else(|| format!("metadata has no {key:?}"))
        };
        let format = take("format")?;
        if format != FORMAT {
            return Err(format!(
                "format is {format:?}; this server reads {FORMAT:?}"
            ));
        }
        let num = |key: &str, v: String| {
            v.parse::<f64>()
                .map_err(|_| format!("metadata {key:?} is not a number: {v:?}"))
        };
        let num_frames = num("num_frames", take("num_frames")?)? as usize;
        let pooling_name = take("pooling")?;
        if pooling_name != "mean" && pooling_name != "attention" {
            return Err(format!(
                "pooling {pooling_name:?} is unknown (this server reads \"mean\" and \"attention\")"
            ));
        }
        let reward_mean = num("reward_mean", take("reward_mean")?)? as f32;
        let reward_std = num("reward_std", take("reward_std")?)? as f32;
        if !(reward_std.is_finite() && reward_std > 0.0 && reward_mean.is_finite()) {
            return Err(format!(
                "reward_mean {reward_mean} and reward_std {reward_std} must be finite, std positive"
            ));
        }
        let embedding_dim = num("embedding_dim", take("embedding_dim")?)? as usize;
        let clip_fingerprint = take("clip_fingerprint")?;
        let tensor = |name: &str| read(&st, name);
        let pooling = if pooling_name == "attention" {
            let mut size = |key: &str| -> Result<usize, String> {
                let v = take(key)?;
                v.parse::<usize>()
                    .map_err(|_| format!("metadata {key:?} is not a count: {v:?}"))
            };
            let shape = AttentionShape {
                embedding_dim,
                width: size("attention_width")?,
                heads: size("attention_heads")?,
                layers: size("attention_layers")?,
                ffn: size("attention_ffn")?,
                positions: size("attention_positions")?,
            };
            shape.check()?;
            let mut params = Vec::new();
            for (name, dims) in param_specs(&shape) {
                let (got, values) = tensor(&name)?;
                if got != dims {
                    return Err(format!(
                        "tensor {name:?} has shape {got:?}, but the attention metadata \
                         (embedding_dim {embedding_dim}, {shape:?}) needs {dims:?}"
                    ));
                }
                params.push(values);
            }
            Pooling::Attention(AttentionPool::new(shape, params)?)
        } else {
            Pooling::Mean
        };
        let _ = extra.remove("hidden");
        let _ = extra.remove("instruction");
        let (s1, w1) = tensor("fc1.weight")?;
        let (sb1, b1) = tensor("fc1.bias")?;
        let (s2, w2) = tensor("fc2.weight")?;
        let (sb2, b2) = tensor("fc2.bias")?;
        let d = match &pooling {
            Pooling::Mean => 2 * embedding_dim,
            Pooling::Attention(a) => a.shape.width + embedding_dim,
        };
        let hidden = s1.first().copied().unwrap_or(0);
        if s1 != [hidden, d] || sb1 != [hidden] || s2 != [1, hidden] || sb2 != [1] || hidden == 0 {
            return Err(format!(
                "tensor shapes fc1.weight {s1:?}, fc1.bias {sb1:?}, fc2.weight {s2:?}, fc2.bias \
                 {sb2:?} do not form an MLP {d} -> H -> 1 for {pooling_name} pooling and \
                 embedding_dim {embedding_dim}"
            ));
        }
        let attn_values: &[Vec<f32>] = match &pooling {
            Pooling::Mean => &[],
            Pooling::Attention(a) => &a.params,
        };
        if w1
            .iter()
            .chain(&b1)
            .chain(&w2)
            .chain(&b2)
            .chain(attn_values.iter().flatten())
            .any(|x| !x.is_finite())
        {
            return Err("weights contain NaN or infinity".into());
        }
        Ok(Self {
            meta: HeadMeta {
                num_frames,
                reward_mean,
                reward_std,
                embedding_dim,
                clip_fingerprint,
                extra,
            },
            pooling,
            hidden,
            w1,
            b1,
            w2,
            b2: b2[0],
        })
    }
}

/// SHA-256 of `bytes`, hex.
pub fn hex_sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The first 12 hex digits of a fingerprint, for messages.
fn short(fingerprint: &str) -> &str {
    &fingerprint[..fingerprint.len().min(12)]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-D embedding head (input 4) with hidden 2, small enough to compute by hand.
    fn tiny() -> RewardHead {
        RewardHead {
            meta: HeadMeta {
                num_frames: 8,
                reward_mean: 0.5,
                reward_std: 0.25,
                embedding_dim: 2,
                clip_fingerprint: "abc123".into(),
                extra: HashMap::from([("seed".to_string(), "1".to_string())]),
            },
            pooling: Pooling::Mean,
            hidden: 2,
            w1: vec![1.0, -1.0, 0.5, 0.0, /* row 2 */ -2.0, 0.0, 0.0, 1.0],
            b1: vec![0.1, -0.2],
            w2: vec![2.0, 3.0],
            b2: -0.5,
        }
    }

    #[test]
    fn forward_matches_a_hand_computed_mlp() {
        let head = tiny();
        // h1 = 0.1 + 1*1 - 1*2 + 0.5*3 + 0 = 0.6; h2 = -0.2 - 2*1 + 4 = 1.8.
        // out = -0.5 + 2*0.6 + 3*1.8 = 6.1.
        assert!((head.forward(&[1.0, 2.0, 3.0, 4.0]) - 6.1).abs() < 1e-6);
        // ReLU: h1 = 0.1 - 1 = -0.9 -> 0; h2 = -0.2 + 2 = 1.8 -> 5.4 - 0.5.
        assert!((head.forward(&[0.0, 1.0, 0.0, 2.0]) - 4.9).abs() < 1e-6);
    }

    #[test]
    fn normalisation_round_trips() {
        let head = tiny();
        for r in [-1.0f32, 0.0, 0.37, 2.5] {
            assert!((head.denormalize(head.normalize(r)) - r).abs() < 1e-6);
        }
        assert_eq!(head.denormalize(1.0), 0.75);
    }

    #[test]
    fn file_round_trips_with_metadata() {
        let head = tiny();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.safetensors");
        head.save(&path).unwrap();
        let (back, sha) = RewardHead::load(&path).unwrap();
        assert_eq!(back, head);
        assert_eq!(sha.len(), 64);
        assert_eq!(sha, hex_sha256(&std::fs::read(&path).unwrap()));
    }

    #[test]
    fn malformed_files_say_what_is_wrong() {
        let err = RewardHead::from_bytes(b"not a safetensors file").unwrap_err();
        assert!(!err.is_empty());
        let mut head = tiny();
        head.meta.reward_std = 0.0;
        let err = RewardHead::from_bytes(&head.to_bytes()).unwrap_err();
        assert!(err.contains("reward_std"), "{err}");
        // The same tensors, but metadata claiming 3-value embeddings.
        let bytes = tiny().to_bytes();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let mut meta = header.metadata().clone().unwrap();
        meta.insert("embedding_dim".into(), "3".into());
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let err =
            RewardHead::from_bytes(&safetensors::serialize(st.tensors(), Some(meta)).unwrap())
                .unwrap_err();
        assert!(err.contains("do not form an MLP"), "{err}");
    }

    /// An attention head over 2-value embeddings (3 positions, width 4, 2 heads, 1 layer).
    fn tiny_attention() -> RewardHead {
        let shape = AttentionShape {
            embedding_dim: 2,
            width: 4,
            heads: 2,
            layers: 1,
            ffn: 8,
            positions: 3,
        };
        let mut k = 0.0f32;
        let params = param_specs(&shape)
            .iter()
            .map(|(_, dims)| {
                (0..dims.iter().product::<usize>())
                    .map(|_| {
                        k += 1.0;
                        (k * 0.37).sin()
                    })
                    .collect()
            })
            .collect();
        let mut head = tiny();
        head.pooling = Pooling::Attention(AttentionPool::new(shape, params).unwrap());
        head.w1 = (0..2 * 6).map(|i| (i as f32 * 0.3).cos()).collect();
        head.b1 = vec![5.0, 5.0];
        head
    }

    /// `bytes` with metadata `key` set to `value` (the tensors unchanged).
    fn with_meta(bytes: &[u8], key: &str, value: &str) -> Vec<u8> {
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        let mut meta = header.metadata().clone().unwrap();
        meta.insert(key.into(), value.into());
        let st = SafeTensors::deserialize(bytes).unwrap();
        safetensors::serialize(st.tensors(), Some(meta)).unwrap()
    }

    #[test]
    fn an_attention_head_round_trips_with_its_pooling_and_shapes() {
        let head = tiny_attention();
        assert_eq!(head.input_dim(), 6);
        let bytes = head.to_bytes();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap();
        assert_eq!(meta["pooling"], "attention");
        assert_eq!(meta["attention_positions"], "3");
        assert_eq!(meta["attention_heads"], "2");
        let back = RewardHead::from_bytes(&bytes).unwrap();
        assert_eq!(back, head);
        let frames = [[1.0f32, 0.0], [0.0, 1.0]];
        let refs: Vec<&[f32]> = frames.iter().map(|f| &f[..]).collect();
        let forward = back.score(&refs, &[1.0, 1.0]).unwrap();
        let reversed: Vec<&[f32]> = refs.iter().rev().copied().collect();
        assert_ne!(forward, back.score(&reversed, &[1.0, 1.0]).unwrap());
        assert!(back.score(&[], &[1.0, 1.0]).is_none());
    }

    #[test]
    fn a_mean_head_scores_its_mean_features() {
        let head = tiny();
        let frames = [[3.0f32, 4.0], [3.0, 4.0]];
        let refs: Vec<&[f32]> = frames.iter().map(|f| &f[..]).collect();
        let z = features(refs.iter().copied(), &[0.0, 2.0]).unwrap();
        assert_eq!(head.score(&refs, &[0.0, 2.0]), Some(head.forward(&z)));
        assert_eq!(head.input(&refs, &[0.0, 2.0]).unwrap(), z);
    }

    #[test]
    fn the_shipped_mean_head_file_loads_unchanged() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/snake-clip/heads/synth/head.safetensors");
        let (head, _) = RewardHead::load(&path).unwrap();
        assert_eq!(head.pooling, Pooling::Mean);
        assert_eq!(head.input_dim(), 2 * head.meta.embedding_dim);
        // Written back, it reads the same.
        assert_eq!(RewardHead::from_bytes(&head.to_bytes()).unwrap(), head);
    }

    #[test]
    fn unknown_pooling_and_wrong_attention_shapes_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd.safetensors");
        std::fs::write(&path, with_meta(&tiny().to_bytes(), "pooling", "max")).unwrap();
        let e = RewardHead::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("odd.safetensors") && e.contains("pooling \"max\" is unknown"),
            "{e}"
        );
        assert!(!e.contains('\n'), "{e}");
        // Metadata claiming 4 positions for a 3-position tensor.
        let bytes = with_meta(&tiny_attention().to_bytes(), "attention_positions", "4");
        std::fs::write(&path, bytes).unwrap();
        let e = RewardHead::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("odd.safetensors") && e.contains("\"attn.pos\" has shape [3, 4]"),
            "{e}"
        );
        // Attention sizes missing from the metadata are named.
        let e = RewardHead::from_bytes(&with_meta(&tiny().to_bytes(), "pooling", "attention"))
            .unwrap_err();
        assert!(e.contains("attention_width"), "{e}");
        let mut bytes = tiny_attention().to_bytes();
        bytes = with_meta(&bytes, "attention_heads", "3");
        let e = RewardHead::from_bytes(&bytes).unwrap_err();
        assert!(e.contains("multiple of its 3 heads"), "{e}");
    }

    #[test]
    fn a_head_for_another_clip_is_refused() {
        let head = tiny();
        let p = Path::new("h.safetensors");
        head.check_model(p, "abc123", 2).unwrap();
        let e = head.check_model(p, "def456", 2).unwrap_err().to_string();
        assert!(e.contains("abc123") && e.contains("def456"), "{e}");
        let e = head.check_model(p, "abc123", 512).unwrap_err().to_string();
        assert!(e.contains("512"), "{e}");
    }
}
