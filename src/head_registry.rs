//! The reward heads a server serves, by name, reloaded when their files change.
//!
//! Each head lives behind its own lock as an `Arc`: a request clones the `Arc` once and finishes
//! on that head even if a reload swaps in a new one meanwhile. Reloading polls each file's size
//! and modification time (cheap, and it works the same for files replaced by rename, edited in
//! place, or swapped through a symlink as Kubernetes ConfigMaps are). A new file is used only if
//! it parses and matches the loaded CLIP; otherwise the old head stays and the error is logged and
//! counted, so a half-copied or wrong file never takes a head down.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::SystemTime;

use crate::error::{ServiceError, StartupError};
use crate::head::{HeadError, RewardHead};

/// A head as loaded from its file.
#[derive(Debug, Clone)]
pub struct LoadedHead {
    /// The head itself.
    pub head: RewardHead,
    /// SHA-256 of the file it came from, hex.
    pub sha256: String,
}

/// What a head file looked like when it was last read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    modified: Option<SystemTime>,
    len: u64,
}

fn stamp(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    Some(Stamp {
        modified: m.modified().ok(),
        len: m.len(),
    })
}

struct Slot {
    path: PathBuf,
    current: RwLock<Arc<LoadedHead>>,
    seen: Mutex<Option<Stamp>>,
}

/// The named heads, each swappable on its own.
pub struct Heads {
    slots: BTreeMap<String, Slot>,
    fingerprint: String,
    embedding_dim: usize,
}

/// Parses a `NAME=PATH` head argument.
pub fn parse_spec(spec: &str) -> Result<(String, PathBuf), String> {
    let (name, path) = spec
        .split_once('=')
        .ok_or_else(|| format!("--head {spec:?} is not NAME=PATH"))?;
    let name = name.trim();
    if name.is_empty() || path.is_empty() {
        return Err(format!(
            "--head {spec:?} needs a name and a path: NAME=PATH"
        ));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        return Err(format!(
            "head name {name:?} may only hold letters, digits, '-', '_' and '.'"
        ));
    }
    Ok((name.to_string(), PathBuf::from(path)))
}

fn load_checked(path: &Path, fingerprint: &str, dim: usize) -> Result<LoadedHead, HeadError> {
    let (head, sha256) = RewardHead::load(path)?;
    head.check_model(path, fingerprint, dim)?;
    Ok(LoadedHead { head, sha256 })
}

impl Heads {
    /// Loads every `(name, path)`, refusing heads that do not match the model.
    pub fn load(
        specs: &[(String, PathBuf)],
        fingerprint: &str,
        embedding_dim: usize,
    ) -> Result<Self, StartupError> {
        let mut slots = BTreeMap::new();
        for (name, path) in specs {
            if slots.contains_key(name) {
                return Err(StartupError::Serve(format!(
                    "--head {name} is given twice; each head needs its own name"
                )));
            }
            let seen = stamp(path);
            let loaded = load_checked(path, fingerprint, embedding_dim)
                .map_err(|e| StartupError::Serve(format!("cannot load head {name}: {e}")))?;
            // Export the reload counters from the start, so dashboards see 0, not "no data".
            for result in ["ok", "error"] {
                metrics::counter!("reward_head_reloads_total", "head" => name.clone(), "result" => result)
                    .increment(0);
            }
            slots.insert(
                name.clone(),
                Slot {
                    path: path.clone(),
                    current: RwLock::new(Arc::new(loaded)),
                    seen: Mutex::new(seen),
                },
            );
        }
        Ok(Self {
            slots,
            fingerprint: fingerprint.to_string(),
            embedding_dim,
        })
    }

    /// The head called `name`; an empty name picks the only head when there is exactly one.
    pub fn get(&self, name: &str) -> Result<(String, Arc<LoadedHead>), ServiceError> {
        let known = || self.slots.keys().cloned().collect::<Vec<_>>().join(", ");
        let (name, slot) = if name.is_empty() {
            match self.slots.len() {
                1 => self.slots.iter().next().expect("one head"),
                0 => {
                    return Err(ServiceError::NotFound(
                        "this server has no reward heads: start it with --head NAME=PATH".into(),
                    ));
                }
                _ => {
                    return Err(ServiceError::invalid(format!(
                        "head is empty but the server has several heads; name one of: {}",
                        known()
                    )));
                }
            }
        } else {
            match self.slots.get_key_value(name) {
                Some(found) => found,
                None if self.slots.is_empty() => {
                    return Err(ServiceError::NotFound(format!(
                        "no head named {}: this server has no reward heads (start it with \
                         --head NAME=PATH)",
                        crate::error::quoted(name)
                    )));
                }
                None => {
                    return Err(ServiceError::NotFound(format!(
                        "no head named {}; loaded heads: {}",
                        crate::error::quoted(name),
                        known()
                    )));
                }
            }
        };
        let head = slot.current.read().expect("head lock").clone();
        Ok((name.clone(), head))
    }

    /// Every head with its path, in name order.
    pub fn list(&self) -> Vec<(String, PathBuf, Arc<LoadedHead>)> {
        self.slots
            .iter()
            .map(|(name, slot)| {
                let head = slot.current.read().expect("head lock").clone();
                (name.clone(), slot.path.clone(), head)
            })
            .collect()
    }

    /// Reloads every head whose file changed since it was last read; returns how many were swapped.
    ///
    /// A file that cannot be read, parsed or matched keeps the old head; it is tried again when
    /// the file changes again.
    pub fn reload_changed(&self) -> usize {
        let mut swapped = 0;
        for (name, slot) in &self.slots {
            let now = stamp(&slot.path);
            let mut seen = slot.seen.lock().expect("stamp lock");
            if now == *seen || now.is_none() {
                continue;
            }
            *seen = now;
            drop(seen);
            match load_checked(&slot.path, &self.fingerprint, self.embedding_dim) {
                Ok(loaded) => {
                    let mut current = slot.current.write().expect("head lock");
                    if current.sha256 == loaded.sha256 {
                        continue;
                    }
                    tracing::info!(head = %name, sha256 = %loaded.sha256, "head reloaded");
                    *current = Arc::new(loaded);
                    swapped += 1;
                    metrics::counter!("reward_head_reloads_total", "head" => name.clone(), "result" => "ok")
                        .increment(1);
                }
                Err(e) => {
                    tracing::error!(head = %name, error = %e, "head file changed but cannot be used; keeping the old head");
                    metrics::counter!("reward_head_reloads_total", "head" => name.clone(), "result" => "error")
                        .increment(1);
                }
            }
        }
        swapped
    }

    /// Whether any head is loaded.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::head::HeadMeta;

    fn head(b2: f32, fingerprint: &str) -> RewardHead {
        RewardHead {
            meta: HeadMeta {
                num_frames: 8,
                pooling: "mean".into(),
                reward_mean: 0.0,
                reward_std: 1.0,
                embedding_dim: 1,
                clip_fingerprint: fingerprint.into(),
                extra: Default::default(),
            },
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
        assert!(matches!(e, ServiceError::NotFound(_)) && e.to_string().contains("a"));
        let two =
            Heads::load(&[("a".into(), p.clone()), ("b".into(), p.clone())], "fp", 1).unwrap();
        assert!(matches!(two.get(""), Err(ServiceError::InvalidArgument(_))));
        assert!(matches!(
            Heads::load(&[], "fp", 1).unwrap().get(""),
            Err(ServiceError::NotFound(_))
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
