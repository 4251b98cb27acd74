//! API keys: every RPC but health must carry `authorization: Bearer <key>`.
//!
//! Reward servers sit on shared training clusters, so a port that answers anyone is not enough.
//! `--api-key-file` names a file of keys, one a line (`#` starts a comment). Keys are kept only as
//! SHA-256 digests and compared in constant time (`subtle`), each against every known key, so
//! neither the length nor the position of a key leaks through timing. The file is re-read when it
//! changes (rotation without a restart); a file that cannot be used is logged and the old keys
//! stay. Keys never appear in logs or error messages.
//!
//! Each key belongs to a tenant ([`crate::tenancy`]): a line is
//! `<key> [tenant=<name>] [weight=<w>] [images-per-second=<r>] [max-concurrent=<n>]`. A bare key
//! is its own tenant, `key-` and the first 8 hex digits of its SHA-256. Several keys may share a
//! tenant (rotation), and must then agree on its policy.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use http::HeaderMap;
use sha2::{Digest, Sha256};
use subtle::{ConditionallySelectable, ConstantTimeEq};
use thiserror::Error;

use crate::error::StartupError;
use crate::tenancy::tenant::{TenantPolicy, check_name};

/// Why a request was refused.
#[derive(Debug, Error, Clone, Copy, PartialEq, Eq)]
pub(crate) enum AuthError {
    /// No `authorization: Bearer` metadata.
    #[error("this server requires an API key: send `authorization: Bearer <key>` metadata")]
    Missing,
    /// A key that is not in the key file.
    #[error("the API key is not valid")]
    Invalid,
}

impl AuthError {
    /// The metric label of this refusal.
    pub(crate) fn label(self) -> &'static str {
        match self {
            Self::Missing => "missing",
            Self::Invalid => "invalid",
        }
    }
}

/// The keys of one read of the key file, as digests, with their tenants.
struct KeySet {
    digests: Vec<[u8; 32]>,
    /// The tenant of each key, by index into `policies`.
    tenant_of: Vec<usize>,
    /// Each tenant's name and policy, in file order.
    policies: Vec<(String, TenantPolicy)>,
    /// Size and modification time of the file when it was read.
    stamp: Option<(u64, SystemTime)>,
}

/// The API keys in force, reloadable.
pub(crate) struct ApiKeys {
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

/// The tenant of a bare key: `key-` and the first 8 hex digits of its SHA-256.
fn bare_tenant(digest: &[u8; 32]) -> String {
    let hex: String = digest[..4].iter().map(|b| format!("{b:02x}")).collect();
    format!("key-{hex}")
}

/// Reads one line's options into a tenant name (if given) and policy.
fn read_options<'a>(
    words: impl Iterator<Item = &'a str>,
) -> Result<(Option<String>, TenantPolicy), String> {
    let mut name = None;
    let mut policy = TenantPolicy::default();
    for word in words {
        let (key, value) = word
            .split_once('=')
            .ok_or_else(|| format!("{word:?} is not an option of the form name=value"))?;
        let positive = |what: &str| -> Result<u32, String> {
            value
                .parse::<u32>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| format!("{what}={value:?} is not a whole number from 1"))
        };
        match key {
            "tenant" => {
                check_name(value)?;
                name = Some(value.to_string());
            }
            "weight" => {
                let w = positive("weight")?;
                if w > 1000 {
                    return Err(format!("weight={w} is more than 1000"));
                }
                policy.weight = w;
            }
            "images-per-second" => {
                policy.images_per_second = std::num::NonZeroU32::new(positive("images-per-second")?)
            }
            "max-concurrent" => policy.max_concurrent = Some(positive("max-concurrent")? as usize),
            other => {
                return Err(format!(
                    "unknown option {other:?}; use tenant=, weight=, images-per-second= or max-concurrent="
                ));
            }
        }
    }
    Ok((name, policy))
}

/// Reads a key file: one key a line with its tenant options, blank lines and `#` comments
/// ignored.
fn read_keys(path: &Path) -> Result<KeySet, String> {
    let stamp = stamp(path);
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    let mut digests = Vec::new();
    let mut tenant_of = Vec::new();
    let mut policies: Vec<(String, TenantPolicy)> = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let content = line.split('#').next().unwrap_or_default();
        let mut words = content.split_whitespace();
        let Some(key) = words.next() else {
            continue;
        };
        if key.chars().any(|c| c.is_control()) {
            return Err(format!(
                "line {} holds a key with control characters",
                n + 1
            ));
        }
        let (name, policy) = read_options(words).map_err(|e| format!("line {}: {e}", n + 1))?;
        let digest = digest(key.as_bytes());
        if digests.contains(&digest) {
            return Err(format!("line {} repeats a key of an earlier line", n + 1));
        }
        let name = name.unwrap_or_else(|| bare_tenant(&digest));
        let index = match policies.iter().position(|(t, _)| *t == name) {
            Some(i) if policies[i].1 != policy => {
                return Err(format!(
                    "line {}: tenant {name:?} has another policy on an earlier line",
                    n + 1
                ));
            }
            Some(i) => i,
            None => {
                policies.push((name, policy));
                policies.len() - 1
            }
        };
        digests.push(digest);
        tenant_of.push(index);
    }
    if digests.is_empty() {
        return Err("holds no keys".into());
    }
    Ok(KeySet {
        digests,
        tenant_of,
        policies,
        stamp,
    })
}

