//! The reward heads a server serves, by name, reloaded when their files change (a
//! [`Registry`] of [`LoadedHead`]s).

use std::path::{Path, PathBuf};

use crate::recipe::head::RewardHead;
use crate::recipe::registry::Entry;
pub(crate) use crate::recipe::registry::Registry;

/// A head as loaded from its file.
#[derive(Debug, Clone)]
pub(crate) struct LoadedHead {
    /// The head itself.
    pub head: RewardHead,
    /// SHA-256 of the file it came from, hex.
    pub sha256: String,
}

impl Entry for LoadedHead {
    const FLAG: &'static str = "--head";
    const NOUN: &'static str = "head";
    const PLURAL: &'static str = "reward heads";
    const RELOADS: &'static str = "reward_head_reloads_total";
    const NOT_FOUND: &'static str = "UNKNOWN_HEAD";

    fn load(path: &Path, fingerprint: &str, embedding_dim: usize) -> Result<Self, String> {
        let (head, sha256) = RewardHead::load(path).map_err(|e| e.to_string())?;
        head.check_model(path, fingerprint, embedding_dim)
            .map_err(|e| e.to_string())?;
        Ok(Self { head, sha256 })
    }

    fn sha256(&self) -> &str {
        &self.sha256
    }
}

/// The named reward heads.
pub(crate) type Heads = Registry<LoadedHead>;

/// Parses a `--head NAME=PATH` argument.
pub fn parse_spec(spec: &str) -> Result<(String, PathBuf), String> {
    crate::recipe::registry::parse_spec("--head", spec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ServiceError;
    use crate::recipe::head::{HeadMeta, Pooling};

    fn head(b2: f32, fingerprint: &str) -> RewardHead {
        RewardHead {
            meta: HeadMeta {
                num_frames: 8,
                reward_mean: 0.0,
                reward_std: 1.0,
                embedding_dim: 1,
                clip_fingerprint: fingerprint.into(),
                extra: Default::default(),
            },
            pooling: Pooling::Mean,
            hidden: 1,
            w1: vec![1.0, 1.0],
            b1: vec![0.0],
            w2: vec![1.0],
            b2,
        }
    }

    #[test]
    fn specs_parse_and_bad_ones_are_named() {
        assert_eq!(
            parse_spec("snake=models/h.safetensors").unwrap(),
            ("snake".to_string(), PathBuf::from("models/h.safetensors"))
        );
        assert!(parse_spec("nopath").unwrap_err().contains("NAME=PATH"));
        assert!(parse_spec("=x").unwrap_err().contains("name"));
        assert!(parse_spec("a b=x").unwrap_err().contains("letters"));
    }

    #[test]
    fn lookup_by_name_and_the_single_head_default() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.safetensors");
        head(0.5, "fp").save(&p).unwrap();
        let heads = Heads::load(&[("a".into(), p.clone())], "fp", 1).unwrap();
        assert_eq!(heads.get("").unwrap().0, "a");
        assert_eq!(heads.get("a").unwrap().1.head.b2, 0.5);
        let e = heads.get("b").unwrap_err();
        assert!(matches!(e, ServiceError::NotFound { .. }) && e.to_string().contains("a"));
        let two =
            Heads::load(&[("a".into(), p.clone()), ("b".into(), p.clone())], "fp", 1).unwrap();
        assert!(matches!(
            two.get(""),
            Err(ServiceError::InvalidArgument { .. })
        ));
        assert!(matches!(
            Heads::load(&[], "fp", 1).unwrap().get(""),
            Err(ServiceError::NotFound { .. })
        ));
        let dup = Heads::load(&[("a".into(), p.clone()), ("a".into(), p)], "fp", 1);
        assert!(dup.is_err());
    }

    #[test]
    fn a_mismatched_head_is_refused_at_load() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.safetensors");
        head(0.5, "other").save(&p).unwrap();
        let e = Heads::load(&[("a".into(), p)], "fp", 1).err().unwrap();
        assert!(e.to_string().contains("does not match"), "{e}");
    }

    #[test]
    fn changed_files_swap_in_and_bad_ones_keep_the_old_head() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.safetensors");
        head(0.5, "fp").save(&p).unwrap();
        let heads = Heads::load(&[("a".into(), p.clone())], "fp", 1).unwrap();
        let before = heads.get("a").unwrap().1;
        assert_eq!(heads.reload_changed(), 0);

        head(1.5, "fp").save(&p).unwrap();
        // Modification times can be coarse; a different length is also a change.
        let mut bigger = head(1.5, "fp");
        bigger.meta.extra.insert("note".into(), "v2".into());
        bigger.save(&p).unwrap();
        assert_eq!(heads.reload_changed(), 1);
        assert_eq!(heads.get("a").unwrap().1.head.b2, 1.5);
        // The request that held the old head still has it.
        assert_eq!(before.head.b2, 0.5);

        std::fs::write(&p, b"half a file").unwrap();
        assert_eq!(heads.reload_changed(), 0);
        assert_eq!(heads.get("a").unwrap().1.head.b2, 1.5);
        let mut wrong = head(9.0, "other");
        wrong.meta.extra.insert("pad".into(), "x".repeat(40));
        wrong.save(&p).unwrap();
        assert_eq!(heads.reload_changed(), 0);
        assert_eq!(heads.get("a").unwrap().1.head.b2, 1.5);
    }
}
