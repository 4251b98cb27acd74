//! A trained trajectory reward head: the RoboReward MLP, its file format and its forward pass.
//!
//! A head file is safetensors: `fc1.weight` [hidden, 2D], `fc1.bias` [hidden], `fc2.weight`
//! [1, hidden], `fc2.bias` [1] (PyTorch's `nn.Linear` layout, so the file also loads in torch),
//! plus string metadata that says how to use it: N frames, pooling, the training rewards' mean and
//! std, the embedding size and the fingerprint of the CLIP it was trained on. A head is only valid
//! with that CLIP; [`RewardHead::check_model`] refuses any other. The forward pass is plain Rust
//! over slices, shared by the server and the trainer's evaluation.

use std::collections::HashMap;
use std::path::Path;

use safetensors::SafeTensors;
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::recipe::f32_tensors::{read, to_le_bytes, view};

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
    /// How frame embeddings are pooled; only "mean" exists.
    pub pooling: String,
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

/// The MLP `[z_v ; z_l] -> Linear(2D, H) -> ReLU -> Linear(H, 1)` with its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardHead {
    /// How to use it.
    pub meta: HeadMeta,
    /// Hidden width H.
    pub hidden: usize,
    /// First layer weights, row-major [H, 2D].
    pub w1: Vec<f32>,
    /// First layer bias [H].
    pub b1: Vec<f32>,
    /// Second layer weights [H].
    pub w2: Vec<f32>,
    /// Second layer bias.
    pub b2: f32,
}

impl RewardHead {
    /// Input size of the head (two embeddings).
    pub fn input_dim(&self) -> usize {
        2 * self.meta.embedding_dim
    }

    /// The normalised reward predicted for one feature vector ([`crate::recipe::trajectory::features`]).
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
        let tensors = vec![
            ("fc1.weight", view(&w1, vec![h, d])),
            ("fc1.bias", view(&b1, vec![h])),
            ("fc2.weight", view(&w2, vec![1, h])),
            ("fc2.bias", view(&b2, vec![1])),
        ];
        let m = &self.meta;
        let mut meta = m.extra.clone();
        for (k, v) in [
            ("format", FORMAT.to_string()),
            ("num_frames", m.num_frames.to_string()),
            ("pooling", m.pooling.clone()),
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
        let pooling = take("pooling")?;
        if pooling != "mean" {
            return Err(format!("pooling {pooling:?} is unknown (only \"mean\")"));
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
        let _ = extra.remove("hidden");
        let _ = extra.remove("instruction");
        let tensor = |name: &str| read(&st, name);
        let (s1, w1) = tensor("fc1.weight")?;
        let (sb1, b1) = tensor("fc1.bias")?;
        let (s2, w2) = tensor("fc2.weight")?;
        let (sb2, b2) = tensor("fc2.bias")?;
        let d = 2 * embedding_dim;
        let hidden = s1.first().copied().unwrap_or(0);
        if s1 != [hidden, d] || sb1 != [hidden] || s2 != [1, hidden] || sb2 != [1] || hidden == 0 {
            return Err(format!(
                "tensor shapes fc1.weight {s1:?}, fc1.bias {sb1:?}, fc2.weight {s2:?}, fc2.bias \
                 {sb2:?} do not form an MLP {d} -> H -> 1 for embedding_dim {embedding_dim}"
            ));
        }
        if w1
            .iter()
            .chain(&b1)
            .chain(&w2)
            .chain(&b2)
            .any(|x| !x.is_finite())
        {
            return Err("weights contain NaN or infinity".into());
        }
        Ok(Self {
            meta: HeadMeta {
                num_frames,
                pooling,
                reward_mean,
                reward_std,
                embedding_dim,
                clip_fingerprint,
                extra,
            },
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
                pooling: "mean".into(),
                reward_mean: 0.5,
                reward_std: 0.25,
                embedding_dim: 2,
                clip_fingerprint: "abc123".into(),
                extra: HashMap::from([("seed".to_string(), "1".to_string())]),
            },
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