impl ApiKeys {
    /// Loads the key file at `path`; a missing, unreadable or empty file is a start-up error.
    pub(crate) fn load(path: &Path) -> Result<Self, StartupError> {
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
    pub(crate) fn len(&self) -> usize {
        self.keys().digests.len()
    }

    /// The tenants of the keys in force, with their policies.
    pub(crate) fn policies(&self) -> Vec<(String, TenantPolicy)> {
        self.keys().policies.clone()
    }

    fn keys(&self) -> Arc<KeySet> {
        self.current
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Re-reads the file if its size or modification time changed. Returns whether new keys are
    /// in force; a file that cannot be used is logged and the old keys kept.
    pub(crate) fn reload_if_changed(&self) -> bool {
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

    /// Checks the request's `authorization` metadata; returns the key's tenant.
    pub(crate) fn check(&self, headers: &HeaderMap) -> Result<String, AuthError> {
        let value = headers
            .get(http::header::AUTHORIZATION)
            .ok_or(AuthError::Missing)?;
        let token = value
            .as_bytes()
            .strip_prefix(b"Bearer ")
            .ok_or(AuthError::Missing)?;
        let offered = digest(token);
        // Compare with every key, without stopping at a match, and pick the match's index
        // without a branch.
        let keys = self.keys();
        let mut found = subtle::Choice::from(0);
        let mut index = 0u64;
        for (i, known) in keys.digests.iter().enumerate() {
            let eq = known.ct_eq(&offered);
            index = u64::conditional_select(&index, &(i as u64), eq);
            found |= eq;
        }
        if bool::from(found) {
            let tenant = keys.tenant_of[index as usize];
            Ok(keys.policies[tenant].0.clone())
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
        let alpha = keys.check(&headers("Bearer alpha-123")).unwrap();
        assert!(alpha.starts_with("key-") && alpha.len() == 12, "{alpha}");
        assert_ne!(keys.check(&headers("Bearer beta-456")).unwrap(), alpha);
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
        assert!(keys.check(&headers("Bearer new-key-longer")).is_ok());
        assert_eq!(
            keys.check(&headers("Bearer old-key")),
            Err(AuthError::Invalid)
        );
        std::fs::write(&path, "# none\n").unwrap();
        assert!(!keys.reload_if_changed());
        assert!(keys.check(&headers("Bearer new-key-longer")).is_ok());
    }

    #[test]
    fn unusable_files_are_refused_at_start() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        assert!(ApiKeys::load(&path).is_err());
        std::fs::write(&path, "\n# only comments\n").unwrap();
        let err = ApiKeys::load(&path).err().unwrap().to_string();
        assert!(err.contains("no keys"), "{err}");
        for (bad, expect) in [
            ("two words\n", "line 1"),
            ("ok\nk2 weight=0\n", "line 2"),
            ("k tenant=has\u{1b}esc\n", "tenant name"),
            ("k colour=red\n", "unknown option"),
            (
                "a tenant=t weight=2\nb tenant=t weight=3\n",
                "another policy",
            ),
            ("a\na\n", "repeats a key"),
        ] {
            std::fs::write(&path, bad).unwrap();
            let err = ApiKeys::load(&path).err().unwrap().to_string();
            assert!(err.contains(expect), "{bad:?}: {err}");
            assert!(!err.contains('\u{1b}'), "{err}");
        }
    }

    #[test]
    fn key_lines_name_tenants_with_their_policies() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        std::fs::write(
            &path,
            "k1 tenant=sweep weight=3 images-per-second=100 max-concurrent=8\nk2 tenant=sweep weight=3 images-per-second=100 max-concurrent=8\nk3 tenant=eval\n",
        )
        .unwrap();
        let keys = ApiKeys::load(&path).unwrap();
        assert_eq!(keys.check(&headers("Bearer k1")).unwrap(), "sweep");
        assert_eq!(keys.check(&headers("Bearer k2")).unwrap(), "sweep");
        assert_eq!(keys.check(&headers("Bearer k3")).unwrap(), "eval");
        let policies = keys.policies();
        assert_eq!(policies.len(), 2);
        assert_eq!(policies[0].1.weight, 3);
        assert_eq!(policies[0].1.max_concurrent, Some(8));
        assert_eq!(policies[1].1, TenantPolicy::default());
    }

    proptest::proptest! {
        /// Arbitrary key files never panic the parser, and a refused one names a line (or says
        /// it holds no keys) without echoing control characters.
        #[test]
        fn arbitrary_key_files_parse_or_are_refused_naming_the_line(text in "(\\PC|[ =\n#\t\u{1b}])*") {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("keys");
            std::fs::write(&path, &text).unwrap();
            match read_keys(&path) {
                Ok(keys) => {
                    proptest::prop_assert!(!keys.digests.is_empty());
                    proptest::prop_assert_eq!(keys.digests.len(), keys.tenant_of.len());
                    for (name, _) in &keys.policies {
                        proptest::prop_assert!(check_name(name).is_ok());
                    }
                }
                Err(e) => {
                    proptest::prop_assert!(e.starts_with("line ") || e == "holds no keys", "{}", e);
                    proptest::prop_assert!(!e.contains('\u{1b}'), "{}", e);
                }
            }
        }
    }
}
