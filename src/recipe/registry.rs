//! Named files a server serves (reward heads, learned prompts), reloaded when they change.
//!
//! Each entry lives behind its own lock as an `Arc`: a request clones the `Arc` once and finishes
//! on that entry even if a reload swaps in a new one meanwhile. Reloading polls each file's size
//! and modification time (cheap, and it works the same for files replaced by rename, edited in
//! place, or swapped through a symlink as Kubernetes ConfigMaps are). A new file is used only if
//! it parses and matches the loaded CLIP; otherwise the old entry stays and the error is logged
//! and counted, so a half-copied or wrong file never takes an entry down.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::SystemTime;

use crate::error::{ServiceError, StartupError};

/// A kind of file a [`Registry`] serves: how to load one, and how to name it to users.
pub(crate) trait Entry: Send + Sync + Sized + 'static {
    /// The flag that names these files, e.g. "--head".
    const FLAG: &'static str;
    /// What one is called in messages, e.g. "head".
    const NOUN: &'static str;
    /// What the server has, in messages, e.g. "reward heads".
    const PLURAL: &'static str;
    /// The reload counter, labelled by [`Entry::NOUN`] and `result`.
    const RELOADS: &'static str;
    /// The `ErrorInfo` reason of a name that is not served, e.g. `UNKNOWN_HEAD`.
    const NOT_FOUND: &'static str;

    /// Loads `path` and checks it against the served CLIP (fingerprint, embedding size).
    fn load(path: &Path, fingerprint: &str, embedding_dim: usize) -> Result<Self, String>;

    /// SHA-256 of the file it came from, hex: an unchanged file is not swapped.
    fn sha256(&self) -> &str;
}

/// What a file looked like when it was last read.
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

struct Slot<T> {
    path: PathBuf,
    current: RwLock<Arc<T>>,
    seen: Mutex<Option<Stamp>>,
}

/// The named entries, each swappable on its own.
pub(crate) struct Registry<T> {
    slots: BTreeMap<String, Slot<T>>,
    fingerprint: String,
    embedding_dim: usize,
}

/// Parses a `NAME=PATH` argument of `flag`.
pub(crate) fn parse_spec(flag: &str, spec: &str) -> Result<(String, PathBuf), String> {
    let (name, path) = spec
        .split_once('=')
        .ok_or_else(|| format!("{flag} {spec:?} is not NAME=PATH"))?;
    let name = name.trim();
    if name.is_empty() || path.is_empty() {
        return Err(format!(
            "{flag} {spec:?} needs a name and a path: NAME=PATH"
        ));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        return Err(format!(
            "{flag} name {name:?} may only hold letters, digits, '-', '_' and '.'"
        ));
    }
    Ok((name.to_string(), PathBuf::from(path)))
}

impl<T: Entry> Registry<T> {
    /// Loads every `(name, path)`, refusing files that do not match the model.
    pub(crate) fn load(
        specs: &[(String, PathBuf)],
        fingerprint: &str,
        embedding_dim: usize,
    ) -> Result<Self, StartupError> {
        let mut slots = BTreeMap::new();
        for (name, path) in specs {
            if slots.contains_key(name) {
                return Err(StartupError::Serve(format!(
                    "{} {name} is given twice; each {} needs its own name",
                    T::FLAG,
                    T::NOUN
                )));
            }
            let seen = stamp(path);
            let loaded = T::load(path, fingerprint, embedding_dim)
                .map_err(|e| StartupError::Serve(format!("cannot load {} {name}: {e}", T::NOUN)))?;
            // Export the reload counters from the start, so dashboards see 0, not "no data".
            for result in ["ok", "error"] {
                metrics::counter!(T::RELOADS, T::NOUN => name.clone(), "result" => result)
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

    /// The entry called `name`; an empty name picks the only one when there is exactly one.
    pub(crate) fn get(&self, name: &str) -> Result<(String, Arc<T>), ServiceError> {
        let known = || self.slots.keys().cloned().collect::<Vec<_>>().join(", ");
        let none = || {
            format!(
                "this server has no {}: start it with {} NAME=PATH",
                T::PLURAL,
                T::FLAG
            )
        };
        let (name, slot) = if name.is_empty() {
            match self.slots.len() {
                1 => self.slots.iter().next().expect("one entry"),
                0 => return Err(ServiceError::not_found(T::NOT_FOUND, none())),
                _ => {
                    return Err(ServiceError::invalid(format!(
                        "{} is empty but the server has several {}; name one of: {}",
                        T::NOUN,
                        T::PLURAL,
                        known()
                    )));
                }
            }
        } else {
            match self.slots.get_key_value(name) {
                Some(found) => found,
                None if self.slots.is_empty() => {
                    return Err(ServiceError::not_found(
                        T::NOT_FOUND,
                        format!(
                            "no {} named {}: {}",
                            T::NOUN,
                            crate::error::quoted(name),
                            none()
                        ),
                    ));
                }
                None => {
                    return Err(ServiceError::not_found(
                        T::NOT_FOUND,
                        format!(
                            "no {} named {}; loaded {}: {}",
                            T::NOUN,
                            crate::error::quoted(name),
                            T::PLURAL,
                            known()
                        ),
                    ));
                }
            }
        };
        let entry = slot.current.read().expect("entry lock").clone();
        Ok((name.clone(), entry))
    }

    /// Every entry with its path, in name order.
    pub(crate) fn list(&self) -> Vec<(String, PathBuf, Arc<T>)> {
        self.slots
            .iter()
            .map(|(name, slot)| {
                let entry = slot.current.read().expect("entry lock").clone();
                (name.clone(), slot.path.clone(), entry)
            })
            .collect()
    }

    /// Reloads every entry whose file changed since it was last read; returns how many were
    /// swapped.
    ///
    /// A file that cannot be read, parsed or matched keeps the old entry; it is tried again when
    /// the file changes again.
    pub(crate) fn reload_changed(&self) -> usize {
        let mut swapped = 0;
        for (name, slot) in &self.slots {
            let now = stamp(&slot.path);
            let mut seen = slot.seen.lock().expect("stamp lock");
            if now == *seen || now.is_none() {
                continue;
            }
            *seen = now;
            drop(seen);
            match T::load(&slot.path, &self.fingerprint, self.embedding_dim) {
                Ok(loaded) => {
                    let mut current = slot.current.write().expect("entry lock");
                    if current.sha256() == loaded.sha256() {
                        continue;
                    }
                    tracing::info!(kind = T::NOUN, name = %name, sha256 = %loaded.sha256(), "reloaded");
                    *current = Arc::new(loaded);
                    swapped += 1;
                    metrics::counter!(T::RELOADS, T::NOUN => name.clone(), "result" => "ok")
                        .increment(1);
                }
                Err(e) => {
                    tracing::error!(kind = T::NOUN, name = %name, error = %e, "file changed but cannot be used; keeping the old one");
                    metrics::counter!(T::RELOADS, T::NOUN => name.clone(), "result" => "error")
                        .increment(1);
                }
            }
        }
        swapped
    }

    /// Whether nothing is loaded.
    pub(crate) fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }
}
