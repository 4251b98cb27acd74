//! Learned prompts: goal embeddings tuned CoOp-style, served by name (`--prompt NAME=PATH`).
//!
//! CLIP Snake's third way to turn a goal into a reward is prompt tuning: context vectors learned
//! so that the text embedding of `[V]_1 ... [V]_M [GOAL]` matches reference pictures of the goal
//! (`tools/tune_prompt.py`). The server needs only the result, the normalised text embedding,
//! and the fingerprint of the CLIP it was tuned on; the context vectors travel in the file so the
//! prompt can be tuned further. Files are a [`Registry`] like heads: fingerprint-checked at start
//! and reloaded when they change.

use std::path::{Path, PathBuf};

use safetensors::SafeTensors;

use crate::recipe::f32_tensors::read;
use crate::recipe::head::hex_sha256;
use crate::recipe::registry::{Entry, Registry};

/// The `format` metadata value of learned-prompt files this version reads.
pub(crate) const FORMAT: &str = "reward-server learned prompt v1";

/// A learned prompt as loaded from its file.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LearnedPrompt {
    /// The tuned prompt's text embedding, L2-normalised on load.
    pub embedding: Vec<f32>,
    /// The goal text the context vectors precede.
    pub goal: String,
    /// Number of learned context vectors (M).
    pub context_vectors: usize,
    /// Reference images it was tuned on (K).
    pub references: usize,
    /// Fingerprint of the CLIP it was tuned on.
    pub clip_fingerprint: String,
    /// SHA-256 of the file, hex.
    pub sha256: String,
}

impl LearnedPrompt {
    /// Parses a learned-prompt file's bytes; the error says what is wrong.
    pub(crate) fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |key: &str| {
            meta.get(key)
                .cloned()
                .ok_or_else(|| format!("metadata has no {key:?}"))
        };
        let number = |key: &str| -> Result<usize, String> {
            let v = get(key)?;
            v.parse()
                .map_err(|_| format!("metadata {key:?} is not a whole number: {v:?}"))
        };
        let format = get("format")?;
        if format != FORMAT {
            return Err(format!(
                "format is {format:?}; this server reads {FORMAT:?}"
            ));
        }
        let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
        let (shape, mut embedding) = read(&st, "embedding")?;
        if shape.len() != 1 || embedding.is_empty() {
            return Err(format!(
                "tensor \"embedding\" has shape {shape:?}; it must be one vector"
            ));
        }
        if !embedding.iter().all(|x| x.is_finite()) {
            return Err("tensor \"embedding\" holds NaN or infinite values".into());
        }
        let norm = embedding.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm == 0.0 {
            return Err("tensor \"embedding\" is all zeros".into());
        }
        embedding.iter_mut().for_each(|x| *x /= norm);
        Ok(Self {
            embedding,
            goal: get("goal")?,
            context_vectors: number("m")?,
            references: number("k")?,
            clip_fingerprint: get("clip_fingerprint")?,
            sha256: hex_sha256(bytes),
        })
    }
}

impl Entry for LearnedPrompt {
    const FLAG: &'static str = "--prompt";
    const NOUN: &'static str = "prompt";
    const PLURAL: &'static str = "learned prompts";
    const RELOADS: &'static str = "reward_prompt_reloads_total";
    const NOT_FOUND: &'static str = "UNKNOWN_PROMPT";

    fn load(path: &Path, fingerprint: &str, embedding_dim: usize) -> Result<Self, String> {
        let bytes =
            std::fs::read(path).map_err(|e| format!("prompt file {}: {e}", path.display()))?;
        let prompt = Self::from_bytes(&bytes)
            .map_err(|e| format!("prompt file {} is malformed: {e}", path.display()))?;
        if prompt.embedding.len() != embedding_dim {
            return Err(format!(
                "prompt file {} holds a {}-value embedding but the model's have {embedding_dim}",
                path.display(),
                prompt.embedding.len()
            ));
        }
        if prompt.clip_fingerprint != fingerprint {
            return Err(format!(
                "prompt file {} was tuned on the CLIP with fingerprint {} but the loaded model's is {fingerprint}",
                path.display(),
                prompt.clip_fingerprint
            ));
        }
        Ok(prompt)
    }

    fn sha256(&self) -> &str {
        &self.sha256
    }
}

/// The named learned prompts.
pub(crate) type Prompts = Registry<LearnedPrompt>;

/// Parses a `--prompt NAME=PATH` argument.
pub fn parse_spec(spec: &str) -> Result<(String, PathBuf), String> {
    crate::recipe::registry::parse_spec("--prompt", spec)
}

/// The bytes of a learned-prompt file: what `tools/tune_prompt.py` writes (tests and tools).
pub fn to_bytes(
    embedding: &[f32],
    context: (&[f32], usize),
    goal: &str,
    references: usize,
    clip_fingerprint: &str,
) -> Vec<u8> {
    use crate::recipe::f32_tensors::{to_le_bytes, view};
    let (values, m) = context;
    let (e, c) = (to_le_bytes(embedding), to_le_bytes(values));
    let width = values.len().checked_div(m).unwrap_or(0);
    let meta = [
        ("format", FORMAT.to_string()),
        ("goal", goal.to_string()),
        ("m", m.to_string()),
        ("k", references.to_string()),
        ("clip_fingerprint", clip_fingerprint.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    safetensors::serialize(
        [
            ("embedding", view(&e, vec![embedding.len()])),
            ("context", view(&c, vec![m, width])),
        ],
        Some(meta),
    )
    .expect("f32 tensors serialize")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_prompt_file_round_trips_normalised_and_bad_ones_are_named() {
        let bytes = to_bytes(&[3.0, 4.0], (&[0.5; 6], 3), "a green L", 10, "fp");
        let p = LearnedPrompt::from_bytes(&bytes).unwrap();
        assert_eq!(p.embedding, vec![0.6, 0.8]);
        assert_eq!(
            (p.goal.as_str(), p.context_vectors, p.references),
            ("a green L", 3, 10)
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        std::fs::write(&path, &bytes).unwrap();
        assert!(LearnedPrompt::load(&path, "fp", 2).is_ok());
        let e = LearnedPrompt::load(&path, "other", 2).unwrap_err();
        assert!(e.contains("fingerprint fp") && e.contains("other"), "{e}");
        let e = LearnedPrompt::load(&path, "fp", 512).unwrap_err();
        assert!(e.contains("2-value") && e.contains("512"), "{e}");
        let zeros = to_bytes(&[0.0, 0.0], (&[], 0), "g", 1, "fp");
        assert!(
            LearnedPrompt::from_bytes(&zeros)
                .unwrap_err()
                .contains("all zeros")
        );
        assert!(LearnedPrompt::from_bytes(b"nonsense").is_err());
    }
}
