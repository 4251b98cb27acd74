//! API keys: every RPC but health must carry `authorization: Bearer <key>`.
//!
//! Reward servers sit on shared training clusters, so a port that answers anyone is not enough.
//! `--api-key-file` names a file of keys, one a line (`#` starts a comment). Keys are kept only as
//! SHA-256 digests and compared in constant time (`subtle`), each against every known key, so
//! neither the length nor the position of a key leaks through timing. The file is re-read when it
//! changes (rotation without a restart); a file that cannot be used is logged and the old keys
//! stay. Keys never appear in logs or error messages.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use http::HeaderMap;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use thiserror::Error;

use crate::error::StartupError;

/// Why a request was refused.
#[derive(Debug, Error, Clone, Copy, PartialEq, Eq)]
pub enum AuthError {
    /// No `authorization: Bearer` metadata.
    #[error("this server requires an API key: send `authorization: Bearer <key>` metadata")]
    Missing,
    /// A key that is not in the key file.
    #[error("the API key is not valid")]
    Invalid,
}

impl AuthError {
    /// The metric label of this refusal.
    pub fn label(self) -> &'static str {
        match self {
            Self::Missing => "missing",
            Self::Invalid => "invalid",
        }
    }
}

/// The keys of one read of the key file, as digests.
struct KeySet {
    digests: Vec<[u8; 32]>,
    /// Size and modification time of the file when it was read.
    stamp: Option<(u64, SystemTime)>,
}

/// The API keys in force, reloadable.
pub struct ApiKeys {
    path: PathBuf,
    current: RwLock<Arc<KeySet>>,
}

impl std::fmt::Debug for ApiKeys {
    /// The file and the number of keys, never the keys.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApiKeys")
            .field("path", &self.path)
            .field("keys", &self.len())
            .finish()
    }
}

fn digest(key: &[u8]) -> [u8; 32] {
    Sha256::digest(key).into()
}

fn stamp(path: &Path) -> Option<(u64, SystemTime)> {
    let meta = std::fs::metadata(path).ok()?;
    Some((meta.len(), meta.modified().ok()?))
}

/// Reads a key file: one key a line, blank lines and `#` comments ignored.
fn read_keys(path: &Path) -> Result<KeySet, String> {
    let stamp = stamp(path);
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    let mut digests = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let key = line.split('#').next().unwrap_or_default().trim();
        if key.is_empty() {
            continue;
        }
        if key.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(format!(
                "line {} holds a key with whitespace or control characters",
                n + 1
            ));
        }
        digests.push(digest(key.as_bytes()));
    }
    if digests.is_empty() {
        return Err("holds no keys".into());
    }
    Ok(KeySet { digests, stamp })
}

impl ApiKeys {
    /// Loads the key file at `path`; a missing, unreadable or empty file is a start-up error.
    pub fn load(path: &Path) -> Result<Self, StartupError> {
        let keys = read_keys(path).map_err(|e| {
            StartupError::Serve(format!(
                "API key file {} cannot be used: {e}",
                path.display()
            ))
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            current: RwLock::new(Arc::new(keys)),
        })
    }

    /// Number of keys in force.
    pub fn len(&self) -> usize {
        self.keys().digests.len()
    }

    fn keys(&self) -> Arc<KeySet> {
        self.current
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Re-reads the file if its size or modification time changed. Returns whether new keys are
    /// in force; a file that cannot be used is logged and the old keys kept.
    pub fn reload_if_changed(&self) -> bool {
        let now = stamp(&self.path);
        if now.is_some() && now == self.keys().stamp {
            return false;
        }
        match read_keys(&self.path) {
            Ok(keys) => {
                let count = keys.digests.len();
                *self.current.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(keys);
                metrics::counter!("reward_api_key_reloads_total", "result" => "ok").increment(1);
                tracing::info!(file = %self.path.display(), keys = count, "API keys reloaded");
                true
            }
            Err(e) => {
                metrics::counter!("reward_api_key_reloads_total", "result" => "error").increment(1);
                tracing::error!(file = %self.path.display(), error = %e,
                    "API key file changed but cannot be used; keeping the old keys");
                false
            }
        }
    }

    /// Checks the request's `authorization` metadata.
    pub fn check(&self, headers: &HeaderMap) -> Result<(), AuthError> {
        let value = headers
            .get(http::header::AUTHORIZATION)
            .ok_or(AuthError::Missing)?;
        let token = value
            .as_bytes()
            .strip_prefix(b"Bearer ")
            .ok_or(AuthError::Missing)?;
        let offered = digest(token);
        // Compare with every key, without stopping at a match.
        let found = self
            .keys()
            .digests
            .iter()
            .fold(subtle::Choice::from(0), |acc, known| {
                acc | known.ct_eq(&offered)
            });
        if bool::from(found) {
            Ok(())
        } else {
            Err(AuthError::Invalid)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(value: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(http::header::AUTHORIZATION, value.parse().unwrap());
        h
    }

    #[test]
    fn keys_are_read_with_comments_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        std::fs::write(&path, "# team A\nalpha-123\n\n  beta-456  # team B\n").unwrap();
        let keys = ApiKeys::load(&path).unwrap();
        assert_eq!(keys.len(), 2);
        assert_eq!(keys.check(&headers("Bearer alpha-123")), Ok(()));
        assert_eq!(keys.check(&headers("Bearer beta-456")), Ok(()));
        assert_eq!(
            keys.check(&headers("Bearer alpha-12")),
            Err(AuthError::Invalid)
        );
        assert_eq!(keys.check(&headers("alpha-123")), Err(AuthError::Missing));
        assert_eq!(keys.check(&HeaderMap::new()), Err(AuthError::Missing));
    }

    #[test]
    fn a_changed_file_rotates_keys_and_a_broken_one_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        std::fs::write(&path, "old-key\n").unwrap();
        let keys = ApiKeys::load(&path).unwrap();
        std::fs::write(&path, "new-key-longer\n").unwrap();
        assert!(keys.reload_if_changed());
        assert_eq!(keys.check(&headers("Bearer new-key-longer")), Ok(()));
        assert_eq!(
            keys.check(&headers("Bearer old-key")),
            Err(AuthError::Invalid)
        );
        std::fs::write(&path, "# none\n").unwrap();
        assert!(!keys.reload_if_changed());
        assert_eq!(keys.check(&headers("Bearer new-key-longer")), Ok(()));
    }

    #[test]
    fn unusable_files_are_refused_at_start() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        assert!(ApiKeys::load(&path).is_err());
        std::fs::write(&path, "\n# only comments\n").unwrap();
        let err = ApiKeys::load(&path).err().unwrap().to_string();
        assert!(err.contains("no keys"), "{err}");
        std::fs::write(&path, "two words\n").unwrap();
        assert!(ApiKeys::load(&path).is_err());
    }
}
